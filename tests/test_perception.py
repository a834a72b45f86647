"""The observed cloud: visible-surface sampling, vicinity filter, robot removal."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gms_jax import constants as C
from gms_jax import perception as P
from gms_jax import robot as R

ATOL_SURFACE = 1e-12  # float64 |p - c| - r for noiseless points: one normalisation, ~eps
N_PER = 256
# Two spheres near the arms, one invalid padding slot (as `sim.obstacles_at` pads).
CENTRES = np.array([[0.45, -0.1, 0.3], [0.3, -0.5, 0.25], [0.0, 0.0, -10.0]])
RADII = np.array([0.03, 0.06, 0.0])
VALID = np.array([True, True, False])


@pytest.fixture(scope="module")
def sample():
    """jit(sample_obstacle_cloud) with noise and dropout traced: one compile per camera set."""

    def f(key, centres, radii, valid, cameras, noise_std, dropout):
        return P.sample_obstacle_cloud(
            key, centres, radii, valid, cameras, N_PER, noise_std, dropout
        )

    return jax.jit(f)


def _run(sample, key=0, cameras=P.DEFAULT_CAMERAS, noise_std=0.0, dropout=0.0):
    out = sample(jax.random.key(key), jnp.asarray(CENTRES), jnp.asarray(RADII), jnp.asarray(VALID),
                 jnp.asarray(cameras), noise_std, dropout)  # fmt: skip
    return np.asarray(out[0]), np.asarray(out[1])


def test_points_lie_on_visible_sphere_surfaces(sample):
    points, mask = _run(sample)
    k = len(RADII)
    assert points.shape == (k * N_PER, 3) and mask.shape == (k * N_PER,) and mask.dtype == bool
    assert np.all(np.isfinite(points))
    sphere = np.repeat(np.arange(k), N_PER)
    assert not mask[sphere == 2].any()  # the invalid slot is fully masked
    # Visibility ~0.8 from three cameras, 4 attempts: 1 - 0.2^4 of the slots are filled.
    assert mask[sphere < 2].mean() > 0.98
    p, c, r = points[mask], CENTRES[sphere[mask]], RADII[sphere[mask]]
    np.testing.assert_allclose(np.linalg.norm(p - c, axis=1), r, atol=ATOL_SURFACE, rtol=0)
    facing = np.einsum("nx,ncx->nc", p - c, P.DEFAULT_CAMERAS[None] - p[:, None])
    assert np.all(facing.max(axis=1) > 0)


def test_single_camera_gives_the_uniform_visible_cap(sample):
    # One camera at distance D sees the cap cos(angle) > r / D; uniform on it, cos(angle) is
    # uniform on [r / D, 1] (Archimedes): mean (1 + r / D) / 2, std (1 - r / D) / sqrt(12).
    camera = CENTRES[1] + np.array([0.0, 0.0, 0.3])
    points, mask = _run(sample, key=1, cameras=camera[None])
    sphere = np.repeat(np.arange(len(RADII)), N_PER)
    p = points[mask & (sphere == 1)]
    cos = (p - CENTRES[1])[:, 2] / RADII[1]
    lo = RADII[1] / 0.3
    assert cos.min() > lo - 1e-12
    std_of_mean = (1 - lo) / np.sqrt(12 * len(cos))
    assert abs(cos.mean() - (1 + lo) / 2) < 4 * std_of_mean


def test_noise_and_dropout_statistics(sample):
    clean, mask = _run(sample, key=2)
    noisy, mask_n = _run(sample, key=2, noise_std=0.005)
    np.testing.assert_array_equal(mask_n, mask)  # noise moves points, never masks them
    residual = (noisy - clean)[mask]
    assert abs(residual.std() - 0.005) < 0.1 * 0.005  # ~1500 samples: std error ~2 %
    assert np.abs(residual.mean(axis=0)).max() < 5 * 0.005 / np.sqrt(len(residual))
    _, mask_d = _run(sample, key=2, dropout=0.3)
    assert not np.any(mask_d & ~mask)  # dropout only removes points
    kept = mask_d[mask].mean()
    assert abs(kept - 0.7) < 4 * np.sqrt(0.21 / mask.sum())
    _, none = _run(sample, key=2, dropout=1.0)
    assert not none.any()


def _segment_distance_np(p, a, b):
    ab = b - a
    t = np.clip(
        np.einsum("...x,...x->...", p - a, ab) / np.maximum((ab * ab).sum(-1), 1e-300), 0, 1
    )
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


@pytest.fixture(scope="module")
def cloud_and_q(robot):
    rng = np.random.default_rng(3)
    q = rng.uniform(np.asarray(robot.q_min), np.asarray(robot.q_max))
    points = rng.uniform([-0.6, -1.4, -0.1], [1.0, 0.8, 1.2], size=(2000, 3))
    mask = rng.uniform(size=2000) > 0.1
    return jnp.asarray(q), jnp.asarray(points), jnp.asarray(mask)


def test_vicinity_mask_matches_brute_force(robot, cloud_and_q):
    q, points, mask = cloud_and_q
    got = np.asarray(jax.jit(P.vicinity_mask)(robot, q, points, mask))
    a, b = (np.asarray(x).reshape(-1, 3) for x in R.vicinity_segments(robot, q))
    dist = _segment_distance_np(np.asarray(points)[:, None], a[None], b[None]).min(axis=1)
    want = np.asarray(mask) & (dist <= C.R_CAP)
    np.testing.assert_array_equal(got, want)
    assert 0.1 < want.mean() < 0.9  # the box straddles the vicinity, so both outcomes occur


def test_robot_points_are_removed(robot, cloud_and_q):
    q, points, mask = cloud_and_q
    remove = jax.jit(P.remove_robot_points)
    caps = R.capsules_world(robot, q)
    a, b, r = (np.asarray(x).reshape(-1, *np.shape(x)[2:]) for x in (caps.a, caps.b, caps.radius))
    # Points on every capsule's surface (random axis point, random perpendicular direction).
    rng = np.random.default_rng(4)
    t = rng.uniform(size=(len(r), 20, 1))
    u = rng.normal(size=(len(r), 20, 3))
    axis = (b - a)[:, None] / np.maximum(np.linalg.norm(b - a, axis=-1), 1e-12)[:, None, None]
    u -= np.einsum("knx,knx->kn", u, axis)[..., None] * axis
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    on_surface = (a[:, None] + t * (b - a)[:, None] + r[:, None, None] * u).reshape(-1, 3)
    all_valid = jnp.ones(len(on_surface), bool)
    assert not np.asarray(remove(robot, q, jnp.asarray(on_surface), all_valid)).any()
    # Random points: kept exactly when at least `margin` outside every capsule.
    got = np.asarray(remove(robot, q, points, mask))
    sd = _segment_distance_np(np.asarray(points)[:, None], a[None], b[None]) - r[None]
    want = np.asarray(mask) & (sd.min(axis=1) >= P.ROBOT_MARGIN)
    np.testing.assert_array_equal(got, want)
    assert (~want & np.asarray(mask)).sum() > 10  # some random points do fall on the robot


@pytest.fixture(scope="module")
def observe_jit():
    return jax.jit(P.observe, static_argnames=("n_per_obstacle",))


def test_observe_composes_the_filters(robot, observe_jit):
    # A sphere touching the left hand: its far side is kept, its contact patch removed, and a
    # sphere far from both arms is filtered out by the vicinity capsules.
    q = jnp.asarray(C.Q_HOME)
    p_tcp, _ = R.tcp_pose(robot, q)
    centres = jnp.stack([p_tcp[0], jnp.asarray([1.5, 1.5, 1.0])])
    radii, valid = jnp.asarray([0.05, 0.05]), jnp.asarray([True, True])
    key = jax.random.key(5)
    points, mask = observe_jit(key, robot, q, centres, radii, valid)

    @jax.jit
    def by_hand(key):
        raw_p, raw_m = P.sample_obstacle_cloud(key, centres, radii, valid)
        near = P.vicinity_mask(robot, q, raw_p, raw_m)
        return raw_p, raw_m, P.remove_robot_points(robot, q, raw_p, near)

    raw_p, raw_m, want = by_hand(key)
    np.testing.assert_allclose(points, raw_p, atol=1e-15, rtol=0)
    np.testing.assert_array_equal(mask, want)
    per_sphere = np.asarray(mask).reshape(2, -1)
    assert 0 < per_sphere[0].sum() < np.asarray(raw_m).reshape(2, -1)[0].sum()
    assert per_sphere[1].sum() == 0
    assert np.all(np.isfinite(points))


def test_observe_vmaps_over_keys(robot, observe_jit):
    q = jnp.asarray(C.Q_HOME)
    keys = jax.random.split(jax.random.key(6), 3)
    args = (jnp.asarray(CENTRES), jnp.asarray(RADII), jnp.asarray(VALID))
    f = jax.jit(jax.vmap(lambda k: P.observe(k, robot, q, *args, noise_std=0.002)))
    pts, masks = f(keys)
    assert pts.shape == (3, 3 * 64, 3) and masks.shape == (3, 3 * 64)
    for i in range(3):
        p, m = observe_jit(keys[i], robot, q, *args, noise_std=0.002)
        np.testing.assert_allclose(pts[i], p, atol=1e-14, rtol=0)
        np.testing.assert_array_equal(masks[i], m)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"n_per_obstacle": 0}, "n_per_obstacle"), ({"noise_std": -1.0}, "noise_std"),
     ({"dropout": 1.5}, "dropout")],
)  # fmt: skip
def test_bad_arguments_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        P.sample_obstacle_cloud(jax.random.key(0), CENTRES, RADII, VALID, **kwargs)
