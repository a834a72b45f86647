"""Tests for gms_jax.control.solver (issue 3, the QP solver core).

Pyramid: KKT conditions and exact box bounds on 10,000 float64 instances -> python loop == jit ==
vmap -> parity with OSQP (all instances) and SciPy SLSQP -> infeasible / invalid / masked rows ->
implicit gradients vs finite differences -> float32 -> hypothesis invariants -> dense fallback.
"""

import contextlib
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
import osqp
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads
from scipy.optimize import linprog, minimize

from gms_jax.bench.qp_problems import random_feasible
from gms_jax.control import solver as S
from gms_jax.control.dense import solve_dense_qp

N_VARS, N_ROWS = 14, 3
N_FEASIBLE = 10_000
N_SCIPY = 2_000

ATOL_X_REF = 1e-6  # issue 3 acceptance: x agrees with OSQP / SciPy to 1e-6
REL_KKT = 1e-10  # f64 KKT residuals, relative to the magnitude of the terms involved
WORST_ITERS = 15  # measured worst case on the 10,000 instances: 11 Newton steps
ATOL_LOOP = 1e-12  # python loop vs jit vs vmap: same algorithm, XLA may fuse differently
ATOL_F32 = 1e-3  # float32 vs float64 on well-scaled instances (cond ~1e2): measured 1.4e-4
# Infeasible float32: free coordinates balance multipliers ~penalty (1e3), so the error grows
# like eps32 * 1e3 * |A| / h ~ 1e-3 (p99 measured 1.1e-3); the worst instance is degenerate.
P99_F32_INFEASIBLE, MAX_F32_INFEASIBLE = 5e-3, 0.1
RTOL_GRAD = 1e-5  # central finite differences (eps 1e-6) vs the implicit derivative


# --- instances -----------------------------------------------------------------------------


def random_infeasible(rng, count, n=N_VARS, m=N_ROWS):
    """The first 1..m rows ask for more than max over the box of a_i x."""
    h, g, A, b, lo, hi = random_feasible(rng, count, n, m)
    a_max = np.sum(np.maximum(A * lo[:, None, :], A * hi[:, None, :]), axis=2)
    bad = np.arange(m)[None, :] < rng.integers(1, m + 1, count)[:, None]
    b = np.where(bad, a_max + rng.uniform(0.05, 1.0, (count, m)) * (1 + np.abs(a_max)), b)
    return h, g, A, b, lo, hi


def well_scaled(rng, count, n=N_VARS, m=N_ROWS):
    """Moderate conditioning (h in 0.1..10, unit rows) for the float32 comparison."""
    h = 10.0 ** rng.uniform(-1, 1, (count, n))
    half = rng.uniform(0.2, 1.0, (count, n))
    ctr = rng.uniform(-0.3, 0.3, (count, n))
    lo, hi = ctr - half, ctr + half
    x0 = lo + (hi - lo) * rng.uniform(0.2, 0.8, (count, n))
    A = rng.normal(size=(count, m, n))
    A /= np.linalg.norm(A, axis=2, keepdims=True)
    b = np.einsum("kmn,kn->km", A, x0) - rng.uniform(0.05, 0.5, (count, m))
    g = -h * (x0 + rng.normal(size=(count, n)) * (hi - lo))
    return h, g, A, b, lo, hi


def take(P, i):
    return tuple(a[i] for a in P)


def objective(h, g, x):
    return 0.5 * np.sum(h * x * x, axis=-1) + np.sum(g * x, axis=-1)


@contextlib.contextmanager
def quiet_stdout():
    """OSQP's C code prints polish notes straight to fd 1."""
    fd = os.dup(1)
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(fd, 1)
            os.close(fd)


OSQP_SETTINGS = dict(eps_abs=1e-10, eps_rel=1e-10, polish=True, delta=1e-10, polish_refine_iter=20)
# OSQP's adaptive rho occasionally stalls on these ill-conditioned instances; fixed rho fixes it.
OSQP_RETRIES = (
    dict(),
    dict(rho=1.0, adaptive_rho=False),
    dict(rho=10.0, adaptive_rho=False),
    dict(rho=0.1, adaptive_rho=False),
)


