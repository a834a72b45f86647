"""Wall-clock timing of jitted functions and the per-platform results file."""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import numpy as np

from gms_jax.provenance import cpu_name, git_revision


def time_fn(fn, *args, reps: int = 10, warmup: int = 2) -> dict:
    """Times `fn(*args)` (already jitted) with block_until_ready, after warm-up calls.

    Returns:
        dict with `median_s`, `min_s`, `p90_s` over `reps` calls and `compile_s` (the first call).
    """
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    for _ in range(warmup - 1):
        jax.block_until_ready(fn(*args))
    samples = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        samples.append(time.perf_counter() - t0)
    times = np.asarray(samples)
    return {
        "median_s": float(np.median(times)),
        "min_s": float(times.min()),
        "p90_s": float(np.percentile(times, 90)),
        "compile_s": compile_s,
    }


def platform_info() -> dict:
    """Backend, device name and count, the host CPU (the device of a CPU run), the jax version
    and the git revision of this run."""
    dev = jax.devices()[0]
    return {
        "platform": dev.platform,
        "device": dev.device_kind,
        "device_count": jax.device_count(),
        "cpu": cpu_name(),
        "jax": jax.__version__,
        "git_revision": git_revision(),
    }


def merge_results(path: Path, section: str, result: dict) -> dict:
    """Stores `result` under key `section` of the JSON file at `path`, keeping other sections
    (so CPU and GPU figures of one benchmark live side by side). Returns the whole document."""
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = json.loads(path.read_text()) if path.exists() else {}
    doc[section] = result
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(path)  # atomic: an interrupted run never leaves half a file
    return doc
