"""Whole-robot exact distances (d_env, d_self) against FCL, finite differences and bad input.

FCL gets its capsule poses from C MuJoCo's geom frames, so the comparison is independent of
gms_jax's own kinematics and primitives.
"""

import fcl
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from gms_jax import constants as C
from gms_jax.geometry import oracle as O

ATOL_FCL = 1e-6  # the acceptance figure; FCL's capsule routines are closed-form
ATOL_FD = 1e-6  # central differences in float64, step 1e-6
SPHERE_R = 1e-3  # FCL has no point primitive: a 1 mm sphere, its radius added back


@pytest.fixture(scope="module")
def fns():
    return {
        "env": jax.jit(jax.vmap(O.d_env, in_axes=(None, 0, None, None))),
        "self": jax.jit(jax.vmap(O.d_self, in_axes=(None, 0))),
    }


def _fcl_capsules(m, d, arm):
    objs = []
    for name in C.CAPSULES:
        g = m.geom(C.prefixed(arm, C.capsule_geom(name))).id
        tf = fcl.Transform(d.geom_xmat[g].reshape(3, 3).copy(), d.geom_xpos[g].copy())
        objs.append(fcl.CollisionObject(fcl.Capsule(m.geom_size[g][0], 2 * m.geom_size[g][1]), tf))
    return objs


def _fcl_min(objs_a, objs_b):
    req, best = fcl.DistanceRequest(), np.inf
    for oa in objs_a:
        for ob in objs_b:
            best = min(best, fcl.distance(oa, ob, req, fcl.DistanceResult()))
    return best


def test_d_self_matches_fcl(mj_model, robot, random_q, fns):
    qs = random_q[:150]
    ours = np.asarray(fns["self"](robot, jnp.asarray(qs)).d)
    d = mujoco.MjData(mj_model)
    compared = 0
    for q, mine in zip(qs, ours, strict=True):
        d.qpos[list(robot.qpos_adr)] = q
        mujoco.mj_kinematics(mj_model, d)
        ref = _fcl_min(_fcl_capsules(mj_model, d, "left"), _fcl_capsules(mj_model, d, "right"))
        if ref > 1e-6:  # FCL gives no signed depth for overlaps
            assert abs(mine - ref) < ATOL_FCL, (q, mine, ref)
            compared += 1
        else:
            assert mine <= 1e-6
    assert compared > 100


def test_d_env_matches_fcl(mj_model, robot, random_q, fns):
    rng = np.random.default_rng(1)
    points = rng.uniform([-0.6, -1.2, -0.1], [0.9, 0.6, 1.1], size=(48, 3))
    qs = random_q[:25]
    ours = np.asarray(fns["env"](robot, jnp.asarray(qs), jnp.asarray(points), jnp.ones(48, bool)).d)
    spheres = [fcl.CollisionObject(fcl.Sphere(SPHERE_R), fcl.Transform(p)) for p in points]
    d = mujoco.MjData(mj_model)
    worst = 0.0
    for q, mine in zip(qs, ours, strict=True):
        d.qpos[list(robot.qpos_adr)] = q
        mujoco.mj_kinematics(mj_model, d)
        for a, arm in enumerate(C.ARMS):
            ref = _fcl_min(_fcl_capsules(mj_model, d, arm), spheres) + SPHERE_R
            if ref > 1e-6:
                worst = max(worst, abs(mine[a] - ref))
    assert worst < ATOL_FCL, worst


def test_env_labels_agree_with_d_env(robot, random_q):
    rng = np.random.default_rng(2)
    points = jnp.asarray(rng.uniform(-1, 1, size=(32, 3)))
    q = random_q[7]
    labels = O.env_labels(robot, q, points)
    links = O.env_link_labels(robot, q, points)
    assert labels.shape == (2, 32) and links.shape == (2, 9, 32)
    np.testing.assert_allclose(labels.min(axis=1), O.d_env(robot, q, points).d, atol=1e-12)
    np.testing.assert_allclose(links.min(axis=1), labels, atol=1e-12)


def _fd(f, q, h=1e-6):
    """Central differences of f at q; +inf values (rows switched off) give nan, not a warning."""
    with np.errstate(invalid="ignore"):
        return np.stack([(f(q + e * h) - f(q - e * h)) / (2 * h) for e in np.eye(q.shape[0])], -1)


def test_gradients_match_finite_differences(robot, random_q):
    rng = np.random.default_rng(3)
    points = jnp.asarray(rng.uniform(-0.5, 0.8, size=(40, 3)))
    env = jax.jit(lambda q: O.d_env(robot, q, points))
    slf = jax.jit(lambda q: O.d_self(robot, q))
    for q in random_q[100:115]:
        res = env(q)
        fd = _fd(lambda x: np.asarray(env(x).d), q)
        np.testing.assert_allclose(res.grad_q, fd, atol=ATOL_FD)
        assert not res.grad_q[0, 7:].any() and not res.grad_q[1, :7].any()
        s = slf(q)
        np.testing.assert_allclose(s.grad_q, _fd(lambda x: np.asarray(slf(x).d), q), atol=ATOL_FD)


