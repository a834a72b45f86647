"""The C kernel of the step's QP assembly (native/problem.c) against the numpy code of
`Controller._problem` / `_rows`, for the three row kinds."""

import numpy as np
import pytest

from gms_jax.realtime import Controller, native

pytestmark = pytest.mark.skipif(native.problem is None, reason="the problem kernel is not built")


KINDS = [("log_barrier_qp", "log"), ("log_barrier_qp", "paper"), ("cbf_qp", "log")]


@pytest.mark.parametrize(("method", "barrier"), KINDS)
def test_problem_matches_numpy(bundle, robot, method, barrier):
    """200 random steps (joints past their limits, task terms beyond the clip, rows free,
    inactive, non-finite): g, the box, A, b, the switched-on rows, the clipped task term and
    the finite flag equal the numpy code's."""
    ours = Controller.from_bundle(bundle, deadline_s=10.0)
    ref = Controller.from_bundle(bundle, deadline_s=10.0, kernels="numpy")
    for rt in (ours, ref):
        rt.method, rt.barrier = method, barrier
        rt._activations[:2] = 0.05  # two rows switched off from 5 cm up
    rng = np.random.default_rng(2)
    lo, hi = np.asarray(robot.q_min), np.asarray(robot.q_max)
    R = ours._no_rows.shape[0]
    for i in range(200):
        q = rng.uniform(lo - 0.02, hi + 0.02)
        q_de = q + rng.normal(0, 0.05, 14)
        dq_task = rng.normal(0, 0.02, 14)
        d = rng.uniform(-0.01, 0.4, R)
        d[rng.random(R) < 0.2] = np.inf
        grad = rng.normal(size=(R, 14))
        if i % 50 == 7:
            d[3] = np.nan
        if i % 50 == 9:
            grad[1, 2] = np.inf
        task_ours, task_ref = dq_task.copy(), dq_task.copy()
        got = ours._problem(q, q_de, task_ours, d, grad)
        want = ref._problem(q, q_de, task_ref, d, grad)
        np.testing.assert_array_equal(task_ours, task_ref)
        for name, a, b in zip(("g", "lo", "hi", "A", "b", "on"), got[:6], want[:6], strict=True):
            if not want[6] and name in ("A", "b"):  # a hold follows: only where finite
                a, b = np.where(np.isfinite(b), a, 0.0), np.where(np.isfinite(b), b, 0.0)
            np.testing.assert_allclose(a, b, rtol=1e-15, atol=0, err_msg=name)
        assert got[6] == want[6]
    with pytest.raises(ValueError, match="kind"):
        native.problem.problem(*[np.zeros(14)] * 3, np.zeros(2), np.zeros((2, 14)),
                               *[np.zeros(14)] * 5, 1.0, 1.0, np.zeros(2), np.zeros(2), 1e-4, 3,
                               0.9, *[np.empty(14)] * 3, np.empty((2, 14)), np.empty(2),
                               np.empty(2, bool))  # fmt: skip
