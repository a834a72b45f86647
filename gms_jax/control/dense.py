"""General fallback for a full PSD Hessian: `solve_dense_qp`, same problem class and semantics
as `solver.solve_box_qp` (L1 least-violation rule, statuses, hold on invalid input).

ADMM whose projection step is the exact structured solve, then an exact polish on the active
set (as OSQP does). Used where Q is not diagonal; the diagonal case never comes here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_factor, cho_solve

from gms_jax.control.solver import (
    INFEASIBLE,
    MAX_ITER,
    SOLVED,
    QPSolution,
    _check_static,
    _default_penalty,
    _solution,
    _validate,
    solve_box_qp,
)


def _dense_polish(H, g, A, b, lo, hi, rho, z, y, tol):
    """Exact solution on the active set of an ADMM iterate (OSQP-style polish); differentiable
    in the data because the active set is held fixed. Returns (x, y, accepted)."""
    n = H.shape[0]
    at_lo, at_hi = z <= lo, (z >= hi) & (z > lo)
    free = ~(at_lo | at_hi)
    at_cap = y >= rho
    act = (y > 0) & ~at_cap
    x_fix = jnp.where(at_lo, lo, jnp.where(at_hi, hi, 0.0))
    y_fix = jnp.where(at_cap, rho, 0.0)
    fm, am = free.astype(H.dtype), act.astype(H.dtype)
    # [H_FF  -A_SF^T] [x_F]   [-g_F - H_FC x_C + A_PF^T rho]
    # [A_SF   0     ] [y_S] = [ b_S - A_SC x_C             ], identity rows for fixed entries.
    a_sf = A * am[:, None] * fm[None, :]
    K = jnp.block(
        [
            [H * fm[:, None] * fm[None, :] + jnp.diag(1 - fm), -a_sf.T],
            [a_sf, jnp.diag(1 - am)],
        ]
    )
    rhs = jnp.concatenate(
        [
            fm * (-g - H @ x_fix + A.T @ y_fix) + (1 - fm) * x_fix,
            am * (b - A @ x_fix) + (1 - am) * y_fix,
        ]
    )
    sol = jnp.linalg.solve(K, rhs)
    x, yp = sol[:n], sol[n:]
    s = H @ x + g - A.T @ yp  # box multipliers z_lo - z_hi
    r = b - A @ x
    box_abs = jnp.maximum(jnp.abs(lo), jnp.abs(hi))
    s_mag = 1.0 + jnp.abs(g) + jnp.abs(H) @ box_abs + jnp.abs(A).T @ jnp.abs(yp)
    r_mag = 1.0 + jnp.abs(b) + jnp.abs(A) @ box_abs
    ok = (
        jnp.all(jnp.isfinite(sol))
        & jnp.all((x >= lo - tol * (1 + box_abs)) & (x <= hi + tol * (1 + box_abs)))
        & jnp.all(jnp.where(act, yp >= 0, True))
        & jnp.all(jnp.where(act | at_cap, True, r <= tol * r_mag))
        & jnp.all(jnp.where(at_lo, s >= -tol * s_mag, True))
        & jnp.all(jnp.where(at_hi, s <= tol * s_mag, True))
    )
    return jnp.clip(x, lo, hi), yp, ok


def solve_dense_qp(
    H, g, A, b, lo, hi, row_mask=None, *, max_iter=2000, tol=1e-8, penalty=None
) -> QPSolution:
    """Fallback for a full PSD Hessian: min 1/2 x^T H x + g^T x, same rows, box and semantics
    (L1 least-violation rule, statuses, hold on invalid input) as `solve_box_qp`.

    ADMM on the splitting x = z: the x-step is a Cholesky solve with H + sigma I, the z-step is
    the exact proximal step of the penalised rows plus the box, i.e. `solve_box_qp` with
    h = sigma (warm-started). The result is polished on its active set (as OSQP does); the
    polished x is exact and differentiable in the data, an unpolished one (status MAX_ITER or
    an ADMM-accurate SOLVED) is not differentiated.

    Args:
        H: (n, n) symmetric PSD Hessian; other arguments as in `solve_box_qp`.
        max_iter: ADMM iteration cap; tol: ADMM residual tolerance (relative).
    """
    _check_static(max_iter, tol)
    dtype = jnp.result_type(H, g, A, b, lo, hi, jnp.float32)
    H = jnp.asarray(H, dtype)
    n = H.shape[0]
    ones = jnp.ones(n, dtype)  # H is checked below; PSD allows a zero diagonal
    (_, g, A, b, lo, hi), _, valid, x_hold = _validate(ones, g, A, b, lo, hi, row_mask)
    valid = valid & jnp.all(jnp.isfinite(H))
    H, g, A = (jnp.where(valid, v, s) for v, s in ((H, jnp.eye(n, dtype=dtype)), (g, 0), (A, 0)))
    b, lo, hi = (jnp.where(valid, v, s) for v, s in ((b, -1), (lo, -1), (hi, 1)))
    rho = jnp.asarray(_default_penalty(dtype, penalty), dtype)
    valid = valid & jnp.isfinite(rho) & (rho > 0)
    rho = jnp.where(valid, rho, 1.0)
    stop = jax.lax.stop_gradient
    Hs, gs, As, bs, los, his = map(stop, (H, g, A, b, lo, hi))
    ev = jnp.linalg.eigvalsh(Hs)
    sigma = jnp.sqrt(jnp.maximum(ev[0], 1e-6 * ev[-1]) * ev[-1]) + jnp.finfo(dtype).tiny
    chol = cho_factor(Hs + sigma * jnp.eye(n, dtype=dtype))
    alpha = 1.6  # over-relaxation
    sig_vec = jnp.full((n,), sigma, dtype)

    def cond(c):
        return (c[0] < max_iter) & (c[-1] > tol)

    def body(c):
        k, z, w, y, _ = c
        x = cho_solve(chol, sigma * (z - w) - gs)
        x_r = alpha * x + (1 - alpha) * z
        p = solve_box_qp(sig_vec, -sigma * (x_r + w), As, bs, los, his, penalty=rho, y_init=y)
        w = w + x_r - p.x
        r_p = jnp.max(jnp.abs(x - p.x)) / (1 + jnp.max(jnp.abs(p.x)))
        r_d = sigma * jnp.max(jnp.abs(p.x - z)) / (1 + jnp.max(jnp.abs(gs)))
        return k + 1, p.x, w, p.y, jnp.maximum(r_p, r_d)

    z0 = jnp.clip(jnp.zeros_like(g), los, his)
    init = (jnp.int32(0), z0, jnp.zeros_like(g), jnp.zeros_like(b), jnp.asarray(jnp.inf, dtype))
    k, z, _, y_admm, res = jax.lax.while_loop(cond, body, init)
    pol_tol = 1e4 * float(jnp.finfo(dtype).eps)  # a right active set polishes to rounding
    x_pol, y_pol, ok = _dense_polish(H, g, A, b, lo, hi, rho, z, y_admm, pol_tol)
    x = jnp.where(ok, x_pol, z)
    y = jnp.where(ok, y_pol, y_admm)
    xs, ys = stop(x), stop(y)
    free = (xs > los) & (xs < his)
    r = bs - As @ xs
    row_viol = jnp.maximum(r, 0.0)
    compl = jnp.where(ys > 0, jnp.abs(r), row_viol)
    stat = jnp.where(free, jnp.abs(Hs @ xs + gs - As.T @ ys), 0.0)
    kkt = jnp.max(jnp.concatenate([stat, compl]))
    scale = 1.0 + jnp.abs(bs) + jnp.abs(As) @ jnp.maximum(jnp.abs(los), jnp.abs(his))
    feas_tol = jnp.where(ok, pol_tol, tol)
    infeasible = jnp.any(row_viol > feas_tol * scale) | jnp.any((ys >= rho) & (r > 0))
    status = jnp.where(ok | (res <= tol), jnp.where(infeasible, INFEASIBLE, SOLVED), MAX_ITER)
    return _solution(valid, x, x_hold, y, status, k, kkt, jnp.max(row_viol))