def test_k_nearest_rows_match_brute_force_and_finite_differences(robot, random_q):
    """d_env_rows / d_self_rows: the k smallest per-capsule (per-pair) distances, ascending,
    the first equal to d_env / d_self, each gradient that of its own capsule (pair)."""
    rng = np.random.default_rng(5)
    points = jnp.asarray(rng.uniform(-0.5, 0.8, size=(40, 3)))
    k = 4
    env = jax.jit(lambda q: O.d_env_rows(robot, q, points, None, k))
    slf = jax.jit(lambda q: O.d_self_rows(robot, q, k))
    per_capsule = jax.jit(
        lambda q: jax.vmap(O.arm_point_distances, in_axes=(0, 0, None))(
            robot.arms, q.reshape(2, -1), points
        ).min(-1)
    )
    matrix = jax.jit(lambda q: O.self_distance_matrix(robot, q))
    for q in random_q[120:130]:
        d, g = env(q)
        np.testing.assert_allclose(d, np.sort(np.asarray(per_capsule(q)), -1)[:, :k], atol=1e-12)
        np.testing.assert_allclose(d[:, 0], O.d_env(robot, q, points).d, atol=1e-12)
        np.testing.assert_allclose(g, _fd(lambda x: np.asarray(env(x)[0]), q), atol=ATOL_FD)
        assert not np.asarray(g)[0, :, 7:].any() and not np.asarray(g)[1, :, :7].any()
        ds, gs = slf(q)
        np.testing.assert_allclose(ds, np.sort(np.asarray(matrix(q)).ravel())[:k], atol=1e-12)
        np.testing.assert_allclose(gs, _fd(lambda x: np.asarray(slf(x)[0]), q), atol=ATOL_FD)
    with pytest.raises(ValueError, match="k must be"):
        O.d_env_rows(robot, random_q[0], points, None, 0)
    d, g = O.d_env_rows(robot, random_q[0], points, jnp.zeros(40, bool), 2)  # empty cloud
    assert np.all(np.isinf(d)) and not np.asarray(g).any()


