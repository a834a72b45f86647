"""The real-time controller for one physical robot: numpy and its own C kernels (`native`), no
JAX import anywhere below.

`Controller.from_bundle(path)` loads a bundle written by `gms_jax.export`; `step(q, points,
targets) -> (dq, StepInfo)` runs one control step (see `controller.py`; what it returns:
`step_info.py`); `configure_process` sets up the process that runs the loop (`process.py`).
"""

from gms_jax.realtime.bundle import Bundle, BundleError, read_bundle
from gms_jax.realtime.controller import Controller
from gms_jax.realtime.process import configure_process, minor_faults
from gms_jax.realtime.step_info import (
    DEADLINE_MISSED,
    HOLDS,
    INFEASIBLE,
    INTERNAL_ERROR,
    INVALID_INPUT,
    MAX_ITER,
    SOLVED,
    STALE_INPUT,
    STATUS_NAMES,
    StepInfo,
)

__all__ = ["DEADLINE_MISSED", "HOLDS", "INFEASIBLE", "INTERNAL_ERROR", "INVALID_INPUT",
           "MAX_ITER", "SOLVED", "STALE_INPUT", "STATUS_NAMES", "Bundle", "BundleError",
           "Controller", "StepInfo", "configure_process", "minor_faults",
           "read_bundle"]  # fmt: skip
