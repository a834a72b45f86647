"""Typed stub of the C kernel `problem.c` (the QP assembly of `Controller._step` in C)."""

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

def problem(
    q: F64,
    q_de: F64,
    dq_task: F64,
    d: F64,
    grad: F64,
    q_min: F64,
    q_max: F64,
    dq_min: F64,
    dq_max: F64,
    task_clip: F64,
    alpha: float,
    beta: float,
    thresholds: F64,
    activations: F64,
    d_floor: float,
    kind: int,
    cbf_k: float,
    g_out: F64,
    lo_out: F64,
    hi_out: F64,
    A_out: F64,
    b_out: F64,
    on_out: NDArray[np.bool_] | NDArray[np.uint8],
    /,
) -> bool:
    """Clips dq_task (14,) in place and writes g, lo, hi (14,), A (R, 14), b (R,) and on (R,)
    (kind 0: log barrier, 1: the paper's form, 2: CBF); returns whether the inputs were finite.
    Raises ValueError on a wrong dtype, size or shape."""