def osqp_solve(P_, q, C, lo_c, hi_c):
    for extra in OSQP_RETRIES:
        solver = osqp.OSQP()
        solver.setup(P_, q, C, lo_c, hi_c, verbose=False, max_iter=50_000, **OSQP_SETTINGS, **extra)
        res = solver.solve(raise_error=False)
        if res.info.status == "solved":
            return res.x
    return None


def osqp_box_qp(h, g, A, b, lo, hi):
    m, n = A.shape
    C = sp.csc_matrix(np.vstack([A, np.eye(n)]))
    u = np.concatenate([np.full(m, np.inf), hi])
    return osqp_solve(sp.diags(h).tocsc(), g, C, np.concatenate([b, lo]), u)


def osqp_penalised(h, g, A, b, lo, hi, penalty):
    """The stated infeasibility rule with explicit slacks s >= 0: A x + s >= b, + penalty 1^T s."""
    m, n = A.shape
    P_ = sp.block_diag([sp.diags(h), sp.csc_matrix((m, m))]).tocsc()
    C = sp.csc_matrix(np.vstack([np.hstack([A, np.eye(m)]), np.eye(n + m)]))
    lo_c = np.concatenate([b, lo, np.zeros(m)])
    hi_c = np.concatenate([np.full(m, np.inf), hi, np.full(m, np.inf)])
    x = osqp_solve(P_, np.concatenate([g, np.full(m, penalty)]), C, lo_c, hi_c)
    return None if x is None else x[:n]


def slsqp_box_qp(h, g, A, b, lo, hi):
    """SciPy SLSQP in the scaled variable z = sqrt(h) x (identity Hessian: its objective-based
    stopping rule then bounds the error in x uniformly)."""
    sq = np.sqrt(h)
    gs, As = g / sq, A / sq
    res = minimize(
        lambda z: 0.5 * z @ z + gs @ z,
        np.clip(np.zeros_like(h), sq * lo, sq * hi),
        jac=lambda z: z + gs,
        bounds=list(zip(sq * lo, sq * hi, strict=True)),
        constraints=[{"type": "ineq", "fun": lambda z: As @ z - b, "jac": lambda z: As}],
        method="SLSQP",
        options=dict(ftol=1e-12, maxiter=1000),
    )
    return res.x / sq


# --- fixtures ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def solve_batch():
    return jax.jit(jax.vmap(S.solve_box_qp))


@pytest.fixture(scope="module")
def solve_one():
    return jax.jit(S.solve_box_qp)


@pytest.fixture(scope="module")
def feasible():
    return random_feasible(np.random.default_rng(0), N_FEASIBLE)


@pytest.fixture(scope="module")
def feasible_sol(solve_batch, feasible):
    sol = solve_batch(*feasible)
    return jax.tree.map(np.asarray, sol)


@pytest.fixture(scope="module")
def osqp_x(feasible):
    with quiet_stdout():
        xs = [osqp_box_qp(*take(feasible, i)) for i in range(N_FEASIBLE)]
    assert all(x is not None for x in xs), "OSQP failed on a reference instance"
    return np.stack(xs)


# --- float64 math on 10,000 feasible instances ---------------------------------------------


def test_feasible_instances_cover_active_sets(feasible, feasible_sol):
    """Guards the generator: 0-3 active rows and many active box coordinates all occur."""
    _, _, _, _, lo, hi = feasible
    n_rows = np.bincount((feasible_sol.y > 0).sum(1), minlength=N_ROWS + 1)
    n_box = ((feasible_sol.x <= lo) | (feasible_sol.x >= hi)).sum(1)
    assert np.all(n_rows >= 100), n_rows
    assert n_box.mean() > 4 and np.any(n_box >= 12)


def test_feasible_all_solved_within_budget(feasible_sol):
    assert np.all(feasible_sol.status == S.SOLVED)
    worst = int(feasible_sol.iterations.max())
    print(f"worst-case Newton iterations on {N_FEASIBLE} instances: {worst}")
    assert worst <= WORST_ITERS


