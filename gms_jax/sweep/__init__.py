"""Parameter sweeps over `QPParams` leaves across batched rollouts: specs, sharded chunked
execution with resume (`run`), analysis lives in `experiments/analyze_sweep.py`."""

from gms_jax.sweep.run import METRICS, plan, run_sweep
from gms_jax.sweep.spec import DESIGNS, Axis, SweepSpec

__all__ = ["DESIGNS", "METRICS", "Axis", "SweepSpec", "plan", "run_sweep"]
