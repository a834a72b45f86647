"""Exact QP solver for the safety filter: diagonal Hessian, a box and a few general rows.

The log-barrier filter (paper Eq. 4-5, issue 3) solves, per robot and control step,

    minimise    1/2 x^T diag(h) x + g^T x
    subject to  A x >= b        (m rows: one log-barrier row per arm, one self-collision row)
                lo <= x <= hi   (n = 14: joint and velocity limits)

`solve_box_qp` works on the dual of the rows: for multipliers y the box is solved in closed form,
x(y) = clip((A^T y - g) / h, lo, hi), and the concave, piecewise-quadratic dual
phi(y) = min_{lo<=x<=hi} L(x, y) is maximised over 0 <= y <= penalty by a projected Newton method
(m x m Newton system on the free coordinates) with an exact line search (phi' along a ray is
piecewise linear, so its root is found by evaluating all 2n breakpoints at once: no sort, no
backtracking). Once the active set is right one Newton step is exact, so a handful of iterations
suffices; the loop stops early for one problem and runs to the slowest member under vmap.

The bound y <= penalty makes every instance solvable: it is the dual of the exact L1 penalty, so
the returned x minimises

    1/2 x^T diag(h) x + g^T x + penalty * sum_i max(0, b_i - a_i x)   over lo <= x <= hi,

which is the QP solution whenever the QP is feasible with multipliers below `penalty`, and
otherwise (for `penalty` above a finite, problem-dependent threshold) the point of least total
(L1) row violation inside the box, ties broken by the objective. Such an x carries status
INFEASIBLE. `dense.solve_dense_qp` is the fallback for a full PSD Hessian, same semantics.

The penalty defaults to 1e6 in float64 and 1e3 in float32: the least-violating point's free
coordinates balance multipliers of the order of the penalty, so float32 would lose the objective
(and with it accuracy, ~eps * penalty * |A| / h) with 1e6; with 1e3 the float32 solution of the
penalised problem stays accurate, at the price of the L1 rule only holding where the natural
multipliers are below 1e3 (they are O(1-100) for the safety filter).

Performance notes (CPU latency is dominated by the number of XLA kernels, not by flops): the
m-sized algebra is unrolled on scalars, the reductions over n are stacked into one kernel per
dual point, and the primal path does no input sanitising (a NaN makes the loop exit at once and
the output is replaced by the hold command); the implicit derivative lives in a custom JVP.
"""

from __future__ import annotations

import numbers
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

SOLVED = 0
INFEASIBLE = 1  # rows cannot all hold inside the box; x is the least-violating point
MAX_ITER = 2  # tolerance not reached within max_iter; x is the last iterate (inside the box)
INVALID_INPUT = 3  # NaN/inf input, h <= 0 or lo > hi; x is the hold command clip(0, lo, hi)

# L1 penalty per unit row violation (the bound on every multiplier), per dtype: float32 cannot
# resolve the objective below eps * penalty, so it gets a smaller default (module docstring).
DEFAULT_PENALTY = 1e6
DEFAULT_PENALTY_F32 = 1e3


def _default_penalty(dtype, penalty):
    if penalty is not None:
        return penalty
    return DEFAULT_PENALTY if jnp.finfo(dtype).bits > 32 else DEFAULT_PENALTY_F32


@struct.dataclass
class QPSolution:
    """Solution of one QP; every field is data, so a vmapped solve returns batched fields.

    Attributes:
        x: (n,) primal solution; always finite and inside [lo, hi] exactly.
        y: (m,) row multipliers, 0 <= y <= penalty (0 for masked rows).
        status: int32 SOLVED, INFEASIBLE, MAX_ITER or INVALID_INPUT.
        iterations: int32 Newton (or ADMM) iterations used.
        kkt_residual: largest KKT residual that does not hold by construction: row feasibility
            and complementarity of the penalised problem, stationarity on free coordinates
            (dual feasibility and the box conditions hold exactly); inf for invalid input.
        max_violation: worst row violation max(0, b - A x) (box violations are zero by
            construction); inf for invalid input.
    """

    x: jax.Array
    y: jax.Array
    status: jax.Array
    iterations: jax.Array
    kkt_residual: jax.Array
    max_violation: jax.Array