def test_box_bounds_hold_exactly(feasible, feasible_sol):
    _, _, _, _, lo, hi = feasible
    assert np.all(feasible_sol.x >= lo) and np.all(feasible_sol.x <= hi)


def test_kkt_conditions(feasible, feasible_sol):
    h, g, A, b, lo, hi = feasible
    x, y = feasible_sol.x, feasible_sol.y
    r = b - np.einsum("kmn,kn->km", A, x)  # row slack (<= 0 when the row holds)
    row_mag = 1 + np.abs(b) + np.einsum("kmn,kn->km", np.abs(A), np.abs(x))
    s = h * x + g - np.einsum("kmn,km->kn", A, y)  # = z_lo - z_hi
    s_mag = 1 + np.abs(h * x) + np.abs(g) + np.einsum("kmn,km->kn", np.abs(A), y)
    at_lo, at_hi = x <= lo, x >= hi
    assert np.all(y >= 0)  # dual feasibility (rows)
    assert np.all(r <= REL_KKT * row_mag)  # primal feasibility
    assert np.all(np.abs(y * r) <= REL_KKT * row_mag * (1 + y))  # complementarity
    free = ~(at_lo | at_hi)
    assert np.all(np.abs(np.where(free, s, 0)) <= REL_KKT * s_mag)  # stationarity
    assert np.all(np.where(at_lo & ~at_hi, s, 0) >= -REL_KKT * s_mag)  # box multiplier signs
    assert np.all(np.where(at_hi & ~at_lo, s, 0) <= REL_KKT * s_mag)
    assert np.all(feasible_sol.kkt_residual <= REL_KKT * row_mag.max(1) * (1 + y.max(1)))
    assert np.all(feasible_sol.max_violation <= REL_KKT * row_mag.max(1))


def test_matches_osqp(feasible_sol, osqp_x):
    err = np.abs(feasible_sol.x - osqp_x).max()
    print(f"max |x - x_osqp| over {N_FEASIBLE} instances: {err:.2e}")
    assert err <= ATOL_X_REF


def test_matches_scipy_slsqp(feasible, feasible_sol):
    x_ref = np.stack([slsqp_box_qp(*take(feasible, i)) for i in range(N_SCIPY)])
    err = np.abs(feasible_sol.x[:N_SCIPY] - x_ref).max()
    print(f"max |x - x_slsqp| over {N_SCIPY} instances: {err:.2e}")
    assert err <= ATOL_X_REF


def test_python_loop_equals_jit_equals_vmap(feasible, feasible_sol, solve_one):
    """Op-by-op (eager) and jitted single solves reproduce the vmapped batch."""
    hard = np.argsort(feasible_sol.iterations)[-6:]  # include the longest solves
    for i in np.concatenate([np.arange(24), hard]):
        args = take(feasible, i)
        sols = [solve_one(*args)] + ([S.solve_box_qp(*args)] if i < 2 or i == hard[-1] else [])
        for sol in sols:
            np.testing.assert_allclose(sol.x, feasible_sol.x[i], rtol=0, atol=ATOL_LOOP)
            np.testing.assert_allclose(sol.y, feasible_sol.y[i], rtol=1e-9, atol=ATOL_LOOP)
            assert int(sol.status) == feasible_sol.status[i]


def test_warm_start_converges_at_once(feasible, feasible_sol, solve_batch):
    P = tuple(a[:500] for a in feasible)
    warm = jax.jit(jax.vmap(lambda *a: S.solve_box_qp(*a[:6], y_init=a[6])))(
        *P, feasible_sol.y[:500]
    )
    assert np.all(np.asarray(warm.iterations) <= 1)
    np.testing.assert_allclose(warm.x, feasible_sol.x[:500], atol=1e-12)


