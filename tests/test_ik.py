"""Damped-least-squares IK of both TCPs: convergence, limits, robustness, batching."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gms_jax import robot as R
from gms_jax.robot import rotation_error

TOL_POS = 1e-4  # [m] the brief's convergence bar (the paper's q_de needs ~1 mm)
TOL_ROT = 1e-3  # [rad]
ATOL_ROT_LOG = 1e-12  # float64 axis-angle vs SciPy: a few rounding errors of unit entries
ATOL_LOOP = 1e-12  # vmap vs per-sample loop: same ops, different batching
N = 48
ITERS = 300  # enough for near-singular targets at damping 0.01


@pytest.fixture(scope="module")
def solve():
    """jit(vmap(ik_dls)) with damping traced, compiled once for the module."""

    def one(robot, q, p, r, damping):
        return R.ik_dls(robot, q, p, r, iters=ITERS, damping=damping)

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, None)))


@pytest.fixture(scope="module")
def reachable(robot, random_q):
    """Targets from FK of random q; starts perturbed by ~0.1 rad and clamped to the limits."""
    q_true = jnp.asarray(random_q[:N])
    p, r = jax.vmap(R.tcp_pose, in_axes=(None, 0))(robot, q_true)
    rng = np.random.default_rng(1)
    q_start = np.clip(random_q[:N] + rng.normal(scale=0.1, size=(N, 14)), robot.q_min, robot.q_max)
    return q_true, jnp.asarray(q_start), p, r


def test_rotation_error_matches_scipy_up_to_pi():
    rng = np.random.default_rng(0)
    angles = np.concatenate([[0.0, 1e-8, np.pi - 1e-6, np.pi], rng.uniform(0, np.pi, 60)])
    axes = rng.normal(size=(len(angles), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    r0 = Rotation.random(len(angles), random_state=2).as_matrix()
    r_target = Rotation.from_rotvec(axes * angles[:, None]).as_matrix() @ r0
    vec = jax.vmap(rotation_error)(jnp.asarray(r_target), jnp.asarray(r0))
    angle = np.linalg.norm(np.asarray(vec), axis=1)
    np.testing.assert_allclose(angle, angles, atol=ATOL_ROT_LOG, rtol=0)
    # At exactly pi both signs of the axis are the same rotation.
    ok = np.abs(angles - np.pi) > 1e-3
    np.testing.assert_allclose(vec[ok], (axes * angles[:, None])[ok], atol=ATOL_ROT_LOG, rtol=0)
    same = Rotation.from_rotvec(np.array(vec)).as_matrix()
    np.testing.assert_allclose(same @ r0, r_target, atol=1e-9, rtol=0)


def test_reachable_targets_converge(robot, solve, reachable):
    q_true, q_start, p, r = reachable
    # Along a direction of singular value s, DLS contracts the error by l^2 / (s^2 + l^2) per
    # iteration (damping l): for s > l / 2 that is <= 0.8, i.e. < 1e-20 after 300 iterations. So
    # the default damping is asserted away from singularities, a small damping on all targets.
    sv_min = np.linalg.svd(np.asarray(jax.vmap(R.jacobian, (None, 0))(robot, q_true)))[1].min(
        axis=(1, 2)
    )
    regular = sv_min > 0.05 / 2
    assert regular.sum() >= N // 3
    res = solve(robot, q_start, p, r, 0.05)
    assert np.asarray(res.pos_error)[regular].max() < TOL_POS
    assert np.asarray(res.rot_error)[regular].max() < TOL_ROT
    res = solve(robot, q_start, p, r, 0.01)
    assert np.asarray(res.pos_error).max() < TOL_POS
    assert np.asarray(res.rot_error).max() < TOL_ROT
    # The reported errors are those of the returned q.
    p_q, _ = jax.vmap(R.tcp_pose, in_axes=(None, 0))(robot, res.q)
    np.testing.assert_allclose(res.pos_error, np.linalg.norm(p - p_q, axis=-1), atol=1e-12)


def test_limits_hold_and_unreachable_targets_stay_finite(robot, solve):
    rng = np.random.default_rng(3)
    lo, hi = np.asarray(robot.q_min), np.asarray(robot.q_max)
    # Starts outside the limits, targets 3 m away in random directions with random rotations.
    q_start = rng.uniform(lo - 1.0, hi + 1.0, size=(N, 14))
    direction = rng.normal(size=(N, 2, 3))
    p = 3.0 * direction / np.linalg.norm(direction, axis=-1, keepdims=True)
    r = Rotation.random(2 * N, random_state=4).as_matrix().reshape(N, 2, 3, 3)
    res = solve(robot, jnp.asarray(q_start), jnp.asarray(p), jnp.asarray(r), 0.05)
    q = np.asarray(res.q)
    assert np.all(np.isfinite(q)) and np.all(q >= lo) and np.all(q <= hi)
    assert np.all(np.isfinite(res.pos_error)) and np.all(np.isfinite(res.rot_error))
    # Each TCP reaches < 1.2 m from its base and the bases are 0.7 m apart, so > 1.1 m of the
    # 3 m must remain, and be reported.
    assert np.asarray(res.pos_error).min() > 1.0
    assert np.all(np.asarray(res.rot_error) <= np.pi + 1e-12)


def test_vmap_equals_loop(robot, solve, reachable):
    _, q_start, p, r = reachable
    batched = solve(robot, q_start[:4], p[:4], r[:4], 0.05)
    single = jax.jit(lambda q, p, r: R.ik_dls(robot, q, p, r, iters=ITERS))
    for i in range(4):
        one = single(q_start[i], p[i], r[i])
        np.testing.assert_allclose(one.q, batched.q[i], atol=ATOL_LOOP, rtol=0)
        np.testing.assert_allclose(one.pos_error, batched.pos_error[i], atol=ATOL_LOOP, rtol=0)


def test_step_clip_bounds_each_iteration(robot, reachable):
    _, q_start, p, r = reachable
    far = p[:8] + jnp.asarray([0.0, 0.0, 0.5])  # far enough that the raw step exceeds 0.02
    step = jax.jit(jax.vmap(lambda q, p, r: R.ik_dls(robot, q, p, r, iters=1, step_clip=0.02)))
    dq = np.abs(np.asarray(step(q_start[:8], far, r[:8]).q - q_start[:8]))
    assert dq.max() <= 0.02 + 1e-12
    assert dq.max() > 0.019  # the clip is active, so the bound above is not vacuous


def test_float32_converges(robot32, reachable):
    _, q_start, p, r = reachable
    f = jax.jit(jax.vmap(lambda q, p, r: R.ik_dls(robot32, q, p, r, iters=ITERS, damping=0.01)))
    res = f(*(jnp.asarray(x[:8], jnp.float32) for x in (q_start, p, r)))
    assert res.q.dtype == jnp.float32
    assert np.asarray(res.pos_error).max() < TOL_POS  # float32 eps * 1 m lever ~ 1e-7 m


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"iters": -1}, "iters"), ({"damping": 0.0}, "damping"), ({"step_clip": -0.1}, "step_clip")],
)
def test_bad_arguments_name_the_field(robot, kwargs, field):
    p, r = R.tcp_pose(robot, jnp.zeros(14))
    with pytest.raises(ValueError, match=field):
        R.ik_dls(robot, jnp.zeros(14), p, r, **kwargs)


def test_bad_target_shape(robot):
    with pytest.raises(ValueError, match="target_pos"):
        R.ik_dls(robot, jnp.zeros(14), jnp.zeros(3), jnp.eye(3)[None].repeat(2, 0))