# --- small dense algebra, unrolled over the static row count m -----------------------------


def _rmatvec(A, y):
    """A^T y for a short y, unrolled so that it stays elementwise (fusible)."""
    out = A[0] * y[0]
    for i in range(1, A.shape[0]):
        out = out + A[i] * y[i]
    return out


def _rowmax(v):
    """Max over a short (m,) vector, unrolled (no reduction kernel)."""
    out = v[0]
    for i in range(1, v.shape[0]):
        out = jnp.maximum(out, v[i])
    return out


def _small_solve(M, r, act, eps, tau):
    """Solves (M + eps diag(M) + tau I) d = r on the `act` rows, d_i = 0 elsewhere.

    M: (m, m); r, act: (m,). `_gauss_jordan` on their entries, stacked."""
    m = r.shape[0]
    a = [[M[i, j] for j in range(m)] for i in range(m)]
    return jnp.stack(_gauss_jordan(a, [r[i] for i in range(m)], [act[i] for i in range(m)],
                                   eps, tau))  # fmt: skip


def _gauss_jordan(M, r, act, eps, tau):
    """`_small_solve` on the entries: M a list of m rows of m scalars (or arrays of one shape:
    a batch, as in the Pallas kernel), r and act lists of m; returns the m entries of d.

    Gauss-Jordan on scalars (no LAPACK call, no scatter; under vmap it is vector code). The
    matrix is SPD, so no pivoting; every pivot is floored at its regularisation, which it can
    only undercut by rounding (rank-deficient M). Linear in r, so differentiable/transposable
    in r."""
    m = len(r)
    a = [[jnp.where(act[i] & act[j], M[i][j], 0.0) for j in range(m)] for i in range(m)]
    floor = [eps * M[i][i] + tau for i in range(m)]
    for i in range(m):
        a[i][i] = jnp.where(act[i], M[i][i] + floor[i], 1.0)
    z = [jnp.where(act[i], r[i], 0.0) for i in range(m)]
    for k in range(m):
        inv = 1.0 / jnp.maximum(a[k][k], jnp.where(act[k], floor[k], 1.0))
        row = [a[k][j] * inv for j in range(m)]
        zk = z[k] * inv
        for i in range(m):
            if i != k:
                f = a[i][k]
                a[i] = [a[i][j] - f * row[j] if j > k else a[i][j] for j in range(m)]
                z[i] = z[i] - f * zk
        a[k], z[k] = row, zk
    return z


# --- the dual Newton method ----------------------------------------------------------------


def _box_primal(y, h, g, A, lo, hi):
    """x(y) = argmin over the box of L(x, y); also the unclamped u and the free set."""
    u = (_rmatvec(A, y) - g) / h
    return jnp.clip(u, lo, hi), u, (u > lo) & (u < hi)


def _row_sums(A, x, free, h, extra=()):
    """A x, the Newton matrix A_F diag(1/h_F) A_F^T and `extra` (k, n) rows: one reduction."""
    m, n = A.shape
    dinv = jnp.where(free, 1.0 / h, 0.0)
    outer = (A[:, None, :] * (A * dinv)[None, :, :]).reshape(m * m, n)
    # Reduce over the leading axis: under vmap the summed terms stay contiguous per instance.
    sums = jnp.sum(jnp.concatenate([A * x, outer, *extra]).T, axis=0)
    return sums[:m], sums[m : m + m * m].reshape(m, m), sums[m + m * m :]


class _Dual(NamedTuple):
    """Everything the Newton step needs at one dual point y."""

    y: jax.Array  # (m,) multipliers
    u: jax.Array  # (n,) unclamped primal (A^T y - g) / h
    free: jax.Array  # (n,) lo < u < hi
    r: jax.Array  # (m,) dual gradient b - A x(y)
    M: jax.Array  # (m, m) Newton matrix
    binding: jax.Array  # (m,) y on a bound with the gradient pushing outwards
    pg: jax.Array  # max relative projected gradient (convergence measure)
    viol: jax.Array  # max relative row violation (infeasibility measure)


