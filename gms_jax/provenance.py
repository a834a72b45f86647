"""Provenance and safe file writing shared by checkpoints, reports and bundles."""

from __future__ import annotations

import hashlib
import os
import platform
import subprocess
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from gms_jax import constants as C


def git_revision() -> str:
    """Short git revision of the project (with `-dirty` for local changes), or `unknown`;
    `$GMS_JAX_GIT_REVISION`, if set, instead (a copy of the tree whose git metadata is not its
    own, as on the device machine, names the revision it was made from)."""
    if rev := os.environ.get("GMS_JAX_GIT_REVISION", "").strip():
        return rev
    try:
        rev = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=C.PROJECT_ROOT,
                             capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return rev or "unknown"


def cpu_name() -> str:
    """The host CPU's model name (`/proc/cpuinfo`), e.g. to name the machine of a CPU timing."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def sha256_file(path: Path) -> str:
    """SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Writes `data` to path via a temporary file and a rename: never a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def geometry_digest(parts: Sequence, capsule_frame: Sequence[int]) -> str:
    """SHA-256 over arrays (hashed as float32, so float32 and float64 copies agree) and the
    capsule-to-frame layout: the robot geometry hash of checkpoints and bundles."""
    h = hashlib.sha256()
    for p in parts:
        h.update(np.asarray(p, np.float32).tobytes())
    h.update(str(tuple(int(f) for f in capsule_frame)).encode())
    return h.hexdigest()
