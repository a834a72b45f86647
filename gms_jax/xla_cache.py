"""XLA's persistent compilation cache for the experiments' entry points.

A job run again with the same shapes loads its compiled programs from disk instead of compiling
them anew: `python experiments/pipeline.py` (the CPU default) took 531 s on a cold cache and
204 s on the next run (2-core CPU). The hydra jobs (`experiments/pipeline.py`,
`compare.py`, `sweep.py`, `train_distance.py`, ...) call `enable()` first; the benchmarks do not,
since they report compile times.

Where the cache lives, in order: `$JAX_COMPILATION_CACHE_DIR` if set (JAX's own variable, used
as is); else `$GMS_JAX_XLA_CACHE`, a directory, or `off` to compile everything afresh; else
`$XDG_CACHE_HOME/gms_jax/xla` (`~/.cache/gms_jax/xla`). It is kept under `MAX_BYTES` (least
recently used entries go first). JAX keys each entry by the program, its compile options, the
device and the jax / XLA versions, so an entry never serves another program; an entry that
cannot be read is recompiled with a warning. Like any compilation cache it runs what it holds:
keep it in a directory only you can write to.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

ENV = "GMS_JAX_XLA_CACHE"
MAX_BYTES = 4 << 30
MIN_COMPILE_S = 1.0  # programs that compile faster than this are not worth a disk entry


def default_dir() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "gms_jax" / "xla"


def directory() -> Path | None:
    """The cache directory JAX uses now (None: no persistent cache)."""
    path = jax.config.jax_compilation_cache_dir  # type: ignore[attr-defined]
    return Path(path) if path else None


def enable() -> Path | None:
    """Turns the persistent cache on (module docstring) before anything compiles; returns its
    directory, or None when `GMS_JAX_XLA_CACHE=off`."""
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        path = Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    else:
        choice = os.environ.get(ENV, "").strip()
        if choice.lower() == "off":
            return None
        path = Path(choice).expanduser() if choice else default_dir()
    settings = {"jax_compilation_cache_dir": str(path),
                "jax_compilation_cache_max_size": MAX_BYTES,
                "jax_persistent_cache_min_compile_time_secs": MIN_COMPILE_S}  # fmt: skip
    for name, value in settings.items():
        jax.config.update(name, value)
        # Processes started from here (train_ab.py's arms, the tests' subprocesses) share the
        # cache with the same bound, and so the same file lock: one writing entries without
        # the lock's bookkeeping would break the others' eviction scans.
        os.environ[name.upper()] = str(value)
    return path