def test_opposed_rows_see_the_far_side_of_a_squeezed_capsule(robot, random_q):
    """opposed=True: per chosen capsule, the nearest point whose direction from the axis is
    > 90 deg from the nearest point's (brute force), with its finite-difference gradient;
    +inf when every point lies on the nearest point's side."""
    from gms_jax.geometry.primitives import closest_point_on_segment
    from gms_jax.robot import capsules_world

    q = random_q[7]
    caps = capsules_world(robot, q)
    a, b, r = (np.asarray(x)[0, 1] for x in (caps.a, caps.b, caps.radius))  # left link1
    mid, axis = 0.5 * (a + b), (b - a) / np.linalg.norm(b - a)
    side = np.cross(axis, [0.0, 0.0, 1.0] if abs(axis[2]) < 0.9 else [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    squeeze = jnp.asarray([mid + (r + 0.03) * side, mid - (r + 0.05) * side])  # 3 and 5 cm
    rows = jax.jit(lambda q, p: O.d_env_rows(robot, q, p, None, 2, opposed=True))
    d, g = rows(q, squeeze)
    assert d.shape == (2, 4) and g.shape == (2, 4, 14)
    np.testing.assert_allclose(d[0, 0], 0.03, atol=1e-9)
    np.testing.assert_allclose(d[0, 2], 0.05, atol=1e-9)  # link1's other side
    finite = np.isfinite(np.asarray(d))  # +inf rows (no point behind) have zero gradients
    fd = _fd(lambda x: np.asarray(rows(x, squeeze)[0]), q)
    np.testing.assert_allclose(np.asarray(g)[finite], fd[finite], atol=ATOL_FD)
    assert not np.asarray(g)[~finite].any()
    one_side = jnp.asarray([mid + (r + 0.03) * side, mid + (r + 0.05) * side])
    d1, g1 = rows(q, one_side)
    assert np.isinf(d1[0, 2]) and not np.asarray(g1)[0, 2].any()
    np.testing.assert_allclose(d1[:, :2], O.d_env_rows(robot, q, one_side, None, 2)[0])
    # Brute force on a random cloud: the nearest point behind each chosen capsule's nearest.
    points = jnp.asarray(np.random.default_rng(6).uniform(-0.5, 0.8, size=(60, 3)))
    d, _ = rows(q, points)
    for arm in range(2):
        A, B = np.asarray(caps.a)[arm], np.asarray(caps.b)[arm]
        arm_model = jax.tree.map(lambda x, arm=arm: x[arm], robot.arms)
        dist = np.asarray(O.arm_point_distances(arm_model, q.reshape(2, -1)[arm], points)).T
        for j, c in enumerate(np.argsort(dist.min(0), kind="stable")[:2]):
            n = int(np.argmin(dist[:, c]))
            axis_pts = np.stack([np.asarray(closest_point_on_segment(p, A[c], B[c])[1])
                                 for p in points])  # fmt: skip
            off = np.asarray(points) - axis_pts
            behind = off @ off[n] < 0
            want = dist[behind, c].min() if behind.any() else np.inf
            np.testing.assert_allclose(d[arm, 2 + j], want, atol=1e-12)


def test_closest_points_are_consistent(robot, random_q):
    points = jnp.asarray(np.random.default_rng(4).uniform(-0.5, 0.8, size=(20, 3)))
    for q in random_q[200:210]:
        e = O.d_env(robot, q, points)
        np.testing.assert_allclose(
            np.linalg.norm(e.p_robot - e.p_obstacle, axis=-1), np.abs(e.d), atol=1e-9
        )
        np.testing.assert_array_equal(e.p_obstacle, points[e.point])
        s = O.d_self(robot, q)
        assert np.linalg.norm(s.p_left - s.p_right) == pytest.approx(abs(float(s.d)), abs=1e-9)
        assert float(O.self_distance_matrix(robot, q)[s.capsule[0], s.capsule[1]]) == float(s.d)


def test_mask_nan_and_empty_cloud(robot):
    q = jnp.asarray(C.Q_HOME)
    points = jnp.array([[0.45, 0.0, 0.35], [0.35, 0.05, 0.40], [0.4, -0.6, 0.3]])
    full = O.d_env(robot, q, points)
    # Masking the nearest point changes the answer to the next one; NaN/inf rows act as masked.
    masked = O.d_env(robot, q, points, jnp.array([True, False, True]))
    nan_row = O.d_env(robot, q, points.at[1].set(jnp.nan))
    inf_row = O.d_env(robot, q, points.at[1, 2].set(jnp.inf))
    assert full.point[0] == 1 and masked.point[0] != 1
    for other in (nan_row, inf_row):
        np.testing.assert_array_equal(other.d, masked.d)
        np.testing.assert_array_equal(other.grad_q, masked.grad_q)
    empty = O.d_env(robot, q, points.at[:].set(jnp.nan))
    assert np.all(np.isinf(empty.d)) and np.all(empty.d > 0)
    assert not np.asarray(empty.grad_q).any() and np.all(empty.capsule == -1)
    grad = jax.grad(lambda p: O.d_env(robot, q, p, jnp.array([True, False, True])).d.sum())(
        points.at[1].set(jnp.nan)
    )
    assert np.all(np.isfinite(grad))


def test_bad_cloud_shapes(robot):
    q = jnp.asarray(C.Q_HOME)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        O.d_env(robot, q, jnp.zeros((5, 2)))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        O.d_env(robot, q, jnp.zeros((0, 3)))
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        O.d_env(robot, q, jnp.zeros((4, 3)), jnp.ones(3, bool))
    with pytest.raises(ValueError, match="bool"):
        O.d_env(robot, q, jnp.zeros((4, 3)), jnp.ones(4))
    with pytest.raises(ValueError, match=r"\(14,\)"):
        O.d_self(robot, jnp.zeros(13))


def test_smooth_min_is_a_lower_bound_that_converges(robot, random_q):
    points = jnp.asarray(np.random.default_rng(5).uniform(-0.5, 0.8, size=(30, 3)))
    q = random_q[300]
    hard = O.d_env(robot, q, points).d
    prev = None
    soft_d = jax.jit(lambda x, t: O.d_env(robot, x, points, smooth=t).d, static_argnums=1)
    for t in (0.05, 0.01, 0.001):
        soft = O.d_env(robot, q, points, smooth=t)
        assert np.all(soft.d <= hard + 1e-12)
        gap = np.asarray(hard - soft.d)
        assert np.all(gap <= t * np.log(12 * 30) + 1e-9)  # logsumexp bound
        if prev is not None:
            assert np.all(gap <= prev + 1e-12)
        prev = gap
        fd = _fd(lambda x, t=t: np.asarray(soft_d(x, t)), q)
        np.testing.assert_allclose(soft.grad_q, fd, atol=1e-5)


def test_exact_distance_model_interface(robot):
    model = O.ExactCapsuleDistance(robot)
    q = jnp.asarray(C.Q_HOME)
    points = jnp.array([[0.45, 0.0, 0.35]])
    d, g = jax.jit(model.d_env)(q, points, jnp.ones(1, bool))
    assert d.shape == (2,) and g.shape == (2, 14)
    d, g = jax.jit(model.d_self)(q)
    assert d.shape == () and g.shape == (14,)
    assert float(d) == pytest.approx(float(O.d_self(robot, q).d))


def test_float32_and_vmap_equal_loop(robot, robot32, random_q, fns):
    points = jnp.asarray(np.random.default_rng(6).uniform(-0.5, 0.8, size=(16, 3)))
    qs = jnp.asarray(random_q[:6])
    batched = fns["env"](robot, qs, points, jnp.ones(16, bool))
    for i, q in enumerate(qs):
        np.testing.assert_allclose(batched.d[i], O.d_env(robot, q, points).d, atol=1e-12)
        np.testing.assert_allclose(batched.grad_q[i], O.d_env(robot, q, points).grad_q, atol=1e-12)
    r32 = O.d_env(robot32, qs[0].astype(jnp.float32), points.astype(jnp.float32))
    assert r32.d.dtype == jnp.float32
    np.testing.assert_allclose(r32.d, batched.d[0], atol=1e-5)  # float32 over ~1 m lever arms
