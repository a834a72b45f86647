"""Typed stub of the C kernel `qp.c` (gms_jax.realtime.qp.solve_box_qp in C)."""

import numpy as np
from numpy.typing import NDArray

def solve(
    h: NDArray[np.float64],
    g: NDArray[np.float64],
    A: NDArray[np.float64],
    b: NDArray[np.float64],
    lo: NDArray[np.float64],
    hi: NDArray[np.float64],
    mask: NDArray[np.bool_] | NDArray[np.uint8],
    y_init: NDArray[np.float64],
    x_out: NDArray[np.float64],
    y_out: NDArray[np.float64],
    max_iter: int,
    tol: float,
    penalty: float,
    /,
) -> tuple[int, int, float, float]:
    """One QP; writes x into x_out (n,) and y into y_out (m,); returns (status, iterations,
    kkt_residual, max_violation). Raises ValueError on a wrong dtype, size or shape."""
