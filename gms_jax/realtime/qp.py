"""The safety filter's QP solver in numpy: the dual Newton method of `gms_jax.control.solver`.

    minimise 1/2 x^T diag(h) x + g^T x   s.t.   A x >= b (rows where mask),  lo <= x <= hi

Same algorithm, tolerances, L1-penalty semantics and statuses as `solve_box_qp` (read its module
docstring): projected Newton on the multipliers of the rows, the box in closed form, an exact
line search over the 2n breakpoints. Written for one problem on a CPU: masked rows are dropped
before the loop (they never bind) and the m x m systems go to LAPACK.

`solve_box_qp` runs the C kernel `native.qp` (native/qp.c: this algorithm step for step, the
same results to float rounding) where it was built, else this module's numpy code
(`native=False` forces it), which stays the reference the kernel is tested against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gms_jax.realtime import native as kernels
from gms_jax.realtime.linalg import solve

SOLVED, INFEASIBLE, MAX_ITER, INVALID_INPUT = 0, 1, 2, 3
DEFAULT_PENALTY = 1e6  # float64, as `solver.DEFAULT_PENALTY`
_EPS = np.finfo(np.float64).eps
_TINY = np.finfo(np.float64).tiny
DEFAULT_TOL = 100 * _EPS


@dataclass
class QPResult:
    """x (n,) inside [lo, hi]; y (m,) multipliers (0 on masked rows); status; iterations;
    kkt_residual and max_violation as `solver.QPSolution`."""

    x: np.ndarray
    y: np.ndarray
    status: int
    iterations: int
    kkt_residual: float
    max_violation: float


class _Dual:
    """The dual point y: primal x(y), free set, gradient r = b - A x, Newton matrix M."""

    __slots__ = ("M", "binding", "free", "pg", "r", "u", "viol", "y")

    def __init__(self, y, h, g, A, absA, b, lo, hi, rho, box_abs):
        self.y = y
        u = (y @ A - g) / h
        self.u = u
        x = np.minimum(np.maximum(u, lo), hi)
        free = (u > lo) & (u < hi)
        self.free = free
        cancel = np.where(free, (y @ absA + np.abs(g)) / h, 0.0)
        af = A * np.where(free, 1.0 / h, 0.0)
        self.M = af @ A.T
        r = b - A @ x
        self.r = r
        scale = 1.0 + np.abs(b) + absA @ (box_abs + cancel)
        binding = ((y <= 0) & (r <= 0)) | ((y >= rho) & (r >= 0))
        self.binding = binding
        self.pg = (np.abs(np.where(binding, 0.0, r)) / scale).max()
        self.viol = (np.maximum(r, 0.0) / scale).max()


def _small_solve(M, r, act, tau):
    """(M + eps diag(M) + tau I) d = r on the `act` rows, d = 0 elsewhere (one LAPACK call on
    the full m x m system with the inactive rows replaced by identity rows)."""
    diag = np.diagonal(M)
    sub = M * (act[:, None] & act[None, :])
    np.fill_diagonal(sub, np.where(act, diag + 10 * _EPS * diag + tau, 1.0))
    return solve(sub, np.where(act, r, 0.0))


def _direction(s: _Dual, rho, tau):
    def blocked(d):
        return ((d < 0) & (s.y <= 0)) | ((d > 0) & (s.y >= rho))

    act = ~s.binding
    d = _small_solve(s.M, s.r, act, tau)
    if d.shape[0] > 1:
        d = _small_solve(s.M, s.r, act & ~blocked(d), tau)
    return np.where(blocked(d), 0.0, d)


def _line_search(s: _Dual, d, h, A, b, lo, hi, rho):
    """Exact maximiser of the dual along y + t d inside 0 <= y <= rho (see solver.py)."""
    y, u = s.y, s.u
    v = d @ A
    w = v / h
    d_safe = np.where(d != 0, d, 1.0)
    t_lim = np.where(d > 0, (rho - y) / d_safe, np.where(d < 0, -y / d_safe, np.inf))
    t_max = t_lim.min()
    t_max = t_max if t_max < np.inf else 0.0
    nz = w != 0
    inv_w = np.where(nz, 1.0 / np.where(nz, w, 1.0), 0.0)
    t_cand = np.empty(2 * u.shape[0] + 2)
    t_cand[0], t_cand[1] = 0.0, t_max
    t_cand[2::2] = (lo - u) * inv_w
    t_cand[3::2] = (hi - u) * inv_w
    np.minimum(np.maximum(t_cand, 0.0, out=t_cand), t_max, out=t_cand)
    x_cand = u[:, None] + w[:, None] * t_cand
    np.minimum(np.maximum(x_cand, lo[:, None], out=x_cand), hi[:, None], out=x_cand)
    dpsi = d @ b - v @ x_cand
    pos = dpsi > 0
    if pos.any():
        t_a, s_a = t_cand[pos].max(), dpsi[pos].min()
    else:
        t_a, s_a = 0.0, -np.inf
    if not pos.all():
        t_b, s_b = t_cand[~pos].min(), dpsi[~pos].max()
    else:
        t_b, s_b = np.inf, -np.inf
    den = s_a - s_b
    t_int = t_a + (s_a * (t_b - t_a) / den if np.isfinite(den) and den > 0 else 0.0)
    t = min(max(t_int, t_a), t_b) if np.isfinite(s_a) else 0.0
    t = t if np.isfinite(t_b) else t_max
    hit = t >= t_lim
    return np.where(hit, np.where(d > 0, rho, 0.0), np.minimum(np.maximum(y + t * d, 0.0), rho))


def solve_box_qp(h, g, A, b, lo, hi, mask=None, *, max_iter=20, tol=DEFAULT_TOL,
                 penalty=DEFAULT_PENALTY, y_init=None, native=True) -> QPResult:  # fmt: skip
    """Solves one QP in float64; never raises for bad numbers (status INVALID_INPUT, the hold
    command clip(0, lo, hi)). Arguments and results as `gms_jax.control.solver.solve_box_qp`;
    native: the C kernel where it was built (else, and with False, the numpy code)."""
    kernel = kernels.qp if native else None
    if kernel is not None:
        return _solve_native(kernel, h, g, A, b, lo, hi, mask, max_iter, tol, penalty, y_init)
    return _solve_numpy(h, g, A, b, lo, hi, mask, max_iter, tol, penalty, y_init)


def _solve_native(kernel, h, g, A, b, lo, hi, mask, max_iter, tol, penalty, y_init) -> QPResult:
    """`kernel.solve` (native/qp.c) on C-contiguous float64 arrays (no copy where the caller's
    already are) and freshly allocated x, y."""
    h, g, A, b, lo, hi = [np.ascontiguousarray(v, np.float64) for v in (h, g, A, b, lo, hi)]
    m = b.shape[0]
    mask = np.ones(m, bool) if mask is None else np.ascontiguousarray(mask, bool)
    y_init = np.zeros(m) if y_init is None else np.ascontiguousarray(y_init, np.float64)
    x, y = np.empty(h.shape[0]), np.empty(m)
    status, k, kkt, viol = kernel.solve(
        h, g, A, b, lo, hi, mask, y_init, x, y, int(max_iter), float(tol), float(penalty)
    )
    return QPResult(x, y, status, k, kkt, viol)


def _solve_numpy(h, g, A, b, lo, hi, mask, max_iter, tol, penalty, y_init) -> QPResult:
    """The reference: `solve_box_qp` in numpy."""
    h, g, A, b, lo, hi = (np.asarray(v, np.float64) for v in (h, g, A, b, lo, hi))
    m = b.shape[0]
    mask = np.ones(m, bool) if mask is None else np.asarray(mask, bool)
    y_full = np.zeros(m)
    A, b = A[mask], b[mask]
    flat = np.concatenate([h, g, A.ravel(), b, lo, hi])
    if not (np.isfinite(flat).all() and (h > 0).all() and (lo <= hi).all()):
        box_ok = np.isfinite(lo) & np.isfinite(hi) & (lo <= hi)
        x_hold = np.where(
            box_ok, np.clip(0.0, np.where(box_ok, lo, 0), np.where(box_ok, hi, 0)), 0.0
        )
        return QPResult(x_hold, y_full, INVALID_INPUT, 0, np.inf, np.inf)
    if b.shape[0] == 0:  # the box alone: exact in closed form
        x = np.minimum(np.maximum(-g / h, lo), hi)
        return QPResult(x, y_full, SOLVED, 0, 0.0, 0.0)
    rho = float(penalty)
    y0 = np.zeros(b.shape[0])
    if y_init is not None:
        y0 = np.asarray(y_init, np.float64)[mask]
        y0 = np.where(np.isfinite(y0), np.minimum(np.maximum(y0, 0.0), rho), 0.0)
    absA = np.abs(A)
    box_abs = np.maximum(np.abs(lo), np.abs(hi))
    tau = 10 * _EPS * ((A * A / h).sum() + _TINY)
    s = _Dual(y0, h, g, A, absA, b, lo, hi, rho, box_abs)
    k = 0
    while k < max_iter and s.pg > tol:
        d = _direction(s, rho, tau)
        y = _line_search(s, d, h, A, b, lo, hi, rho)
        s = _Dual(y, h, g, A, absA, b, lo, hi, rho, box_abs)
        k += 1
    x = np.minimum(np.maximum(s.u, lo), hi)
    stat = np.where(s.free, np.abs(h * x + g - s.y @ A), 0.0)
    compl = np.where(s.y >= rho, -s.r, np.where(s.y > 0, np.abs(s.r), s.r))
    kkt = max(float(stat.max()), float(compl.max()), 0.0)
    viol = float(np.maximum(s.r, 0.0).max())
    capped = bool(((s.y >= rho) & (s.r > 0)).any())
    if s.pg <= tol:
        status = INFEASIBLE if (s.viol > tol or capped) else SOLVED
    else:
        status = MAX_ITER
    y_full[mask] = s.y
    return QPResult(x, y_full, status, k, kkt, viol)