def _dual_point(y, h, g, A, b, lo, hi, rho, box_abs):
    x, u, free = _box_primal(y, h, g, A, lo, hi)
    # Tolerances are relative to the magnitude of the terms of r, whose rounding floor is eps
    # times that (a free x_j carries the cancellation error of (A^T y - g)_j / h_j).
    abs_a = jnp.abs(A)
    cancel = jnp.where(free, (_rmatvec(abs_a, y) + jnp.abs(g)) / h, 0.0)
    ax, M, mag = _row_sums(A, x, free, h, extra=(abs_a * (box_abs + cancel),))
    r = b - ax
    scale = 1.0 + jnp.abs(b) + mag
    binding = ((y <= 0) & (r <= 0)) | ((y >= rho) & (r >= 0))
    pg = _rowmax(jnp.abs(jnp.where(binding, 0.0, r)) / scale)
    viol = _rowmax(jnp.maximum(r, 0.0) / scale)
    return _Dual(y, u, free, r, M, binding, pg, viol)


def _newton_direction(s: _Dual, rho, eps, tau):
    """Projected Newton direction at s (d_i = 0 on the fixed multipliers).

    A non-binding component on a bound that the direction pushes outwards would stop the line
    search at t = 0: it is fixed and the direction recomputed once; components that still point
    outwards are zeroed, which keeps an ascent direction (they contribute r_i d_i < 0 to the
    slope). Of the 10,000 test instances, 6% fix a component somewhere and 8 zero one."""

    def blocked(d):
        return ((d < 0) & (s.y <= 0)) | ((d > 0) & (s.y >= rho))

    act = ~s.binding
    d = _small_solve(s.M, s.r, act, eps, tau)
    if s.r.shape[0] > 1:
        d = _small_solve(s.M, s.r, act & ~blocked(d), eps, tau)
    return jnp.where(blocked(d), 0.0, d)


def _line_search(s: _Dual, d, h, A, b, lo, hi, rho):
    """Exact maximiser of phi(y + t d) over the t keeping 0 <= y + t d <= rho.

    psi'(t) = d^T (b - A x(y + t d)) is nonincreasing and linear between the 2n breakpoints
    where a coordinate of x meets a bound: evaluate it at every breakpoint at once, bracket the
    sign change and interpolate linearly, which is exact."""
    y, u = s.y, s.u
    v = _rmatvec(A, d)
    w = v / h
    d_safe = jnp.where(d != 0, d, 1.0)
    t_lim = jnp.where(d > 0, (rho - y) / d_safe, jnp.where(d < 0, -y / d_safe, jnp.inf))
    t_max = -_rowmax(-t_lim)
    t_max = jnp.where(jnp.isfinite(t_max), t_max, 0.0)
    w_safe = jnp.where(w != 0, w, 1.0)
    t_brk = jnp.where(w != 0, jnp.stack([(lo - u) / w_safe, (hi - u) / w_safe]), 0.0)
    t_cand = jnp.concatenate([jnp.stack([jnp.zeros_like(t_max), t_max]), t_brk.ravel()])
    t_cand = jnp.clip(t_cand, 0.0, t_max)
    x_cand = jnp.clip(u[:, None] + w[:, None] * t_cand[None, :], lo[:, None], hi[:, None])
    dpsi = jnp.sum(d * b) - jnp.sum(x_cand * v[:, None], axis=0)  # (2n + 2,)
    pos = dpsi > 0
    # By monotonicity the last positive and the first nonpositive candidate are adjacent; the
    # four bracket values are maxima over the candidates (four reductions: one over their
    # stack was a slower GPU kernel, ~5-10 % of a batched solve at 131,072 on an H200).
    inf = jnp.inf
    brackets = [
        jnp.where(pos, t_cand, 0.0),  # t_a
        jnp.where(pos, -dpsi, -inf),  # -s_a
        jnp.where(pos, -inf, -t_cand),  # -t_b
        jnp.where(pos, -inf, dpsi),  # s_b
    ]
    t_a, s_a, t_b, s_b = (jnp.max(v) for v in brackets)
    s_a, t_b = -s_a, -t_b
    den = s_a - s_b
    ok = jnp.isfinite(den) & (den > 0)
    t_int = t_a + jnp.where(ok, s_a * (t_b - t_a) / jnp.where(ok, den, 1.0), 0.0)
    t = jnp.where(jnp.isfinite(s_a), jnp.clip(t_int, t_a, t_b), 0.0)
    t = jnp.where(jnp.isfinite(t_b), t, t_max)
    hit = t >= t_lim  # land exactly on the bound the step ran into
    return jnp.where(hit, jnp.where(d > 0, rho, 0.0), jnp.clip(y + t * d, 0.0, rho))