def test_max_iter_status(feasible, feasible_sol):
    i = int(np.argmax(feasible_sol.iterations))
    sol = jax.jit(functools.partial(S.solve_box_qp, max_iter=1))(*take(feasible, i))
    assert int(sol.status) == S.MAX_ITER and int(sol.iterations) == 1
    _, _, _, _, lo, hi = take(feasible, i)
    assert np.all(np.isfinite(sol.x)) and np.all((sol.x >= lo) & (sol.x <= hi))


# --- infeasible rows, bad input, masked rows -----------------------------------------------


@pytest.fixture(scope="module")
def infeasible():
    return random_infeasible(np.random.default_rng(1), 300)


def test_infeasible_least_l1_violation(solve_batch, infeasible):
    """Default penalty: status INFEASIBLE and the total violation equals the minimum over the box
    (scipy linprog on min 1^T s, A x + s >= b, s >= 0)."""
    sol = jax.tree.map(np.asarray, solve_batch(*infeasible))
    _, _, A, b, lo, hi = infeasible
    assert np.all(sol.status == S.INFEASIBLE)
    assert np.all(np.isfinite(sol.x)) and np.all((sol.x >= lo) & (sol.x <= hi))
    row_viol = np.maximum(b - np.einsum("kmn,kn->km", A, sol.x), 0)
    np.testing.assert_allclose(sol.max_violation, row_viol.max(1), rtol=1e-12)
    viol = row_viol.sum(1)
    m, n = N_ROWS, N_VARS
    for i in range(len(b)):
        lp = linprog(
            np.concatenate([np.zeros(n), np.ones(m)]),
            A_ub=np.hstack([-A[i], -np.eye(m)]),
            b_ub=-b[i],
            bounds=[*zip(lo[i], hi[i], strict=True), *[(0, None)] * m],
            method="highs",
        )
        assert lp.status == 0
        assert viol[i] - lp.fun <= 1e-6 * (1 + lp.fun)


@pytest.mark.parametrize("penalty", [10.0, 100.0])
def test_infeasible_matches_penalised_osqp(infeasible, penalty):
    """The stated rule, independently: OSQP on the explicit L1-slack problem."""
    P = tuple(a[:100] for a in infeasible)
    sol = jax.jit(jax.vmap(functools.partial(S.solve_box_qp, penalty=penalty)))(*P)
    assert np.all(np.asarray(sol.status) == S.INFEASIBLE)
    with quiet_stdout():
        refs = [osqp_penalised(*take(P, i), penalty) for i in range(100)]
    checked = [i for i, x in enumerate(refs) if x is not None]
    assert len(checked) >= 95
    err = max(np.abs(np.asarray(sol.x[i]) - refs[i]).max() for i in checked)
    assert err <= ATOL_X_REF


def _one_feasible(seed=7, m=N_ROWS):
    return tuple(a[0] for a in random_feasible(np.random.default_rng(seed), 1, m=m))


@pytest.mark.parametrize("field", range(6))
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_input_holds(solve_one, field, bad):
    args = [np.array(a) for a in _one_feasible()]
    args[field].flat[1] = bad
    sol = solve_one(*args)
    lo, hi = args[4], args[5]
    box_ok = np.isfinite(lo) & np.isfinite(hi)
    assert int(sol.status) == S.INVALID_INPUT
    assert np.all(np.isfinite(sol.x)) and np.all(np.asarray(sol.y) == 0)
    np.testing.assert_array_equal(sol.x, np.where(box_ok, np.clip(0.0, lo, hi), 0.0))


def test_invalid_h_or_box_holds(solve_one):
    h, g, A, b, lo, hi = _one_feasible()
    h_zero = h.copy()
    h_zero[0] = 0.0
    for args in [(h_zero, g, A, b, lo, hi), (-h, g, A, b, lo, hi), (h, g, A, b, hi, lo)]:
        sol = solve_one(*args)
        assert int(sol.status) == S.INVALID_INPUT and np.all(np.isfinite(sol.x))
    lo_shift, hi_shift = lo + 2.0, hi + 2.0  # 0 outside the box: the hold is clipped into it
    sol = solve_one(h, g * np.nan, A, b, lo_shift, hi_shift)
    assert int(sol.status) == S.INVALID_INPUT
    np.testing.assert_array_equal(sol.x, np.clip(0.0, lo_shift, hi_shift))


