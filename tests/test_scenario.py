"""Scenarios: the paper's against FACTS 6, reachability, randomisation, validation."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gms_jax import constants as C
from gms_jax import geometry as G
from gms_jax import robot as R
from gms_jax import sim
from gms_jax.sim.scenario import RANDOM_RANGES, base_frames, orthonormalised

ATOL_FORMULA = 1e-12  # float64: same trigonometry, phases regrouped (~10 ulp of 10 rad)
ATOL_F32 = 1e-6  # float32 scenario vs float64: ~eps32 at ~1 m and ~10 rad phases
TOL_IK_POS = 2e-3  # [m] the brief's reachability bar for q_de along the paths
TOL_IK_ROT = 1e-2  # [rad]
N_KEYS = 256
IK_TIMES = jnp.linspace(0.0, sim.PAPER_DURATION_S, 50)


def _facts_targets(t, T_world_right):
    """FACTS 6, literally: EE1 in the world (= left base), EE2 in the right base."""
    k = 1000 + 50 * t
    a1, a2 = 0.0075 * k + math.pi / 4, 0.0075 * k + 7 * math.pi / 6
    ee1 = np.stack([0.386 - 0.1 * np.sin(a1), -0.1 - 0.2 * np.cos(a1), np.full_like(t, 0.2)], -1)
    ee2 = np.stack([0.506 - 0.1 * np.sin(a2), 0.15 - 0.2 * np.cos(a2), np.full_like(t, 0.2)], -1)
    ee2 = ee2 @ T_world_right[:3, :3].T + T_world_right[:3, 3]
    return np.stack([ee1, ee2], 1)


def _facts_spheres(t):
    th = 0.012 * (1000 + 50 * t)
    s1 = np.stack([np.full_like(t, 0.386), 0.3 + 0.1 * np.cos(th + np.pi),
                   0.2 - 0.2 * np.sin(th + np.pi)], -1)  # fmt: skip
    s2 = np.stack([np.full_like(t, 0.2), -0.9 + 0.1 * np.cos(th - np.pi / 2),
                   0.2 + 0.2 * np.sin(th - np.pi / 2)], -1)  # fmt: skip
    return np.stack([s1, s2], 1)


@pytest.fixture(scope="module")
def times():
    rng = np.random.default_rng(0)
    return np.concatenate([np.arange(901) / 50.0, rng.uniform(0, 18, 200)])  # every tick + any t


@pytest.fixture(scope="module")
def at_times():
    def both(scn, t):
        return sim.targets_at(scn, t), sim.obstacles_at(scn, t)

    return jax.jit(jax.vmap(both, in_axes=(None, 0)))


@pytest.mark.parametrize("with_robot", [True, False])
def test_paper_matches_facts_formulas(robot, times, at_times, with_robot):
    scn = sim.paper_scenario(robot if with_robot else None)
    T_right = base_frames(robot)[1] if with_robot else orthonormalised(C.T_LEFT_RIGHT_PAPER)
    (pos, rot), (centres, radii, valid) = at_times(scn, jnp.asarray(times))
    np.testing.assert_allclose(pos, _facts_targets(times, T_right), atol=ATOL_FORMULA, rtol=0)
    np.testing.assert_allclose(centres[:, :2], _facts_spheres(times), atol=ATOL_FORMULA, rtol=0)
    np.testing.assert_array_equal(
        valid, np.broadcast_to([True, True, False, False], (len(times), 4))
    )
    np.testing.assert_array_equal(radii[:, :2], C.OBSTACLE_RADIUS)
    # Tool z (0, 0, -1) and tool y (0, -1, 0) in each arm's base frame (FACTS 6).
    for arm, T in enumerate([np.eye(4), T_right]):
        np.testing.assert_allclose(rot[:, arm, :, 2], np.broadcast_to(-T[:3, 2], (len(times), 3)),
                                   atol=ATOL_FORMULA)  # fmt: skip
        np.testing.assert_allclose(rot[:, arm, :, 1], np.broadcast_to(-T[:3, 1], (len(times), 3)),
                                   atol=ATOL_FORMULA)  # fmt: skip
    np.testing.assert_array_equal(scn.q0, C.Q_HOME)
    assert float(scn.duration_s) == 18.0


def test_paper_right_base_is_the_facts_transform(robot, times, at_times):
    # The MJCF holds the orthonormalised transform (entries move by < 1e-6), so the right
    # targets through the raw FACTS matrix agree to the same order.
    (pos, _), _ = at_times(sim.paper_scenario(robot), jnp.asarray(times))
    raw = _facts_targets(times, C.T_LEFT_RIGHT_PAPER)
    assert np.abs(np.asarray(pos) - raw).max() < 2e-6


def test_paper_float32(robot, robot32, at_times):
    t = jnp.linspace(0.0, 18.0, 37)
    (p64, _), (c64, _, _) = at_times(sim.paper_scenario(robot), t)
    scn32 = sim.paper_scenario(robot32)
    assert scn32.ellipse_centre.dtype == jnp.float32
    (p32, _), (c32, _, _) = at_times(scn32, t.astype(jnp.float32))
    np.testing.assert_allclose(p32, p64, atol=ATOL_F32, rtol=0)
    np.testing.assert_allclose(c32, c64, atol=ATOL_F32, rtol=0)


@pytest.fixture(scope="module")
def tracked(robot):
    """Warm-started IK (the paper's q_de) along every scenario kind, one compile for all:
    paper, self_collision, obstacle, then 8 randomized; errors and unfiltered distances."""

    def track(scn):
        def step(q, t):
            p, rot = sim.targets_at(scn, t)
            res = R.ik_dls(robot, q, p, rot, iters=30)
            centres, radii, valid = sim.obstacles_at(scn, t)
            d_obs = G.env_labels(robot, res.q, centres) - radii  # (2, 4) [m]
            d_obs = jnp.where(valid, d_obs, jnp.inf).min()
            return res.q, (res.pos_error, res.rot_error, G.d_self(robot, res.q).d, d_obs)

        return jax.lax.scan(step, scn.q0, IK_TIMES)[1]

    keys = jax.random.split(jax.random.key(7), 8)
    scns = [sim.make_scenario(n, robot=robot) for n in ("paper", "self_collision", "obstacle")]
    scns += [sim.randomized_scenario(k, robot) for k in keys]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *scns)
    return jax.tree.map(np.asarray, jax.jit(jax.vmap(track))(batch))


def test_targets_reachable_along_the_paths(tracked):
    pos_err, rot_err, _, _ = tracked
    assert pos_err.max() < TOL_IK_POS, pos_err.max(axis=(1, 2))
    assert rot_err.max() < TOL_IK_ROT


def test_isolating_scenarios_collide_when_unfiltered(tracked):
    _, _, d_self, d_obs = tracked
    paper, self_only, obstacle_only = 0, 1, 2
    assert d_self[self_only].min() < 0 and np.all(np.isinf(d_obs[self_only]))
    assert d_obs[obstacle_only].min() < 0 and d_self[obstacle_only].min() > 0.3
    # The paper's benchmark needs both kinds of avoidance (as its Table I reports).
    assert d_self[paper].min() < 0 and d_obs[paper].min() < 0


@pytest.fixture(scope="module")
def randomized(robot):
    draw = jax.jit(jax.vmap(lambda k: sim.randomized_scenario(k, robot)))
    return draw, draw(jax.random.split(jax.random.key(0), N_KEYS))


def test_randomized_is_deterministic_and_vmaps(robot, randomized):
    draw, batch = randomized
    keys = jax.random.split(jax.random.key(0), N_KEYS)
    again = draw(keys)
    for a, b in zip(jax.tree.leaves(batch), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(a, b)
    for i in (0, 5):
        one = sim.randomized_scenario(keys[i], robot)  # eager, one key
        for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(batch), strict=True):
            np.testing.assert_allclose(a, b[i], atol=1e-14, rtol=0)
    assert not np.allclose(batch.ellipse_centre[0], batch.ellipse_centre[1])


def _within(x, lo_hi, tol=1e-12):
    lo, hi = lo_hi
    return np.all(x >= lo - tol) and np.all(x <= hi + tol)


def test_randomized_ranges_hold(robot, randomized, at_times):
    _, b = randomized
    rng = {k: v[0] for k, v in RANDOM_RANGES.items()}
    valid = np.asarray(b.obstacle_valid)
    n = valid.sum(1)
    assert set(n) == {1, 2, 3, 4}  # every count occurs in 256 draws
    assert np.all(valid == (np.arange(4) < n[:, None]))  # valid slots come first
    assert _within(np.asarray(b.obstacle_radius)[valid], rng["radius_range"])
    assert np.all(np.asarray(b.obstacle_radius)[~valid] == 0)
    assert _within(b.ellipse_axes[:, :, 0], rng["semi_axis_x_range"])
    assert _within(b.ellipse_axes[:, :, 1], rng["semi_axis_y_range"])
    assert _within(np.abs(b.ellipse_speed), rng["speed_range"])
    assert _within(np.abs(np.asarray(b.obstacle_speed)[valid]), rng["orbit_speed_range"])
    assert _within(b.ellipse_centre[:, :, 2], rng["plane_height_range"])
    assert _within(np.asarray(b.q0) - C.Q_HOME, rng["q0_jitter"])
    assert np.all(b.q0 >= robot.q_min) and np.all(b.q0 <= robot.q_max)
    # Whole ellipses inside the reachable annulus about each base axis (in the base frame).
    t = jnp.linspace(0.0, 18.0, 64)
    pos = jax.vmap(lambda s: at_times(s, t)[0][0])(b)  # (keys, t, 2, 3) world
    rot, trans = np.asarray(b.ellipse_frame[..., :3, :3]), np.asarray(b.ellipse_frame[..., :3, 3])
    local = np.einsum("kaji,ktaj->ktai", rot, np.asarray(pos) - trans[:, None])
    assert _within(np.linalg.norm(local[..., :2], axis=-1), rng["reach_range"], tol=1e-9)
    # Tool pointing down in the base frame.
    np.testing.assert_allclose(
        b.target_rot[..., :, 2], np.broadcast_to([0, 0, -1.0], (N_KEYS, 2, 3))
    )
    # obstacles="bodies": the spheres keep clear of the targets, the fixed parts and (at t = 0)
    # the arms; a slot falls back to its clearest candidate only rarely.
    centres = jax.vmap(lambda s: jax.vmap(lambda tt: sim.obstacles_at(s, tt)[0])(t))(b)
    gap_t = np.linalg.norm(np.asarray(centres)[:, :, :, None] - np.asarray(pos)[:, :, None],
                           axis=-1).min((1, 3)) - np.asarray(b.obstacle_radius)  # fmt: skip
    start = jax.vmap(lambda s: sim.obstacles_at(s, 0.0)[0])(b)
    gap_0 = jax.vmap(
        lambda s, c: jax.vmap(lambda ci, ri: G.env_labels(robot, s.q0, ci[None]).min() - ri)(
            c, s.obstacle_radius
        )
    )(b, start)
    clear = (gap_t >= 0.06 - 1e-4) & (np.asarray(gap_0) >= 0.1 - 1e-4)
    assert clear[valid].mean() > 0.95, clear[valid].mean()  # measured 0.97 (627 obstacles)
    assert np.all(np.asarray(gap_0)[valid] > 0.03)  # none starts at the arm (measured >= 0.05)


def test_randomized_targets_mode_orbits_the_ellipse_centres(robot):
    draw = jax.jit(jax.vmap(lambda k: sim.randomized_scenario(k, robot, obstacles="targets")))
    b = draw(jax.random.split(jax.random.key(1), 32))
    valid = np.asarray(b.obstacle_valid)
    rot, trans = np.asarray(b.ellipse_frame[..., :3, :3]), np.asarray(b.ellipse_frame[..., :3, 3])
    centre_world = np.einsum("kaij,kaj->kai", rot, b.ellipse_centre) + trans
    gap = np.linalg.norm(np.asarray(b.obstacle_centre)[:, :, None] - centre_world[:, None], axis=-1)
    assert np.all(gap.min(-1)[valid] <= math.sqrt(3) * 0.1 + 1e-12)


def test_randomized_obstacle_count_range(robot):
    scn = sim.randomized_scenario(jax.random.key(3), robot, n_obstacles_range=(2, 2))
    np.testing.assert_array_equal(scn.obstacle_valid, [True, True, False, False])


@pytest.mark.parametrize(
    ("build", "field"),
    [
        (lambda r: sim.make_scenario("nope"), "scenario name"),
        (lambda r: sim.make_scenario("randomized", robot=r), "key"),
        (lambda r: sim.paper_scenario(r, duration_s=0.0), "duration_s"),
        (lambda r: sim.obstacle_scenario(r, radius=-0.01), "radius"),
        (
            lambda r: sim.randomized_scenario(jax.random.key(0), r, radius_range=(-0.01, 0.05)),
            "radius_range",
        ),
        (lambda r: sim.randomized_scenario(jax.random.key(0), r, duration_s=-1.0), "duration_s"),
        (
            lambda r: sim.randomized_scenario(jax.random.key(0), r, n_obstacles_range=(0, 5)),
            "n_obstacles_range",
        ),
        (lambda r: sim.randomized_scenario(jax.random.key(0), r, speed=(0, 1)), "unknown"),
        (lambda r: sim.randomized_scenario(jax.random.key(0), r, obstacles="walls"), "obstacles"),
        (lambda r: sim.randomized_scenario(jax.random.key(0), r, base_clearance=-1), "clearance"),
        (
            lambda r: (
                sim.paper_scenario(r)
                .replace(obstacle_radius=jnp.asarray([0.03, -0.03, 0.0, 0.0]))
                .validate()
            ),
            "obstacle_radius",
        ),
        (
            lambda r: (
                sim.paper_scenario(r)
                .replace(obstacle_radius=jnp.asarray([0.03, 0.0, 0.0, 0.0]))
                .validate()
            ),
            "obstacle_radius",
        ),
        (
            lambda r: (
                sim.paper_scenario(r).replace(target_rot=jnp.stack([2 * jnp.eye(3)] * 2)).validate()
            ),
            "target_rot",
        ),
    ],
)
def test_bad_scenarios_name_the_field(robot, build, field):
    with pytest.raises(ValueError, match=field):
        build(robot)


def test_create_checks_shapes():
    fields = {f: getattr(sim.paper_scenario(), f) for f in sim.Scenario.__dataclass_fields__}
    with pytest.raises(ValueError, match="q0"):
        sim.Scenario.create(**(fields | {"q0": np.zeros(7)}))
    with pytest.raises(ValueError, match="missing"):
        sim.Scenario.create(**{k: v for k, v in fields.items() if k != "q0"})
