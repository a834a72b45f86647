"""The C kernel of the realtime QP (gms_jax/realtime/native/qp.c) against its numpy reference
(`solve_box_qp(..., native=False)`) and against OSQP."""

import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from gms_jax.bench.qp_problems import random_feasible
from gms_jax.realtime import native
from gms_jax.realtime import qp as Q

pytestmark = pytest.mark.skipif(native.qp is None, reason="the C kernel _qp is not built")

N_VARS, N_ROWS = 14, 12  # the controller's problem: 14 joints, 12 candidate rows
N_CASES = 200
# The same algorithm in the same float64 operations, summed in other orders (BLAS vs loops):
# x agrees to rounding of the terms that cancel in x = (A^T y - g) / h, y to rounding of its
# largest entry. Measured <= 1.5e-14 on these instances.
RTOL = 1e-12
ATOL_OSQP = 1e-6  # issue 3 acceptance, as tests/test_solver.py
OSQP_SETTINGS = dict(eps_abs=1e-10, eps_rel=1e-10, polish=True, delta=1e-10, polish_refine_iter=20)


def well_conditioned(rng, shift=0.0):
    """A wide box (most coordinates free), dense rows, 4 of the 12 kept: the Newton systems
    stay far from singular, so both solvers take the same steps (with 6 rows kept, 2 in 1000
    capped instances already meet a system singular to working precision and part ways).
    shift > 0 pushes b beyond reach of the box (infeasible: multipliers capped)."""
    h = rng.uniform(0.5, 2.0, N_VARS)
    lo, hi = -rng.uniform(1.0, 2.0, N_VARS), rng.uniform(1.0, 2.0, N_VARS)
    A = rng.normal(size=(N_ROWS, N_VARS))
    x0 = rng.uniform(-0.3, 0.3, N_VARS)
    b = A @ x0 - rng.uniform(-0.5, 0.5, N_ROWS) + shift * np.linalg.norm(A, axis=1)
    g = -h * rng.normal(size=N_VARS) * 0.5 + A.T @ rng.uniform(-1.0, 0.0, N_ROWS)
    mask = np.zeros(N_ROWS, bool)
    mask[rng.choice(N_ROWS, 4, replace=False)] = True
    return h, g, A, b, lo, hi, mask


def bench_instances(rng, count):
    """The solver benchmark's instances at the controller's shape (h over 1e-2..1e2, sparse
    rows, many box-active coordinates), a third of them pushed infeasible, rows half masked."""
    H, G, A, B, LO, HI = random_feasible(rng, count, N_VARS, N_ROWS)
    for k in range(count):
        shift = 2.0 * rng.uniform(size=N_ROWS) * np.linalg.norm(A[k], axis=1) * (k % 3 == 2)
        yield H[k], G[k], A[k], B[k] + shift, LO[k], HI[k], rng.uniform(size=N_ROWS) < 0.5


def solve_both(args, **kwargs):
    return Q.solve_box_qp(*args, native=False, **kwargs), Q.solve_box_qp(*args, **kwargs)


def assert_same_point(ref, got, h, g, A):
    """x and y to RTOL (A: the kept rows, zeros elsewhere); returns the scale of x."""
    x_scale = (np.abs(A).T @ np.abs(ref.y) + np.abs(g)) / h + np.abs(ref.x)
    x_err = np.abs(got.x - ref.x)
    assert np.all(x_err <= RTOL * x_scale), (x_err / np.maximum(x_scale, 1e-300)).max()
    y_scale = 1.0 + np.abs(ref.y).max(initial=0.0)
    np.testing.assert_allclose(got.y, ref.y, rtol=0, atol=RTOL * y_scale)
    return x_scale


def assert_same(ref, got, args, *, values=True):
    """Same status and iteration count; x, y (and the residuals) to RTOL where `values`."""
    h, g, mask = args[0], args[1], args[6]
    A = args[2] if mask is None else np.where(mask[:, None], args[2], 0.0)  # the kept rows
    assert (got.status, got.iterations) == (ref.status, ref.iterations)
    assert got.x.shape == ref.x.shape and got.y.shape == ref.y.shape
    if not values:
        return
    x_scale = assert_same_point(ref, got, h, g, A)
    terms = (np.abs(A) @ np.abs(ref.x)).max(initial=0.0) + (x_scale * h).max()
    for name in ("kkt_residual", "max_violation"):
        assert abs(getattr(got, name) - getattr(ref, name)) <= RTOL * terms, name


# (shift of b, solve_box_qp keywords, the statuses that must occur among the instances)
STEP_CASES = [
    (0.0, {}, {Q.SOLVED}),
    (3.0, {}, {Q.INFEASIBLE}),
    (3.0, {"penalty": 10.0}, {Q.INFEASIBLE}),
    (0.0, {"max_iter": 1}, {Q.SOLVED, Q.MAX_ITER}),
    (0.0, {"max_iter": 2}, {Q.SOLVED, Q.MAX_ITER}),
    (0.0, {"y_init": "random", "penalty": 10.0}, {Q.SOLVED}),  # y_init 50.0 clipped to 10
]