def test_bad_warm_start_and_penalty(solve_one):
    args = _one_feasible()
    ref = solve_one(*args)
    sol = S.solve_box_qp(*args, y_init=np.array([np.nan, -1.0, np.inf]))
    assert int(sol.status) == S.SOLVED
    np.testing.assert_allclose(sol.x, ref.x, atol=1e-12)
    for penalty in (0.0, -1.0, np.nan):
        assert int(S.solve_box_qp(*args, penalty=penalty).status) == S.INVALID_INPUT
    for kwargs in (dict(max_iter=-1), dict(max_iter=2.5), dict(tol=0.0)):
        with pytest.raises(ValueError, match=r"max_iter|tol"):
            S.solve_box_qp(*args, **kwargs)


def test_invalid_member_does_not_affect_batch(feasible, feasible_sol, solve_batch):
    P = [np.array(a[:64]) for a in feasible]
    P[2][5, 1, 2] = np.nan
    sol = solve_batch(*P)
    assert int(sol.status[5]) == S.INVALID_INPUT
    keep = np.arange(64) != 5
    np.testing.assert_allclose(np.asarray(sol.x)[keep], feasible_sol.x[:64][keep], atol=1e-12)


def test_invalid_input_gradient_is_finite():
    h, g, A, b, lo, hi = _one_feasible()
    A = A.copy()
    A[0, 0] = np.nan
    grad = jax.jit(jax.grad(lambda g_: jnp.sum(S.solve_box_qp(h, g_, A, b, lo, hi).x ** 2)))(g)
    assert np.all(np.isfinite(grad))


@pytest.mark.parametrize("keep", [(True, False, True), (False, True, False), (False,) * 3])
def test_row_mask_equals_dropping_rows(feasible, keep):
    keep = np.array(keep)
    P = tuple(a[:200] for a in feasible)
    h, g, A, b, lo, hi = P
    A_nan = np.where(keep[None, :, None], A, np.nan)  # masked rows are ignored, even NaN
    mask = np.broadcast_to(keep, b.shape)
    masked = jax.jit(jax.vmap(S.solve_box_qp))(h, g, A_nan, b, lo, hi, mask)
    if keep.any():
        ref = jax.jit(jax.vmap(S.solve_box_qp))(h, g, A[:, keep], b[:, keep], lo, hi)
        ref_x, ref_y = np.asarray(ref.x), np.asarray(ref.y)
    else:
        ref_x, ref_y = np.clip(-g / h, lo, hi), np.zeros((200, 0))
    np.testing.assert_allclose(masked.x, ref_x, atol=1e-12)
    np.testing.assert_allclose(np.asarray(masked.y)[:, keep], ref_y, atol=1e-9, rtol=1e-9)
    assert np.all(np.asarray(masked.y)[:, ~keep] == 0)
    assert np.all(np.asarray(masked.status) == S.SOLVED)


# --- gradients -----------------------------------------------------------------------------