def _regularisation(h):
    return 10 * jnp.finfo(h.dtype).eps, jnp.finfo(h.dtype).tiny


def _tau(h, A):
    """The Newton matrix's absolute floor (rows with no free support): eps (|A|^2 / h + tiny)."""
    eps, tiny = _regularisation(h)
    return eps * (jnp.sum(A * A / h) + tiny)


def _dual_newton(h, g, A, b, lo, hi, rho, y0, max_iter, tol):
    """Projected Newton with exact line search on max phi(y), 0 <= y <= rho."""
    eps, _ = _regularisation(h)
    box_abs = jnp.maximum(jnp.abs(lo), jnp.abs(hi))
    s0 = _dual_point(y0, h, g, A, b, lo, hi, rho, box_abs)
    tau = _tau(h, A)

    def cond(c):
        return (c[0] < max_iter) & (c[1].pg > tol)  # NaN data: pg is NaN and the loop exits

    def body(c):
        k, s = c
        d = _newton_direction(s, rho, eps, tau)
        y = _line_search(s, d, h, A, b, lo, hi, rho)
        return k + 1, _dual_point(y, h, g, A, b, lo, hi, rho, box_abs)

    return jax.lax.while_loop(cond, body, (jnp.int32(0), s0))


# --- implicit derivative -------------------------------------------------------------------


def _refined(y_s, free, h, g, A, b, lo, hi, rho):
    """x, y after one Newton step on the fixed final active set, as a function of the data.

    At the solution the step is zero, and its derivative is the implicit-function derivative of
    the KKT system restricted to the free box coordinates and the active rows (rows at the cap
    follow the penalty)."""
    at_cap = y_s >= rho
    active = (y_s > 0) & ~at_cap
    y_b = jnp.where(at_cap, rho, y_s)
    x_b, _, _ = _box_primal(y_b, h, g, A, lo, hi)
    ax, M, _ = _row_sums(A, x_b, free, h)
    eps, _ = _regularisation(h)
    tau = jax.lax.stop_gradient(_tau(h, A))
    y = y_b + _small_solve(M, b - ax, active, eps, tau)
    x, _, _ = _box_primal(y, h, g, A, lo, hi)
    return x, y


@jax.custom_jvp
def _with_implicit_grad(u, y_s, free, valid, h, g, A, b, lo, hi, rho):
    """Primal: x = clip(u, lo, hi), y = y_s (the converged iterate). JVP: implicit derivative."""
    del free, valid, h, g, A, b, rho
    return jnp.clip(u, lo, hi), y_s


@_with_implicit_grad.defjvp
def _with_implicit_grad_jvp(primals, tangents):
    _, y_s, free, valid = primals[:4]
    data, d_data = primals[4:], tangents[4:]
    # Invalid inputs: differentiate a harmless stand-in and report a zero derivative.
    safe = (1.0, 0.0, 0.0, -1.0, -1.0, 1.0, 1.0)
    data = tuple(jnp.where(valid, v, s) for v, s in zip(data, safe, strict=True))
    d_data = tuple(jnp.where(valid, dv, 0.0) for dv in d_data)
    y_s = jnp.where(valid, y_s, 0.0)

    def refined(*args):
        return _refined(y_s, free, *args)

    _, (dx, dy) = jax.jvp(refined, data, d_data)
    return _with_implicit_grad(*primals), (dx, dy)