@pytest.mark.parametrize("seed", range(len(STEP_CASES)))
def test_kernel_takes_the_numpy_steps(seed):
    shift, kwargs, expected = STEP_CASES[seed]
    rng = np.random.default_rng(seed)
    statuses = set()
    for _ in range(N_CASES):
        args = well_conditioned(rng, shift)
        kw = dict(kwargs)
        if kw.get("y_init") == "random":  # warm starts, some outside [0, rho] or not finite
            y = rng.uniform(-1.0, 3.0, N_ROWS)
            y[rng.integers(N_ROWS, size=2)] = rng.choice([np.nan, np.inf, -np.inf, 50.0], 2)
            kw["y_init"] = y
        ref, got = solve_both(args, **kw)
        assert_same(ref, got, args)
        statuses.add(ref.status)
    assert expected <= statuses, statuses


def test_kernel_matches_numpy_on_bench_instances():
    counts = {Q.SOLVED: 0, Q.INFEASIBLE: 0, Q.MAX_ITER: 0}
    for k, args in enumerate(bench_instances(np.random.default_rng(1), 600)):
        penalty = (Q.DEFAULT_PENALTY, 10.0)[k % 2]
        ref, got = solve_both(args, penalty=penalty)
        # a run that stops at max_iter has followed long chains of steps whose Newton systems
        # are singular to working precision: there only status and iterations must agree
        assert_same(ref, got, args, values=ref.status != Q.MAX_ITER)
        counts[ref.status] += 1
    assert counts[Q.SOLVED] > 300 and counts[Q.INFEASIBLE] > 100, counts


def test_all_rows_kept_and_capped_converge_to_the_same_point():
    """With every row kept and b out of reach, more rows bind than coordinates stay free: the
    Newton matrices are singular up to the regulariser, their steps differ by rounding (LAPACK
    vs the kernel's elimination), the paths split and iteration counts may differ. Both must
    still reach the same (unique) x and the same y."""
    rng = np.random.default_rng(2)
    both, same_path = 0, 0
    for k in range(N_CASES):
        h, g, A, b, lo, hi, _ = well_conditioned(rng, shift=3.0)
        args = (h, g, A, b, lo, hi, np.ones(N_ROWS, bool))
        ref, got = solve_both(args, penalty=(Q.DEFAULT_PENALTY, 10.0)[k % 2])
        if Q.MAX_ITER in (ref.status, got.status):
            continue
        both += 1
        same_path += ref.iterations == got.iterations
        assert got.status == ref.status == Q.INFEASIBLE
        assert_same_point(ref, got, h, g, A)
    assert both > 0.9 * N_CASES and same_path > 0.8 * both, (both, same_path)


def test_box_only_is_the_closed_form():
    rng = np.random.default_rng(3)
    h, g, A, b, lo, hi, _ = well_conditioned(rng)
    g = 3.0 * g  # some coordinates clipped
    x_box = np.clip(-g / h, lo, hi)
    for args in [
        (h, g, A, b, lo, hi, np.zeros(N_ROWS, bool)),  # every row masked
        (h, g, np.zeros((0, N_VARS)), np.zeros(0), lo, hi, None),  # no rows
    ]:
        ref, got = solve_both(args)
        assert_same(ref, got, args)
        np.testing.assert_array_equal(got.x, x_box)
        assert (got.status, got.kkt_residual, got.max_violation) == (Q.SOLVED, 0.0, 0.0)
        assert not np.any(got.y)
    assert np.any(x_box == lo) or np.any(x_box == hi)


def test_capped_by_a_hair_is_infeasible():
    """x_0 >= 10 needs the multiplier 10 and the penalty is 1e-12 short of it: y sits on the
    cap with r = 1e-12 > 0, a scaled violation (~1e-14) below tol, so only the cap test of the
    stopping rule makes it INFEASIBLE."""
    h, g = np.ones(N_VARS), np.zeros(N_VARS)
    A, b = np.eye(1, N_VARS), np.array([10.0])
    args = (h, g, A, b, np.full(N_VARS, -100.0), np.full(N_VARS, 100.0), None)
    ref, got = solve_both(args, penalty=10.0 - 1e-12)
    assert_same(ref, got, args)
    assert got.status == Q.INFEASIBLE and 0 < got.max_violation < 1e-11


def _spoil(args, name, index, value):
    args = [np.array(a, copy=True) for a in args]
    where = {"h": 0, "g": 1, "A": 2, "b": 3, "lo": 4, "hi": 5}[name]
    args[where][index] = value
    return args