def _stable_instances(feasible, feasible_sol, count, margin=1e-3):
    """Instances whose active set survives a finite-difference perturbation."""
    h, g, A, b, lo, hi = feasible
    x, y = feasible_sol.x, feasible_sol.y
    u = (np.einsum("kmn,km->kn", A, y) - g) / h
    box_margin = np.minimum(np.abs(u - lo), np.abs(u - hi)).min(1)
    r = b - np.einsum("kmn,kn->km", A, x)
    row_margin = np.where(y > 0, y, -r).min(1)
    ok = np.where((box_margin > margin) & (row_margin > margin))[0]
    n_act = (y[ok] > 0).sum(1)
    picks = [ok[n_act == k][: count // 4 + 1] for k in range(N_ROWS + 1)]  # every row count
    return np.concatenate(picks)[:count]


def test_gradients_match_finite_differences(feasible, feasible_sol):
    idx = _stable_instances(feasible, feasible_sol, 8)
    assert len(idx) == 8

    x_of = jax.jit(lambda *args: S.solve_box_qp(*args).x)
    y_of = jax.jit(lambda *args: S.solve_box_qp(*args).y)
    for i in idx:
        args = take(feasible, i)
        for f in (x_of, y_of):
            check_grads(f, args, order=1, modes=("fwd", "rev"), eps=1e-6, rtol=RTOL_GRAD)


def test_gradient_wrt_penalty_on_infeasible(infeasible):
    """Rows at the multiplier cap move x with the penalty (dy_i = d penalty on those rows)."""
    args = take(infeasible, 0)

    f = jax.jit(lambda penalty: S.solve_box_qp(*args, penalty=penalty).x)

    penalty = jnp.asarray(10.0)
    assert np.abs(jax.jacfwd(f)(penalty)).max() > 1e-3  # the check below is not vacuous
    check_grads(f, (penalty,), order=1, modes=("fwd", "rev"), eps=1e-6, rtol=RTOL_GRAD)


def test_gradient_under_vmap_and_jit(feasible, feasible_sol):
    idx = _stable_instances(feasible, feasible_sol, 8)
    P = tuple(a[idx] for a in feasible)

    def loss(g, h, A, b, lo, hi):
        return jnp.sum(S.solve_box_qp(h, g, A, b, lo, hi).x ** 2)

    batched = jax.jit(jax.vmap(jax.grad(loss)))(P[1], P[0], *P[2:])
    grad_one = jax.jit(jax.grad(loss))
    for k in range(len(idx)):
        single = grad_one(P[1][k], P[0][k], *(a[k] for a in P[2:]))
        np.testing.assert_allclose(batched[k], single, rtol=1e-9, atol=1e-12)


# --- float32 -------------------------------------------------------------------------------


def test_float32_agrees_with_float64():
    P = well_scaled(np.random.default_rng(5), 2_000)
    sol64 = jax.jit(jax.vmap(S.solve_box_qp))(*P)
    sol32 = jax.jit(jax.vmap(S.solve_box_qp))(*(a.astype(np.float32) for a in P))
    assert sol32.x.dtype == jnp.float32
    assert np.all(np.asarray(sol32.status) == S.SOLVED)
    _, _, _, _, lo, hi = (a.astype(np.float32) for a in P)
    assert np.all((np.asarray(sol32.x) >= lo) & (np.asarray(sol32.x) <= hi))
    err = np.abs(np.asarray(sol32.x, np.float64) - np.asarray(sol64.x))
    assert err.max() <= ATOL_F32
    assert np.median(err.max(1)) <= 1e-5


def test_float32_infeasible_agrees_with_float64():
    """float32 uses DEFAULT_PENALTY_F32; compare with float64 at that same penalty."""
    rng = np.random.default_rng(6)
    h, g, A, b, lo, hi = well_scaled(rng, 2_000)
    a_max = np.sum(np.maximum(A * lo[:, None, :], A * hi[:, None, :]), axis=2)
    b = np.where(np.arange(N_ROWS) == 0, a_max + rng.uniform(0.05, 1.0, a_max.shape), b)
    P = (h, g, A, b, lo, hi)
    sol32 = jax.jit(jax.vmap(S.solve_box_qp))(*(a.astype(np.float32) for a in P))
    solve64 = functools.partial(S.solve_box_qp, penalty=S.DEFAULT_PENALTY_F32)
    sol64 = jax.jit(jax.vmap(solve64))(*P)
    assert np.all(np.asarray(sol32.status) == S.INFEASIBLE)
    assert np.all(np.asarray(sol64.status) == S.INFEASIBLE)
    err = np.abs(np.asarray(sol32.x, np.float64) - np.asarray(sol64.x)).max(1)
    print(f"float32 infeasible: p99 {np.percentile(err, 99):.1e}, max {err.max():.1e}")
    assert np.percentile(err, 99) <= P99_F32_INFEASIBLE and err.max() <= MAX_F32_INFEASIBLE


# --- hypothesis invariants -----------------------------------------------------------------


_SOLVE = jax.jit(S.solve_box_qp)  # one compile per row count m


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), m=st.sampled_from([1, 2, 3, 4]))
def test_property_feasible_instances(seed, m):
    rng = np.random.default_rng(seed)
    h, g, A, b, lo, hi = (a[0] for a in random_feasible(rng, 1, m=m))
    sol = _SOLVE(h, g, A, b, lo, hi)
    x = np.asarray(sol.x)
    assert int(sol.status) == S.SOLVED
    assert np.all((x >= lo) & (x <= hi))
    mag = 1 + np.abs(b) + np.abs(A) @ np.abs(x)
    assert np.all(A @ x - b >= -REL_KKT * mag)
    # No random feasible point does better.
    pts = lo + (hi - lo) * rng.uniform(size=(2_000, len(h)))
    pts = pts[np.all(pts @ A.T - b >= 0, axis=1)]
    f_x = objective(h, g, x)
    assert np.all(f_x <= objective(h, g, pts) + 1e-9 * (1 + abs(f_x)))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), m=st.sampled_from([2, 3]))