# --- public API ----------------------------------------------------------------------------


def _validate(h, g, A, b, lo, hi, row_mask):
    """Common float dtype, masked rows neutralised (A_i = 0, b_i = -1: always holds), one
    validity flag, and the hold command clip(0, lo, hi) (0 where lo/hi are not finite)."""
    dtype = jnp.result_type(h, g, A, b, lo, hi, jnp.float32)
    h, g, A, b, lo, hi = (jnp.asarray(v, dtype) for v in (h, g, A, b, lo, hi))
    if row_mask is None:
        mask = jnp.ones(b.shape, bool)
    else:
        mask = jnp.asarray(row_mask, bool)
        A = jnp.where(mask[:, None], A, 0.0)
        b = jnp.where(mask, b, -1.0)
    flat = jnp.concatenate([h, g, A.ravel(), b, lo, hi])
    valid = jnp.all(jnp.concatenate([jnp.isfinite(flat), h > 0, lo <= hi]))
    box_ok = jnp.isfinite(lo) & jnp.isfinite(hi) & (lo <= hi)
    x_hold = jnp.where(box_ok, jnp.clip(jnp.zeros_like(lo), lo, hi), 0.0)
    return (h, g, A, b, lo, hi), mask, valid, x_hold


def _check_static(max_iter, tol):
    """Static settings are validated before tracing."""
    if not isinstance(max_iter, numbers.Integral) or max_iter < 0:
        raise ValueError(f"max_iter must be a non-negative int, got {max_iter!r}")
    if tol is not None and not tol > 0:
        raise ValueError(f"tol must be positive, got {tol!r}")


def _default_tol(dtype, tol):
    return 100 * float(jnp.finfo(dtype).eps) if tol is None else tol


def _solution(valid, x, x_hold, y, status, k, kkt, viol) -> QPSolution:
    """Packs a solve's outcome; invalid input becomes the hold command with inf diagnostics."""
    inf = jnp.asarray(jnp.inf, x.dtype)
    return QPSolution(
        x=jnp.where(valid, x, x_hold),
        y=jnp.where(valid, y, 0.0),
        status=jnp.where(valid, status, INVALID_INPUT).astype(jnp.int32),
        iterations=k,
        kkt_residual=jnp.where(valid, kkt, inf),
        max_violation=jnp.where(valid, viol, inf),
    )


def solve_box_qp(
    h,
    g,
    A,
    b,
    lo,
    hi,
    row_mask=None,
    *,
    max_iter=20,
    tol=None,
    penalty=None,
    y_init=None,
) -> QPSolution:
    """Solves min 1/2 x^T diag(h) x + g^T x s.t. A x >= b, lo <= x <= hi (one instance).

    Args:
        h: (n,) positive Hessian diagonal.
        g: (n,) linear term.
        A: (m, n) rows; b: (m,) row bounds. m is static and small (the m x m algebra is
            unrolled): 2-4 rows.
        lo, hi: (n,) finite box bounds, lo <= hi.
        row_mask: optional (m,) bool; False rows are ignored entirely (even if NaN).
        max_iter: Newton iteration cap (MAX_ITER status beyond it). Measured worst case on
            10,000 random float64 instances (tests/test_solver.py): 11. In float32, rows that
            are linearly dependent on the free coordinates can take longer (regularised steps).
        tol: row feasibility / complementarity tolerance, relative to the magnitude of the
            terms of b_i - a_i x (about 1 + |b_i| + sum_j |A_ij| max(|lo_j|, |hi_j|));
            default 100 eps of the dtype.
        penalty: L1 penalty per unit row violation, i.e. the multiplier cap (module docstring);
            default DEFAULT_PENALTY (float64) or DEFAULT_PENALTY_F32 (float32).
        y_init: optional (m,) warm start for the multipliers (e.g. the previous control step).

    Returns:
        QPSolution. x is inside [lo, hi] exactly and never NaN. Infeasible rows give the
        L1-penalised least-violating x with status INFEASIBLE. NaN/inf anywhere in the unmasked
        data, h <= 0 or lo > hi give x = clip(0, lo, hi) (x_j = 0 where lo_j or hi_j is not
        finite), y = 0 and status INVALID_INPUT.

    x and y are differentiable in h, g, A, b, lo, hi and penalty, forward and reverse mode, by
    implicit differentiation on the final active set (a custom JVP; the iterations are not
    differentiated). The derivative is one-sided where the active set is degenerate; for invalid
    input it is that of the hold command.
    """
    _check_static(max_iter, tol)
    data, valid, x_hold, rho, y0, tol = _prepare(h, g, A, b, lo, hi, row_mask, y_init, tol,
                                                 penalty)  # fmt: skip
    h, g, A, b, lo, hi, rho_, y0 = (jax.lax.stop_gradient(v) for v in (*data, rho, y0))
    k, s = _dual_newton(h, g, A, b, lo, hi, rho_, y0, max_iter, tol)
    return _finish(k, s, data, valid, x_hold, rho, tol)