@pytest.mark.parametrize(
    "name, index, value",
    [
        ("g", 3, np.nan),
        ("h", 0, 0.0),
        ("h", 5, -1.0),
        ("lo", 2, 5.0),
        ("A", (0, 1), np.inf),
        ("b", 0, np.nan),
    ],
)
def test_invalid_input_holds_as_numpy(name, index, value):
    h, g, A, b, lo, hi, _ = well_conditioned(np.random.default_rng(4))
    lo[7], hi[8] = -np.inf, np.nan  # boxes that are not sound hold at 0
    lo[9], hi[9] = 0.25, 0.5  # the hold clips 0 into a box that excludes it
    mask = np.ones(N_ROWS, bool)
    args = _spoil((h, g, A, b, lo, hi, mask), name, index, value)
    ref, got = solve_both(args)
    assert got.status == ref.status == Q.INVALID_INPUT
    np.testing.assert_array_equal(got.x, ref.x)
    assert got.x[7] == got.x[8] == 0.0 and got.x[9] == 0.25
    assert got.iterations == 0 and not np.any(got.y)
    assert got.kkt_residual == got.max_violation == np.inf


def test_bad_numbers_on_masked_rows_are_ignored():
    h, g, A, b, lo, hi, mask = well_conditioned(np.random.default_rng(5))
    mask[:2] = False, True
    A[0], b[0] = np.nan, np.inf
    ref, got = solve_both((h, g, A, b, lo, hi, mask))
    assert ref.status == Q.SOLVED
    assert_same(ref, got, (h, g, A, b, lo, hi, mask))
    assert got.y[0] == 0.0


def _kernel_args(n=N_VARS, m=N_ROWS):
    h, g, A, b, lo, hi, mask = well_conditioned(np.random.default_rng(6))
    b = A @ (-g / h) + 0.5  # every row violated at the unconstrained minimiser: iterations > 0
    return dict(h=h[:n], g=g[:n], A=np.ascontiguousarray(A[:m, :n]), b=b[:m], lo=lo[:n],
                hi=hi[:n], mask=mask[:m], y_init=np.zeros(m), x_out=np.empty(n),
                y_out=np.empty(m))  # fmt: skip


def _call(arrays):
    return native.qp.solve(*arrays.values(), 20, Q.DEFAULT_TOL, Q.DEFAULT_PENALTY)


@pytest.mark.parametrize(
    "name, value, message",
    [
        ("h", np.ones(N_VARS, np.float32), "h: expected dtype"),
        ("A", np.zeros((N_VARS, N_ROWS)), "A: expected shape"),
        ("A", np.zeros((N_ROWS, N_VARS))[:, ::2], "A: not a"),
        ("g", np.zeros(N_VARS + 1), "g: expected 14 elements"),
        ("mask", np.ones(N_ROWS, np.float64), "mask: expected dtype"),
        ("y_init", np.zeros(N_ROWS - 1), "y_init: expected 12 elements"),
        ("x_out", np.empty(N_VARS - 1), "x_out: expected 14 elements"),
        ("y_out", np.empty(N_ROWS, np.int64), "y_out: expected dtype"),
    ],
)
def test_wrong_arguments_raise_value_error(name, value, message):
    arrays = _kernel_args()
    status, iterations, _, _ = _call(arrays)  # the good arguments solve
    assert status == Q.SOLVED and iterations > 0
    arrays[name] = value
    with pytest.raises(ValueError, match=message):
        _call(arrays)


def test_warm_start_updated_in_place():
    """y_out may be the y_init array: the kernel reads every input before it writes."""
    arrays = _kernel_args()
    arrays["y_init"] = np.linspace(-1.0, 3.0, N_ROWS)
    separate = _call(dict(arrays, y_init=arrays["y_init"].copy())), arrays["y_out"].copy()
    arrays["y_out"] = arrays["y_init"]
    assert _call(arrays) == separate[0]
    np.testing.assert_array_equal(arrays["y_init"], separate[1])


def test_read_only_output_and_sizes_beyond_the_limits_raise():
    arrays = _kernel_args()
    arrays["x_out"].flags.writeable = False
    with pytest.raises(ValueError, match="x_out: not a writable"):
        _call(arrays)
    big = dict(_kernel_args(), h=np.ones(65), g=np.zeros(65), A=np.zeros((N_ROWS, 65)))
    with pytest.raises(ValueError, match=r"n = 65 must be in 1\.\.64"):
        _call(big)


def osqp_box_qp(h, g, A, b, lo, hi):
    C = sp.csc_matrix(np.vstack([A, np.eye(h.shape[0])]))
    lo_c, hi_c = np.concatenate([b, lo]), np.concatenate([np.full(b.shape[0], np.inf), hi])
    solver = osqp.OSQP()
    solver.setup(sp.diags(h).tocsc(), g, C, lo_c, hi_c, verbose=False, max_iter=50_000,
                 **OSQP_SETTINGS)  # fmt: skip
    res = solver.solve(raise_error=False)
    assert res.info.status == "solved", res.info.status
    return res.x


def test_kernel_agrees_with_osqp():
    rng = np.random.default_rng(7)
    active = 0
    for _ in range(10):
        h, g, A, b, lo, hi, mask = well_conditioned(rng)
        got = Q.solve_box_qp(h, g, A, b, lo, hi, mask)
        assert got.status == Q.SOLVED
        np.testing.assert_allclose(got.x, osqp_box_qp(h, g, A[mask], b[mask], lo, hi),
                                   rtol=0, atol=ATOL_OSQP)  # fmt: skip
        active += int(np.sum(got.y > 0))
    assert active >= 10  # the rows mattered
