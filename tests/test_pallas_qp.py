"""gms_jax.control.pallas_qp: the batched solve with its Newton loop in one Pallas kernel, run in
Pallas' interpreter on the CPU, against the vmapped `solver.solve_box_qp` (the same method):
x, y, status and iterations on feasible, infeasible, masked, warm-started, invalid and padded
batches in float64 and float32, and the implicit derivative. (Its GPU lowering and speed:
`experiments/bench_qp.py` on a GPU.)"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gms_jax.bench.qp_problems import random_feasible
from gms_jax.control import solver as S
from gms_jax.control.pallas_qp import solve_box_qp_batch
from tests.test_solver import random_infeasible, well_scaled

BLOCK = 32  # small blocks: several kernel programs and a padded last one per batch
# The kernel sums over n in index order, XLA in its own: the same iterates to rounding. Measured
# in float64: x within 5e-14 on feasible and 2.2e-9 on infeasible instances (the L1 rule's
# multipliers at the penalty cap amplify rounding); in float32 3e-6 on well-scaled ones.
ATOL_F64, ATOL_F32 = 1e-8, 1e-4
SAME_ITERATIONS = 0.97  # share with the vmapped solve's count (99 % measured: a rounding-level
# difference can move the tolerance test by one iteration)
RTOL_GRAD = 1e-7  # the same implicit derivative, at final iterates equal to rounding


def kernel(*args, **kw):
    return solve_box_qp_batch(*args, block=BLOCK, interpret=True, **kw)


@pytest.fixture(scope="module")
def mixed():
    """Feasible and infeasible float64 instances, 100 of them (not a multiple of BLOCK)."""
    rng = np.random.default_rng(7)
    a, b = random_feasible(rng, 60), random_infeasible(rng, 40)
    return tuple(np.concatenate([x, y]) for x, y in zip(a, b, strict=True))


@pytest.fixture(scope="module")
def mixed_solved(mixed):
    ref = jax.jit(jax.vmap(S.solve_box_qp))(*mixed)
    out = jax.jit(kernel)(*mixed)
    return jax.tree.map(np.asarray, ref), jax.tree.map(np.asarray, out)


def test_float64_same_solutions(mixed_solved):
    ref, out = mixed_solved
    assert out.x.dtype == np.float64 and out.x.shape == ref.x.shape
    np.testing.assert_array_equal(out.status, ref.status)
    assert set(np.unique(out.status)) == {S.SOLVED, S.INFEASIBLE}
    np.testing.assert_allclose(out.x, ref.x, rtol=0, atol=ATOL_F64)
    np.testing.assert_allclose(out.y, ref.y, rtol=ATOL_F64, atol=ATOL_F64)
    assert np.mean(out.iterations == ref.iterations) >= SAME_ITERATIONS
    np.testing.assert_allclose(out.kkt_residual, ref.kkt_residual, atol=ATOL_F64)


def test_float32_masked_warm_started_and_invalid():
    rng = np.random.default_rng(3)
    P = [np.asarray(v, np.float32) for v in well_scaled(rng, 70)]
    mask = rng.random((70, 3)) < 0.7
    y_init = rng.uniform(0, 2, (70, 3)).astype(np.float32)
    P[1][5, 2] = np.nan  # an invalid instance: the hold command
    P[2][9, 0, :] = np.nan  # a masked-off NaN row is ignored
    mask[9, 0] = False
    ref = jax.jit(jax.vmap(S.solve_box_qp))(*P, mask, y_init=y_init)
    out = jax.jit(lambda *a: kernel(*a[:6], a[6], y_init=a[7]))(*P, mask, y_init)
    np.testing.assert_array_equal(out.status, ref.status)
    assert out.status[5] == S.INVALID_INPUT and out.status[9] != S.INVALID_INPUT
    np.testing.assert_allclose(out.x, ref.x, atol=ATOL_F32)
    assert np.all(np.isfinite(np.asarray(out.x)))


def test_implicit_derivative_matches():
    """d x / d g through the batch: the kernel's iterate is not differentiated (as the vmapped
    solve's), `solver`'s implicit derivative on its final active set is."""
    P = random_feasible(np.random.default_rng(11), 8)

    def total(fn, g):
        return jnp.sum(fn(P[0], g, *P[2:]).x ** 2)

    ref = jax.grad(lambda g: total(jax.vmap(S.solve_box_qp), g))(P[1])
    out = jax.grad(lambda g: total(kernel, g))(P[1])
    assert np.abs(np.asarray(ref)).max() > 0
    np.testing.assert_allclose(out, ref, rtol=RTOL_GRAD, atol=1e-10)


def test_bad_arguments_named():
    P = random_feasible(np.random.default_rng(0), 4)
    with pytest.raises(ValueError, match="block"):
        solve_box_qp_batch(*P, block=48)
    with pytest.raises(ValueError, match="A must be"):
        solve_box_qp_batch(*P[:2], P[2][0], *P[3:])
    with pytest.raises(ValueError, match="max_iter"):
        solve_box_qp_batch(*P, max_iter=-1)


def test_cpu_default_is_the_vmapped_solve():
    P = random_feasible(np.random.default_rng(1), 5)
    out = solve_box_qp_batch(*P)  # (no GPU here: the vmapped solve_box_qp)
    ref = jax.vmap(S.solve_box_qp)(*P)
    np.testing.assert_array_equal(np.asarray(out.x), np.asarray(ref.x))


def test_iteration_cap_as_the_vmapped_solve(mixed):
    """max_iter = 1: each problem stops after at most one step, with the vmapped solve's
    statuses (MAX_ITER where one step does not converge) and iterates."""
    ref = jax.vmap(lambda *a: S.solve_box_qp(*a, max_iter=1))(*mixed)
    out = kernel(*mixed, max_iter=1)
    assert int(np.max(out.iterations)) == 1
    assert {S.MAX_ITER, S.SOLVED} <= set(np.unique(np.asarray(out.status)).tolist())
    np.testing.assert_array_equal(out.status, ref.status)
    np.testing.assert_array_equal(out.iterations, ref.iterations)
    np.testing.assert_allclose(out.x, ref.x, rtol=0, atol=ATOL_F64)