def test_property_infeasible_instances(seed, m):
    rng = np.random.default_rng(seed)
    h, g, A, b, lo, hi = (a[0] for a in random_infeasible(rng, 1, m=m))
    sol = _SOLVE(h, g, A, b, lo, hi)
    x = np.asarray(sol.x)
    assert int(sol.status) == S.INFEASIBLE
    assert np.all(np.isfinite(x)) and np.all((x >= lo) & (x <= hi))
    viol = np.maximum(b - A @ x, 0).sum()
    pts = lo + (hi - lo) * rng.uniform(size=(2_000, len(h)))
    assert np.all(viol <= np.maximum(b - pts @ A.T, 0).sum(1) + 1e-9)


# --- dense fallback ------------------------------------------------------------------------


def _dense_instances(seed, count):
    rng = np.random.default_rng(seed)
    _, g, A, b, lo, hi = well_scaled(rng, count)
    Q = np.linalg.qr(rng.normal(size=(count, N_VARS, N_VARS)))[0]
    H = np.einsum("kij,kj,klj->kil", Q, 10.0 ** rng.uniform(-1, 1, (count, N_VARS)), Q)
    return H, g, A, b, lo, hi


def test_dense_matches_osqp():
    P = _dense_instances(11, 8)
    sol = jax.jit(jax.vmap(solve_dense_qp))(*P)
    assert np.all(np.asarray(sol.status) == S.SOLVED)
    H, g, A, b, lo, hi = P
    assert np.all((np.asarray(sol.x) >= lo) & (np.asarray(sol.x) <= hi))
    with quiet_stdout():
        for i in range(len(H)):
            n = N_VARS
            C = sp.csc_matrix(np.vstack([A[i], np.eye(n)]))
            u = np.concatenate([np.full(N_ROWS, np.inf), hi[i]])
            ref = osqp_solve(sp.csc_matrix(H[i]), g[i], C, np.concatenate([b[i], lo[i]]), u)
            np.testing.assert_allclose(sol.x[i], ref, atol=ATOL_X_REF)


def test_dense_diagonal_equals_box_solver(feasible, feasible_sol):
    P = tuple(a[:8] for a in feasible)
    H = np.stack([np.diag(h) for h in P[0]])
    sol = jax.jit(jax.vmap(solve_dense_qp))(H, *P[1:])
    np.testing.assert_allclose(sol.x, feasible_sol.x[:8], atol=ATOL_X_REF)


def test_dense_infeasible_and_invalid(infeasible):
    h, g, A, b, lo, hi = take(infeasible, 0)
    solve = jax.jit(solve_dense_qp)
    sol = solve(np.diag(h), g, A, b, lo, hi)
    ref = S.solve_box_qp(h, g, A, b, lo, hi)
    assert int(sol.status) == S.INFEASIBLE
    np.testing.assert_allclose(sol.x, ref.x, atol=ATOL_X_REF)
    bad = solve(np.diag(h) * np.nan, g, A, b, lo, hi)
    assert int(bad.status) == S.INVALID_INPUT and np.all(np.isfinite(bad.x))
