"""MJX scene, rollouts and metrics: every controller runs, scan == step loop, bad configs."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gms_jax.control import METHODS, Controller, QPParams
from gms_jax.geometry import ExactCapsuleDistance
from gms_jax.sim.metrics import summary
from gms_jax.sim.rollout import (
    CPU_PHYSICS_BLOCK,
    RolloutConfig,
    init_carry,
    make_step,
    rollout,
    vmap_rollouts,
)
from gms_jax.sim.scenario import paper_scenario
from gms_jax.sim.scene import SimConfig, make_scene

N_STEPS = 12
CFG = RolloutConfig(points_per_obstacle=8, ik_iters=2)  # small: compile time on 2 cores


@pytest.fixture(scope="module")
def kinematic():
    scene = make_scene(SimConfig(mode="kinematic"), dtype=jnp.float32)
    return scene, paper_scenario(scene.robot, dtype=jnp.float32)


@pytest.mark.parametrize("method", METHODS)
def test_short_rollout_per_method(kinematic, method):
    scene, scn = kinematic
    ctrl = Controller(robot=scene.robot, distance=ExactCapsuleDistance(scene.robot), method=method)
    params = QPParams.create(dtype=jnp.float32)
    _, m = jax.jit(lambda k: rollout(scene, ctrl, params, scn, k, N_STEPS, CFG))(
        jax.random.PRNGKey(0)
    )
    s = {k: np.asarray(v) for k, v in summary(m).items()}
    assert not s["diverged"] and int(m.steps) == N_STEPS
    assert s["solved"] + s["infeasible"] + s["max_iter"] + s["invalid_input"] == N_STEPS
    assert s["invalid_input"] == 0
    for name in ("min_d_env", "min_d_self", "mean_pos_error", "max_accel", "under_lambda_s"):
        assert np.isfinite(s[name]), name
    # The paper's start: arms 0.40 m apart, spheres far; the TCPs head for the ellipses.
    assert 0.05 < s["min_d_self"] <= 0.401 and s["mean_pos_error"] > 0.1


def test_scan_equals_step_by_step_loop(kinematic):
    scene, scn = kinematic
    ctrl = Controller(robot=scene.robot, distance=ExactCapsuleDistance(scene.robot))
    params = QPParams.create(dtype=jnp.float32)
    cfg = RolloutConfig(points_per_obstacle=8, ik_iters=2, record=True)
    key = jax.random.PRNGKey(3)
    records, metrics = jax.jit(lambda k: rollout(scene, ctrl, params, scn, k, 6, cfg))(key)
    step = jax.jit(make_step(scene, ctrl, params, scn, cfg))
    carry = init_carry(scene, ctrl, scn, key)
    for k in range(6):
        carry, rec = step(carry, jnp.int32(k))
        np.testing.assert_allclose(rec.q, records.q[k], atol=1e-6)
        np.testing.assert_allclose(rec.d_env, records.d_env[k], atol=1e-6)
    np.testing.assert_allclose(carry.metrics.min_d_env, metrics.min_d_env, atol=1e-6)
    np.testing.assert_allclose(carry.metrics.sum_pos_error, metrics.sum_pos_error, rtol=1e-5)


def test_physics_tracks_kinematic_on_a_slow_trajectory(kinematic):
    """The FR3 servo model (ramped reference, velocity feed-forward) follows the commands:
    physics and kinematic mode move the TCPs alike when the motion is slow."""
    scene_k, scn = kinematic
    scene_p = make_scene(SimConfig(mode="physics"), dtype=jnp.float32)
    params = QPParams.create(dtype=jnp.float32, dq_min=-0.005, dq_max=0.005)  # 0.2 rad/s
    cfg = RolloutConfig(points_per_obstacle=8, ik_iters=2, record=True)
    tcp = {}
    for name, scene in (("kinematic", scene_k), ("physics", scene_p)):
        ctrl = Controller(robot=scene.robot, distance=ExactCapsuleDistance(scene.robot))
        rec, m = jax.jit(lambda k, s=scene, c=ctrl: rollout(s, c, params, scn, k, 40, cfg))(
            jax.random.PRNGKey(0)
        )
        assert not bool(m.diverged)
        tcp[name] = np.asarray(rec.tcp)
    travelled = np.linalg.norm(tcp["kinematic"][-1] - tcp["kinematic"][0], axis=-1).min()
    gap = np.linalg.norm(tcp["physics"] - tcp["kinematic"], axis=-1).max()
    assert travelled > 0.05  # both TCPs really move ...
    assert gap < 0.004, gap  # ... and physics stays within 4 mm of it (measured: 2.4 mm)


def test_vmap_rollouts_blocks_physics_batches_on_the_cpu(kinematic):
    """Blocked (lax.map over vmapped blocks, the remainder included) == one vmap, and by
    default only a physics scene on the CPU is blocked (see CPU_PHYSICS_BLOCK)."""
    scene_k, _ = kinematic
    scene_p = dataclasses.replace(scene_k, cfg=SimConfig(mode="physics"))

    def fn(x, tree):  # a batched LAPACK call, as MJX's, and a pytree argument
        chol = jnp.linalg.cholesky(x @ x.T + 3.0 * jnp.eye(3))
        return chol @ tree["v"], tree["s"] * 2.0

    n = 2 * CPU_PHYSICS_BLOCK + 3
    rng = np.random.default_rng(0)
    xs = jnp.asarray(rng.normal(size=(n, 3, 3)), jnp.float32)
    tree = {"v": jnp.asarray(rng.normal(size=(n, 3)), jnp.float32), "s": jnp.arange(n) * 1.0}
    ref = jax.vmap(fn)(xs, tree)
    for scene in (scene_p, scene_k):
        out = jax.jit(vmap_rollouts(fn, scene, block=5))(xs, tree)
        for a, b in zip(out, ref, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    blocked = jax.default_backend() == "cpu"
    assert ("scan" in str(jax.make_jaxpr(vmap_rollouts(fn, scene_p))(xs, tree))) == blocked
    assert "scan" not in str(jax.make_jaxpr(vmap_rollouts(fn, scene_k))(xs, tree))
    with pytest.raises(ValueError, match="block"):
        vmap_rollouts(fn, scene_p, block=0)


def test_bad_sim_config_names_the_field():
    with pytest.raises(ValueError, match="whole multiple"):
        SimConfig(control_dt=0.025, physics_dt=0.002)
    with pytest.raises(ValueError, match=r"sim\.mode"):
        SimConfig(mode="fast")
    with pytest.raises(ValueError, match=r"sim\.gains"):
        SimConfig(gains="medium")
    with pytest.raises(ValueError, match=r"sim\.tracking"):
        SimConfig(tracking="ideal")
    with pytest.raises(ValueError, match="points_per_obstacle"):
        RolloutConfig(points_per_obstacle=0)


def test_first_contact_names_the_part_that_touched(robot, random_q):
    from gms_jax.robot import capsules_world
    from gms_jax.sim.metrics import (
        SELF_CONTACT,
        contact_name,
        exact_distances,
        init_metrics,
        summary,
        update_metrics,
    )

    q = jnp.asarray(random_q[0])
    caps = capsules_world(robot, q)
    frames = robot.arms.capsule_frame
    # A sphere centred on the right arm's 4th capsule (link 3): that link is in contact.
    centre = 0.5 * (caps.a[1, 3] + caps.b[1, 3])
    centres = jnp.stack([centre, jnp.full(3, 50.0), jnp.full(3, 50.0), jnp.full(3, 50.0)])
    radii, valid = jnp.full(4, 0.02), jnp.asarray([True, False, False, False])
    d_env, _, part = exact_distances(caps, frames, centres, radii, valid)
    assert d_env[1] < 0 and int(part) == 10 + int(np.asarray(frames)[3])
    assert contact_name(int(part)) == "right link 3"
    # No valid sphere: the nearest part is arm against arm.
    _, _, part = exact_distances(caps, frames, centres, radii, jnp.zeros(4, bool))
    assert int(part) == SELF_CONTACT and contact_name(SELF_CONTACT) == "arm-arm"
    # The first collision's part is kept; later ones do not overwrite it.
    kw = dict(dt=0.025, lam=0.1, mu=0.1, pos_error=0.0, accel=0.0, accel_valid=False, status=0,
              iterations=1, q=q)  # fmt: skip
    m = init_metrics(jnp.float64)
    m = update_metrics(m, t=0.0, d_env=jnp.ones(2), d_self=1.0, part=5, **kw)
    m = update_metrics(m, t=0.025, d_env=jnp.asarray([-0.01, 1.0]), d_self=1.0, part=2, **kw)
    m = update_metrics(m, t=0.05, d_env=jnp.ones(2), d_self=-0.01, part=SELF_CONTACT, **kw)
    out = summary(m)
    assert int(out["first_contact"]) == 2 and contact_name(-1) == "none"


def test_table_names_the_colliding_scenarios():
    from gms_jax.sim.compare import _contacts, _which

    m = {
        "collision_free": np.array([1, 0, 1, 0, 0], np.float32),
        "diverged": np.array([False, False, False, False, True]),
        "first_contact": np.array([-1, 15, -1, 2, 3]),
    }
    forced = np.array([False, False, False, True, False])
    # Rollout 4 diverged: counted apart, never as a collision.
    assert _which(m, forced) == "1, 3*"
    assert _which(m, forced, most=1) == "1, +1 more"
    assert _contacts(m, ~forced) == "right link 5 x1"
    assert _which({**m, "collision_free": np.ones(5)}, forced) == "none"


@pytest.fixture(scope="module")
def table_batch():
    """A tiny Table I (3 randomised scenarios, 0.5 s, unfiltered): its config, setup,
    controller and the metrics of one `evaluate` call over all three."""
    from gms_jax.config import CompareConfig
    from gms_jax.sim.compare import controllers, distance_models, setup
    from gms_jax.sim.evaluate import evaluate

    cfg = CompareConfig(methods=["unfiltered"], n_random=3, duration_s=0.5, paper_form=False,
                        rerun=False, points_per_obstacle=16)  # fmt: skip
    su = setup(cfg)
    ctrl = controllers(cfg, su.scene.robot, distance_models(cfg, su.scene.robot))["unfiltered"]
    batch = evaluate(su.scene, ctrl, su.params, su.randomized, su.keys, su.n_steps, su.rollout)
    return cfg, su, ctrl, batch


def test_chunked_table_equals_one_batch_and_resumes_after_a_stop(table_batch, tmp_path):
    """Rollouts in chunks (the last one filled up) give the one-batch metrics; Table I saves
    each finished chunk and a rerun computes only the rest."""
    from gms_jax.sim.compare import _evaluate_resumable, _MethodCache
    from gms_jax.sim.evaluate import evaluate

    cfg, su, ctrl, batch = table_batch
    seen = []
    chunked = evaluate(su.scene, ctrl, su.params, su.randomized, su.keys, su.n_steps, su.rollout,
                       chunk=2, on_chunk=lambda m: seen.append(len(m["diverged"])))  # fmt: skip
    assert seen == [2, 3]
    for k, v in batch.items():
        np.testing.assert_allclose(chunked[k], v, rtol=1e-9, err_msg=k)
    with pytest.raises(ValueError, match="chunk"):
        evaluate(su.scene, ctrl, su.params, su.randomized, su.keys, su.n_steps, su.rollout,
                 chunk=0)  # fmt: skip
    # A run stopped after its first chunk of 2: the rerun computes rollout 2 alone.
    cfg = dataclasses.replace(cfg, chunk=2)
    cache = _MethodCache(tmp_path / "methods", cfg)
    cache.save_partial("unfiltered", {k: v[:2] for k, v in batch.items()})
    res = _evaluate_resumable(cache, "unfiltered", cfg, su.scene, ctrl, su.params, su.randomized,
                              su.keys, su.n_steps, su.rollout)  # fmt: skip
    for k, v in batch.items():
        np.testing.assert_allclose(res[k], v, rtol=1e-9, err_msg=k)
    partial = cache.load_partial("unfiltered")
    assert partial is not None and len(partial["diverged"]) == 3
    cache.save("unfiltered", {"paper": {}, "d_env": np.zeros(1), "d_self": np.zeros(1),
                              "tcp": np.zeros(1), "random": res})  # fmt: skip
    assert cache.load_partial("unfiltered") is None  # the finished method replaces its chunks


def test_table_params_reach_the_setup_and_its_cache(table_batch, tmp_path):
    """`compare.params` overrides the QP parameters of every method (per-joint fields from a
    scalar or a list), after those of `params_file`; a results directory of other parameters
    is refused, and one of the defaults resumes as before the option (no `params` in its
    digest)."""
    from gms_jax.sim.compare import _MethodCache, setup

    cfg = dataclasses.replace(table_batch[0], params={"alpha": 2.0, "dq_max": [0.02] * 14})
    params = setup(cfg).params
    assert float(params.alpha) == 2.0 and float(params.beta) == 1.0
    np.testing.assert_array_equal(np.asarray(params.dq_max), np.full(14, 0.02))
    _MethodCache(tmp_path / "methods", table_batch[0])
    assert "params" not in json.loads((tmp_path / "methods" / "config.json").read_text())["config"]
    with pytest.raises(ValueError, match=r"differs in \['params'\]"):
        _MethodCache(tmp_path / "methods", cfg)
    # a file of parameters (a sweep's best_params.json), `params` on top of it
    path = tmp_path / "best_params.json"
    path.write_text(json.dumps({"alpha": 3.0, "beta": 0.5}))
    from_file = dataclasses.replace(table_batch[0], params_file=str(path), params={"beta": 2.0})
    assert from_file.params_kwargs() == {"alpha": 3.0, "beta": 2.0}
    path.write_text("[1, 2]")
    with pytest.raises(ValueError, match="holds no mapping"):
        from_file.params_kwargs()
    path.write_text("{alpha: 1")
    with pytest.raises(ValueError, match="is not JSON"):
        from_file.params_kwargs()


def test_replay_reproduces_a_table_rollout_and_names_the_perception_gap(table_batch):
    """`replay(cfg, i)` is rollout i of the table's batch (same metrics as `evaluate`), with
    the distance to the perceived cloud never below the exact one (noise-free surface points);
    its contact report gives the gap at the first contact."""
    from gms_jax.sim.replay import Replay, replay

    cfg, _, _, batch = table_batch
    runs, forced = replay(cfg, 2)
    r = runs["unfiltered"]
    assert r.d_env.shape == (20, 2) and r.d_cloud.shape == (20, 2) and not forced
    for k, v in r.metrics.items():
        np.testing.assert_allclose(v, batch[k][2], rtol=1e-9, err_msg=k)
    assert np.all(r.d_cloud >= r.d_env - 1e-9)
    with pytest.raises(ValueError, match="index"):
        replay(cfg, 3)
    # A contact at step 2 of the right arm, 4 mm deep, the nearest perceived point 10 mm off.
    d_env = np.array([[0.3, 0.05], [0.3, 0.01], [0.3, -0.004], [0.3, 0.02]])
    hit = Replay(t=np.arange(4) * 0.025, d_env=d_env, d_cloud=d_env + np.array([0.0, 0.014]),
                 d_self=np.full(4, 0.3), rows=np.zeros((4, 3)), env_rows=1,
                 metrics={"collision_free": False, "first_contact": 15, "min_d_env": -0.004,
                          "min_d_self": 0.3})  # fmt: skip
    c = hit.contact()
    assert c["first_contact"] == "right link 5" and c["arm"] == "right"
    assert c["first_collision_s"] == pytest.approx(0.05)
    assert c["perception_gap_at_contact"] == pytest.approx(0.014)
