"""Setting up the process that runs the real-time loop (Linux; stdlib only), so that a step's
latency is the step's own work.

The usual recipe for a real-time process on Linux:
- one core (`os.sched_setaffinity`), and one BLAS thread (set OPENBLAS_NUM_THREADS etc., the
  names in `BLAS_THREAD_VARS`, to 1 before numpy is imported: the caller's job);
- `keep_memory`: glibc's allocator keeps the memory a step frees. By default it hands blocks
  above M_MMAP_THRESHOLD (128 KiB at start, raised as larger blocks are freed) back to the
  kernel with munmap and trims the heap's top beyond M_TRIM_THRESHOLD, so that the next
  step's temporaries fault their pages in again (a minor fault costs microseconds on a VM).
  mallopt(M_MMAP_MAX, 0) serves every block from the heap and mallopt(M_TRIM_THRESHOLD, -1)
  never trims it: after the first steps no step faults (bench_realtime.py counts the faults
  per step; by default how many depends on what the process allocated before: 150-300 a step
  at 10,000 points in one that had replayed smaller clouds first, ~0 in others; none so);
- `lock_memory`: mlockall(MCL_CURRENT | MCL_FUTURE), so that no page of the process is paged
  out (needs CAP_IPC_LOCK or a large enough RLIMIT_MEMLOCK; refused otherwise, said in the
  notes, never raised).

`configure_process` applies what the platform allows and says what it did; `minor_faults`
reads the process's minor page-fault count (getrusage), to measure the effect.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import resource
from dataclasses import asdict, dataclass

BLAS_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
# glibc's mallopt parameters (malloc.h) and mlockall flags (sys/mman.h, x86-64 and arm64)
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4
_MCL_CURRENT, _MCL_FUTURE = 1, 2


@dataclass(frozen=True)
class ProcessSetup:
    """What `configure_process` did: the core pinned to (None: left as it was), whether the
    allocator keeps its memory and whether the memory is locked, and why not where it is not."""

    core: int | None
    keep_memory: bool
    lock_memory: bool
    notes: tuple[str, ...] = ()

    def to_dict(self) -> dict:
        return asdict(self) | {"notes": list(self.notes)}


def _libc():
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name or "libc.so.6", use_errno=True)
    except OSError:
        return None


def configure_process(core: int | str | None = "first", keep_memory: bool = True,
                      lock_memory: bool = False) -> ProcessSetup:  # fmt: skip
    """Sets up this process for the real-time loop (module docstring).

    Args:
        core: the CPU to pin to: `first` (the first this process may run on), a core number,
            or None (leave the affinity).
        keep_memory: glibc only: serve every allocation from the heap and never trim it.
        lock_memory: lock the process's memory (mlockall), if permitted.

    Raises:
        ValueError: a core this process may not run on, or an unknown `core` value.
    """
    notes = []
    pinned = None
    if core is not None:
        if not hasattr(os, "sched_setaffinity"):
            notes.append("core: no sched_setaffinity on this platform")
        else:
            allowed = sorted(os.sched_getaffinity(0))
            if core == "first":
                pinned = allowed[0]
            elif isinstance(core, int) and not isinstance(core, bool):
                if core not in allowed:
                    raise ValueError(f"core {core} is not one this process may run on: {allowed}")
                pinned = core
            else:
                raise ValueError(f"core must be 'first', a core number or None, got {core!r}")
            os.sched_setaffinity(0, {pinned})
    libc = _libc()
    kept = locked = False
    if keep_memory:
        mallopt = getattr(libc, "mallopt", None)
        if mallopt is None:
            notes.append("keep_memory: no mallopt (not glibc)")
        else:
            kept = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, -1))
            if not kept:
                notes.append("keep_memory: mallopt refused")
    if lock_memory:
        mlockall = getattr(libc, "mlockall", None)
        if mlockall is None:
            notes.append("lock_memory: no mlockall")
        elif mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            locked = True
        else:
            notes.append(f"lock_memory: mlockall refused ({os.strerror(ctypes.get_errno())})")
    return ProcessSetup(core=pinned, keep_memory=kept, lock_memory=locked, notes=tuple(notes))


def minor_faults() -> int:
    """The process's minor page faults so far (pages faulted in without I/O)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