def _prepare(h, g, A, b, lo, hi, row_mask, y_init, tol, penalty):
    """One instance's data as the Newton method takes it: (h, g, A, b, lo, hi) in a common
    dtype with masked rows neutralised, the validity flag, the hold command, the multiplier
    cap rho, the warm start y0 (clipped to [0, rho], 0 on masked rows) and the tolerance."""
    (h, g, A, b, lo, hi), mask, valid, x_hold = _validate(h, g, A, b, lo, hi, row_mask)
    tol = _default_tol(h.dtype, tol)
    rho = jnp.asarray(_default_penalty(h.dtype, penalty), h.dtype)
    valid = valid & jnp.isfinite(rho) & (rho > 0)
    y0 = jnp.zeros_like(b)
    if y_init is not None:
        y0 = jnp.asarray(y_init, h.dtype)
        y0 = jnp.where(jnp.isfinite(y0), jnp.clip(y0, 0.0, rho), 0.0)
    if row_mask is not None:
        y0 = jnp.where(mask, y0, 0.0)
    return (h, g, A, b, lo, hi), valid, x_hold, rho, y0, tol


def _finish(k, s: _Dual, data, valid, x_hold, rho, tol) -> QPSolution:
    """The solution from the Newton method's last iterate: k iterations ending at dual point
    s of `data` (`_prepare`'s), x and y with their implicit derivative, the diagnostics and
    the status."""
    h, g, A, b, lo, hi = data
    x, y = _with_implicit_grad(s.u, s.y, s.free, valid, h, g, A, b, lo, hi, rho)
    # Diagnostics from the final dual point.
    stop = jax.lax.stop_gradient
    xs = stop(x)
    stat = jnp.where(s.free, jnp.abs(h * xs + g - _rmatvec(A, s.y)), 0.0)
    # Rows of the penalised problem: r <= 0 at y = 0, r = 0 inside, r >= 0 at the cap.
    compl = jnp.where(s.y >= stop(rho), -s.r, jnp.where(s.y > 0, jnp.abs(s.r), s.r))
    kkt = stop(jnp.maximum(jnp.max(jnp.concatenate([stat, compl])), 0.0))
    viol = stop(_rowmax(jnp.maximum(s.r, 0.0)))
    # Infeasible: a row violated beyond the tolerance, or held at the multiplier cap.
    capped = _rowmax(((s.y >= stop(rho)) & (s.r > 0)).astype(h.dtype)) > 0
    infeasible = (s.viol > tol) | capped
    status = jnp.where(s.pg <= tol, jnp.where(infeasible, INFEASIBLE, SOLVED), MAX_ITER)
    return _solution(valid, x, x_hold, y, status, k, kkt, viol)


# --- dense fallback ------------------------------------------------------------------------
