"""SciPy SLSQP on the paper's formulation: the reference solver in tests and the "paper" row
of the benchmarks (the paper solved its QP with SLSQP, maxiter 2, from dq = 0).

Host-side numpy; not jit-able by design.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.optimize import minimize

from gms_jax.control.problem import QPProblem


def _numpy_problem(problem: QPProblem) -> dict[str, np.ndarray]:
    return {
        k: np.asarray(getattr(problem, k), np.float64)
        for k in ("h", "g", "A", "b", "lo", "hi", "row_mask")
    }


def slsqp_qp(problem: QPProblem, maxiter: int = 100, ftol: float = 1e-12, x0=None) -> np.ndarray:
    """Solves the assembled QP (linear rows) with SLSQP; returns dq (n,).

    Args:
        problem: one `QPProblem` (unbatched).
        maxiter: SLSQP iteration cap (the paper: 2).
        ftol: SLSQP's objective tolerance.
        x0: start (default: dq = 0 clipped into the box, as the paper).
    """
    p = _numpy_problem(problem)
    h, g = p["h"], p["g"]
    rows = p["row_mask"].astype(bool)
    A, b = p["A"][rows], p["b"][rows]
    constraints = []
    if rows.any():
        constraints.append({"type": "ineq", "fun": lambda x: A @ x - b, "jac": lambda x: A})
    x0 = np.clip(np.zeros_like(g), p["lo"], p["hi"]) if x0 is None else np.asarray(x0, np.float64)
    res = minimize(
        lambda x: 0.5 * x @ (h * x) + g @ x,
        x0,
        jac=lambda x: h * x + g,
        bounds=list(zip(p["lo"], p["hi"], strict=True)),
        constraints=constraints,
        method="SLSQP",
        options={"maxiter": maxiter, "ftol": ftol},
    )
    return np.clip(res.x, p["lo"], p["hi"])


def slsqp_nonlinear(
    problem: QPProblem,
    row_fn: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    maxiter: int = 2,
    ftol: float = 1e-6,
) -> np.ndarray:
    """SLSQP with the nonlinear barrier rows ln(d(q_c + dq) / threshold) >= 0, as the paper ran it.

    Args:
        problem: the step's QP (its objective and box are used; its rows are replaced).
        row_fn: dq (14,) -> (values (m,), jacobian (m, 14)) of ln(d(q_c + dq) / threshold) for
            the rows that are on (e.g. a jitted `DistanceModel` evaluation).
        maxiter: SLSQP iterations (the paper: 2).
    """
    p = _numpy_problem(problem)
    h, g = p["h"], p["g"]
    x0 = np.clip(np.zeros_like(g), p["lo"], p["hi"])
    res = minimize(
        lambda x: 0.5 * x @ (h * x) + g @ x,
        x0,
        jac=lambda x: h * x + g,
        bounds=list(zip(p["lo"], p["hi"], strict=True)),
        constraints=[
            {"type": "ineq", "fun": lambda x: row_fn(x)[0], "jac": lambda x: row_fn(x)[1]}
        ],
        method="SLSQP",
        options={"maxiter": maxiter, "ftol": ftol},
    )
    return np.clip(res.x, p["lo"], p["hi"])
