"""Learned distances: data, training, checkpoints, the LearnedDistance model in the QP."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gms_jax import constants as C
from gms_jax.control import Controller, QPParams
from gms_jax.distance import (
    CheckpointError,
    LearnedDistance,
    NetConfig,
    TrainConfig,
    env_batch,
    held_out_set,
    load_checkpoint,
    make_net,
    save_checkpoint,
    self_batch,
    train,
)
from gms_jax.distance.data import local_arm
from gms_jax.distance.train import fit_total
from gms_jax.geometry.oracle import self_distance_matrix
from gms_jax.robot import geometry_hash

SMALL = (32, 32)


@pytest.fixture(scope="module")
def trained(robot32, tmp_path_factory):
    """A tiny self network and a tiny env network, trained briefly (shared by the tests)."""
    root = tmp_path_factory.mktemp("nets")
    out = {}
    for kind, batch in (("self", 512), ("env", 2)):
        cfg = TrainConfig(steps=300, batch=batch, lr=5e-3, eval_every=300, checkpoint_every=300,
                          val_size=512 if kind == "self" else 4, warmup=20)  # fmt: skip
        net = NetConfig(kind=kind, hidden=SMALL)
        record = train(net, cfg, robot32, root / kind, progress=False)
        out[kind] = (root / kind, record, net, cfg)
    return out


def test_tiny_training_reduces_validation_error(trained):
    """300 steps of a 2 x 32 network. Measured: self 0.158 -> 0.094 m, env 0.319 -> 0.188 m
    validation MAE (the full models need GPU-scale data; see docs/results.md)."""
    limits = {"self": 0.11, "env": 0.25}
    for kind, (_, record, _, _) in trained.items():
        initial, final = record["history"][0], record["final"]
        assert record["steps"] == 300 and np.isfinite(final["loss"])
        assert final["val_mae"] < 0.7 * initial["val_mae"], (kind, initial, final)
        assert final["val_mae"] < limits[kind], (kind, final)
    counts = np.asarray(trained["self"][1]["label_histogram"]["counts"])
    assert counts.sum() == 512 and counts[:12].sum() > 0.3 * counts.sum()  # near contact


def test_checkpoint_round_trip_is_bit_identical_and_tampering_is_refused(
    trained, robot32, tmp_path
):
    path = trained["self"][0]
    ckpt = load_checkpoint(path, "self", geometry_hash(robot32))
    manifest = json.loads((path / "manifest.json").read_text())
    assert manifest["joint_order"][0] == "left/joint1" and manifest["units"]["distance"]
    assert manifest["net"]["hidden"] == list(SMALL) and manifest["step"] == 300
    q = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (64, 14)), jnp.float32)
    out = ckpt.net.apply(ckpt.params, q)
    save_checkpoint(tmp_path / "copy", ckpt.net, ckpt.params, geometry_hash=geometry_hash(robot32))
    again = load_checkpoint(tmp_path / "copy")
    np.testing.assert_array_equal(np.asarray(again.net.apply(again.params, q)), np.asarray(out))
    with pytest.raises(CheckpointError, match="not 'env'"):
        load_checkpoint(tmp_path / "copy", "env")
    with pytest.raises(CheckpointError, match="geometry"):
        load_checkpoint(tmp_path / "copy", geometry_hash="0" * 64)
    weights = tmp_path / "copy" / "params.safetensors"
    data = bytearray(weights.read_bytes())
    data[-3] ^= 0xFF  # flip bits in a weight
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="SHA-256"):
        load_checkpoint(tmp_path / "copy")
    weights.write_bytes(bytes(data[: len(data) // 2]))  # truncated
    with pytest.raises(CheckpointError, match="SHA-256"):
        load_checkpoint(tmp_path / "copy")
    with pytest.raises(CheckpointError, match="no manifest"):
        load_checkpoint(tmp_path / "nothing_here")


@pytest.mark.parametrize("reuse", [1, 2])
def test_resumed_training_equals_an_uninterrupted_run(robot32, tmp_path, reuse):
    # reuse 2: a pool of 8 batches every 16 steps; the stop at 13 falls inside the first pool.
    net = NetConfig(kind="self", hidden=(16,))
    full = TrainConfig(steps=40, batch=64, eval_every=20, checkpoint_every=20, val_size=64,
                       data_reuse=reuse)  # fmt: skip
    train(net, full, robot32, tmp_path / "a", progress=False)
    assert TrainConfig(**full.to_dict()) == full
    train(net, full, robot32, tmp_path / "b", progress=False, stop_after=13)  # interrupted
    record = train(net, full, robot32, tmp_path / "b", resume=True, progress=False)
    assert record["resumed_from"] == 13 and record["steps"] == 40
    a, b = load_checkpoint(tmp_path / "a"), load_checkpoint(tmp_path / "b")
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=1e-6)
    if reuse > 1:  # the pool's batches are not the fresh ones
        fresh = train(net, dataclasses.replace(full, data_reuse=1, steps=2), robot32,
                      tmp_path / "c", progress=False)  # fmt: skip
        pooled = train(net, dataclasses.replace(full, steps=2), robot32, tmp_path / "d",
                       progress=False)  # fmt: skip
        assert fresh["final"]["loss"] != pooled["final"]["loss"]


def test_data_is_deterministic_and_labels_are_exact(robot32, tmp_path):
    arm = local_arm(robot32)
    b1 = jax.jit(env_batch, static_argnums=2)(jax.random.PRNGKey(4), arm, 2)
    b2 = jax.jit(env_batch, static_argnums=2)(jax.random.PRNGKey(4), arm, 2)
    np.testing.assert_array_equal(np.asarray(b1.points), np.asarray(b2.points))
    assert b1.points.shape == (2, 12 * 110, 3) and b1.labels.shape == (2, 12 * 110, 9)
    # Per-capsule labels (for capsule heads): each link's label is its capsules' minimum.
    caps = np.asarray(b1.capsule_labels)
    assert caps.shape == (2, 12 * 110, 12)
    first, second = C.LINK_CAPSULES
    np.testing.assert_array_equal(np.minimum(caps[..., first], caps[..., second]), b1.labels)
    inside = np.asarray(b1.labels.min(-1))[:, :25]  # the first 25 points lie inside capsule 0
    assert np.all(inside <= 1e-6)
    s1 = self_batch(jax.random.PRNGKey(1), robot32, 256)
    s2 = self_batch(jax.random.PRNGKey(1), robot32, 256)
    np.testing.assert_array_equal(np.asarray(s1.q), np.asarray(s2.q))
    # Pair labels (for pair heads): every capsule pair's exact distance; d is their minimum.
    want = np.asarray(jax.vmap(lambda q: self_distance_matrix(robot32, q))(s1.q[:8]))
    np.testing.assert_allclose(np.asarray(s1.pairs[:8]), want.reshape(8, -1), atol=1e-7)
    np.testing.assert_array_equal(np.asarray(s1.d), np.asarray(s1.pairs).min(-1))
    a, h1 = held_out_set("self", robot32, 7, 128, tmp_path)
    b, h2 = held_out_set("self", robot32, 7, 128, tmp_path)  # reloaded from the cache
    assert h1 == h2 and len(list(tmp_path.glob("self_7_128_*.npz"))) == 1
    np.testing.assert_array_equal(a["d"], b["d"])


def _fd(f, q, h=1e-6):
    return np.stack([(f(q + e * h) - f(q - e * h)) / (2 * h) for e in np.eye(q.shape[0])], -1)


def test_pair_loss_terms(robot):
    """Self network with pair heads: the loss's gradient term (grad_weight) is the band-weighted
    mean over samples and the 144 pairs of |d/dv net - d/dv exact| along the step's random unit
    direction v, each derivative checked here by central differences (float64); nearest_weight
    adds its weight to the pairs within nearest_margin of the sample's minimum."""
    from gms_jax.distance.data import self_pairs
    from gms_jax.distance.train import make_loss

    net = make_net(NetConfig(kind="self", hidden=(16, 16), pair_heads=True),
                   robot.q_min, robot.q_max)  # fmt: skip
    params = net.init(jax.random.PRNGKey(1), jnp.zeros(14))
    batch = self_batch(jax.random.PRNGKey(2), robot, 6)
    key = jax.random.PRNGKey(3)
    plain = make_loss(net, "self", robot, TrainConfig())(params, batch, key)
    cfg = TrainConfig(grad_weight=1.0)
    term = make_loss(net, "self", robot, cfg)(params, batch, key) - plain
    v = jax.random.normal(key, batch.q.shape, batch.q.dtype)
    v = np.asarray(v / jnp.linalg.norm(v, axis=-1, keepdims=True))
    q, h = np.asarray(batch.q), 1e-6
    exact = jax.vmap(lambda x: self_pairs(robot, x))
    dn = (net.apply(params, q + h * v) - net.apply(params, q - h * v)) / (2 * h)
    dt = (exact(q + h * v) - exact(q - h * v)) / (2 * h)
    w = 1.0 + cfg.band_weight * (np.asarray(batch.pairs) < cfg.band)
    np.testing.assert_allclose(term, np.mean(w * np.abs(dn - dt)), rtol=1e-6)
    assert term > 0
    near = TrainConfig(nearest_weight=2.0, nearest_margin=0.05)
    extra = make_loss(net, "self", robot, near)(params, batch, key) - plain
    pairs = np.asarray(batch.pairs)
    mask = pairs < np.asarray(batch.d)[:, None] + 0.05
    assert 6 <= mask.sum() < mask.size  # each sample's nearest pair, and not every pair
    pred = np.asarray(net.apply(params, q))
    np.testing.assert_allclose(extra, np.mean(2.0 * mask * np.abs(pred - pairs)), rtol=1e-6)


def test_kinematic_features_are_the_link_frame_geometry(robot):
    """`features="kinematic"`: the capsule distance of the point's link-frame coordinates is
    the oracle's per-link distance, and the keypoint distances are those between the arms'
    world capsule endpoints; a checkpoint carries (and restores) its chain."""
    from gms_jax.distance.kinematic import KinematicChain, env_point_features, self_features
    from gms_jax.geometry.oracle import env_link_labels
    from gms_jax.robot import capsules_world

    chain = KinematicChain.from_robot(robot)
    rng = np.random.default_rng(5)
    q = jnp.asarray(rng.uniform(robot.q_min, robot.q_max))
    pts = jnp.asarray(rng.uniform(-0.8, 0.8, (16, 3)))
    arm = robot.arms
    in_base = (pts - arm.base_pos[0]) @ arm.base_rot[0]
    local = np.asarray(env_point_features(chain, q[:7], in_base)).reshape(16, 9, 3)
    frame = np.asarray(arm.capsule_frame)
    a, b = np.asarray(arm.capsule_a[0]), np.asarray(arm.capsule_b[0])
    p = local[:, frame]  # (16, 12, 3): each point in each capsule's frame
    t = np.clip(np.einsum("nkx,kx->nk", p - a, b - a) / np.einsum("kx,kx->k", b - a, b - a), 0, 1)
    radius = np.asarray(arm.capsule_radius[0])
    d_caps = np.linalg.norm(p - (a + t[..., None] * (b - a)), axis=-1) - radius
    d_link = np.full((16, 9), np.inf)
    for k, f in enumerate(frame):
        d_link[:, f] = np.minimum(d_link[:, f], d_caps[:, k])
    want = np.asarray(env_link_labels(robot, q, pts))[0].T  # (16, 9) left arm
    np.testing.assert_allclose(d_link, want, atol=1e-12)
    caps = capsules_world(robot, q)
    ends = [np.concatenate([np.asarray(caps.a[i]), np.asarray(caps.b[i])]) for i in (0, 1)]
    want = np.linalg.norm(ends[0][:, None] - ends[1][None], axis=-1).reshape(-1)
    np.testing.assert_allclose(np.asarray(self_features(chain, q)), np.sqrt(want**2 + 1e-6),
                               atol=1e-12)  # fmt: skip
    with pytest.raises(ValueError, match="KinematicChain"):
        make_net(NetConfig(kind="env", features="kinematic"), arm.q_min[0], arm.q_max[0])
    other = arm.replace(joint_axis=arm.joint_axis.at[1, 0].set(arm.joint_axis[1, 0][::-1]))
    with pytest.raises(ValueError, match="identical arms"):
        KinematicChain.from_robot(robot.replace(arms=other))


@pytest.mark.parametrize("features", ["sincos", "kinematic", "pairwise"])
def test_learned_model_gradients_match_finite_differences(robot, features, tmp_path):
    """float64 networks (random weights, smooth activation): autodiff rows == central FD.
    `pairwise`: kinematic features, the self network one MLP shared by the capsule pairs."""
    from gms_jax.distance.kinematic import KinematicChain

    pairwise = features == "pairwise"
    features = "kinematic" if pairwise else features

    arm = robot.arms
    chain = KinematicChain.from_robot(robot)
    # The kinematic network with capsule heads: each link the minimum of its capsules' heads.
    env_cfg = NetConfig(kind="env", hidden=(32, 32), features=features,
                        capsule_heads=features == "kinematic")  # fmt: skip
    env_net = make_net(env_cfg, arm.q_min[0], arm.q_max[0], chain)
    self_net = make_net(NetConfig(kind="self", hidden=(32, 32), pair_heads=True,
                                  features=features, pairwise=pairwise),
                        robot.q_min, robot.q_max, chain)  # fmt: skip
    key = jax.random.PRNGKey(0)
    q0 = jnp.zeros(7)
    model = LearnedDistance(
        robot=robot,
        env_params=env_net.init(key, q0, jnp.zeros(3)),
        self_params=self_net.init(key, jnp.zeros(14)),
        env_net=env_net,
        self_net=self_net,
    )
    rng = np.random.default_rng(2)
    points = jnp.asarray(rng.uniform(-0.5, 0.8, (24, 3)))
    mask = jnp.asarray(rng.uniform(size=24) > 0.2)
    q = jnp.asarray(C.Q_HOME) + 0.1
    first, second = (list(i) for i in C.LINK_CAPSULES)
    env3 = jax.jit(lambda x: model.env_rows(x, points, mask, 3))  # one compile: FD reuses it
    d, g = jax.jit(model.d_env)(q, points, mask)
    d3, g3 = env3(q)
    np.testing.assert_allclose(d3[:, 0], d, atol=1e-12)
    np.testing.assert_allclose(g3, _fd(lambda x: np.asarray(env3(x)[0]), q), atol=1e-6)
    np.testing.assert_allclose(g, g3[:, 0], atol=1e-12)
    if env_cfg.capsule_heads:
        heads = env_net.apply(model.env_params, q[:7], points, per_capsule=True)  # (24, 12)
        links = env_net.apply(model.env_params, q[:7], points)  # (24, 9)
        assert heads.shape == (24, 12) and links.shape == (24, 9)
        np.testing.assert_array_equal(links, jnp.minimum(heads[:, first], heads[:, second]))
    self4 = jax.jit(lambda x: model.self_rows(x, 4))
    ds, gs = jax.jit(model.d_self)(q)
    # Pair heads: the k nearest pairs as rows, ascending, the first being d_self.
    assert model.max_self_rows == C.N_CAPSULES**2
    d4, g4 = self4(q)
    assert np.all(np.diff(np.asarray(d4)) >= 0) and np.isclose(d4[0], ds, atol=1e-12)
    np.testing.assert_allclose(g4, _fd(lambda x: np.asarray(self4(x)[0]), q), atol=1e-6)
    np.testing.assert_allclose(gs, g4[0], atol=1e-12)
    with pytest.raises(ValueError, match="k must be"):
        model.self_rows(q, 145)
    # An empty cloud: +inf and zero gradient, as the exact model.
    d, g = model.d_env(q, points, jnp.zeros(24, bool))
    assert np.all(np.isinf(d)) and not np.asarray(g).any()
    # The checkpoint restores the same function (the chain travels in the manifest).
    save_checkpoint(tmp_path / "s", self_net, model.self_params, geometry_hash=geometry_hash(robot))
    back = load_checkpoint(tmp_path / "s", "self", geometry_hash(robot))
    assert back.net == self_net
    np.testing.assert_array_equal(
        back.net.apply(back.params, q), self_net.apply(model.self_params, q)
    )


def test_learned_model_in_the_qp_and_a_rollout(trained, robot32):
    from gms_jax.sim.rollout import RolloutConfig, rollout
    from gms_jax.sim.scenario import paper_scenario
    from gms_jax.sim.scene import SimConfig, make_scene

    model = LearnedDistance.from_checkpoints(robot32, trained["env"][0], trained["self"][0])
    scene = make_scene(SimConfig(mode="kinematic"), dtype=jnp.float32)
    ctrl = Controller(robot=scene.robot, distance=model, barrier="log", env_rows=2)
    scn = paper_scenario(scene.robot, dtype=jnp.float32)
    cfg = RolloutConfig(points_per_obstacle=8, ik_iters=2)
    params = QPParams.create(dtype=jnp.float32)
    _, m = jax.jit(lambda k: rollout(scene, ctrl, params, scn, k, 8, cfg))(jax.random.PRNGKey(0))
    assert not bool(m.diverged) and int(m.steps) == 8
    assert np.isfinite(float(m.min_d_env)) and int(m.status_counts[3]) == 0
    with pytest.raises(ValueError, match="pair_heads=False"):  # one output: one row
        Controller(robot=scene.robot, distance=model, self_rows=2).step(
            params, ctrl.init(), _obs_for(scene.robot)
        )


def _obs_for(robot):
    from gms_jax.control import Observation
    from gms_jax.robot import tcp_pose

    q = jnp.asarray(C.Q_HOME, robot.dtype)
    p, r = tcp_pose(robot, q)
    return Observation(q=q, q_de=q, target_pos=p, target_rot=r,
                       points=jnp.zeros((4, 3), robot.dtype), mask=jnp.zeros(4, bool))  # fmt: skip


def test_sampled_pairs_are_the_nearest_and_a_fair_draw_of_the_rest(robot32):
    """Pair sampling (train.pairs_nearest / pairs_random): the nearest pairs by label, then
    others without repeats; a pairwise network's `pairs` outputs are its all-pairs outputs at
    those indices; averaged over draws, the sampled pair term is the all-pairs one."""
    from gms_jax.distance.kinematic import KinematicChain
    from gms_jax.distance.train import _weights, make_loss, sample_pairs

    cfg = NetConfig(kind="self", hidden=(16, 16), features="kinematic", pair_heads=True,
                    pairwise=True)  # fmt: skip
    net = make_net(cfg, robot32.q_min, robot32.q_max, KinematicChain.from_robot(robot32))
    params = net.init(jax.random.PRNGKey(1), jnp.zeros(14))
    batch = self_batch(jax.random.PRNGKey(2), robot32, 8)
    labels = np.asarray(batch.pairs)
    idx, scale = sample_pairs(jax.random.PRNGKey(3), batch.pairs, 4, 6)
    idx = np.asarray(idx)
    assert idx.shape == (8, 10)
    np.testing.assert_allclose(scale, [1.0] * 4 + [140 / 6] * 6, rtol=1e-6)
    for row, lab in zip(idx, labels, strict=True):
        assert len(set(row.tolist())) == 10  # no pair twice
        np.testing.assert_array_equal(np.sort(lab[row[:4]]), np.sort(lab)[:4])
    full = np.asarray(net.apply(params, batch.q))
    part = np.asarray(net.apply(params, batch.q, pairs=jnp.asarray(idx)))
    np.testing.assert_allclose(part, np.take_along_axis(full, idx, -1), rtol=1e-6, atol=1e-7)
    cfg = TrainConfig()
    w = np.asarray(_weights(batch.pairs, cfg))
    pair_term = np.mean(w * np.abs(full - labels))
    draws = []
    for k in range(400):
        i, sc = sample_pairs(jax.random.PRNGKey(k), batch.pairs, 4, 6)
        i = np.asarray(i)
        lab, pr = np.take_along_axis(labels, i, -1), np.take_along_axis(full, i, -1)
        draws.append(np.sum(np.asarray(sc) * np.asarray(_weights(lab, cfg)) * np.abs(pr - lab))
                     / labels.size)  # fmt: skip
    assert abs(np.mean(draws) - pair_term) < 4 * np.std(draws) / np.sqrt(len(draws))
    assert np.std(draws) > 0  # the draws differ
    sampled = make_loss(net, "self", robot32, TrainConfig(pairs_nearest=4, pairs_random=6))
    assert np.isfinite(float(sampled(params, batch, jax.random.PRNGKey(4))))


def test_bad_configs_name_the_field():
    with pytest.raises(ValueError, match=r"net\.kind"):
        NetConfig(kind="both")
    with pytest.raises(ValueError, match=r"net\.activation"):
        NetConfig(activation="swish2")
    with pytest.raises(ValueError, match=r"net\.hidden"):
        NetConfig(hidden=())
    with pytest.raises(ValueError, match=r"net\.pair_heads"):
        NetConfig(kind="env", pair_heads=True)
    with pytest.raises(ValueError, match=r"net\.capsule_heads"):
        NetConfig(kind="self", capsule_heads=True)
    with pytest.raises(ValueError, match=r"net\.pairwise"):  # it reads the keypoint distances
        NetConfig(kind="self", pair_heads=True, features="sincos", pairwise=True)
    with pytest.raises(ValueError, match=r"train\.steps"):
        TrainConfig(steps=0)
    with pytest.raises(ValueError, match=r"train\.lr"):
        TrainConfig(lr=1e-5, lr_end=1e-3)
    from gms_jax.distance.train import make_loss

    with pytest.raises(ValueError, match=r"train\.nearest_weight"):  # no pairs to weigh
        make_loss(make_net(NetConfig(kind="self"), jnp.zeros(14), jnp.ones(14)), "self", None,
                  TrainConfig(nearest_weight=1.0))  # fmt: skip
    with pytest.raises(ValueError, match=r"train\.pairs_nearest"):
        TrainConfig(pairs_nearest=100, pairs_random=50)
    with pytest.raises(ValueError, match=r"train\.pairs_nearest"):
        TrainConfig(pairs_random=8)
    with pytest.raises(ValueError, match=r"train\.grad_weight"):
        TrainConfig(pairs_nearest=8, grad_weight=1.0)
    with pytest.raises(ValueError, match=r"not pairwise"):
        make_loss(make_net(NetConfig(kind="self"), jnp.zeros(14), jnp.ones(14)), "self", None,
                  TrainConfig(pairs_nearest=8))  # fmt: skip
    with pytest.raises(ValueError, match=r"pairwise"):
        net = make_net(NetConfig(kind="self"), jnp.zeros(14), jnp.ones(14))
        net.init(jax.random.PRNGKey(0), jnp.zeros(14), pairs=jnp.zeros(3, int))


def test_time_budget_fits_the_plan():
    # 1,000 configured steps, 400 done, 60 s left: at 10 steps/s 600 more fit (all of them);
    # at 5 steps/s (another job on the card) only 300 more; past the budget it stops now.
    assert fit_total(1000, 400, 10.0, 60.0) == 1000
    assert fit_total(1000, 400, 5.0, 60.0) == 700
    assert fit_total(1000, 400, 5.0, -3.0) == 400
    assert fit_total(1000, 400, 1e6, 60.0) == 1000  # never longer than the configured steps


def test_evaluation_metrics_on_known_numbers():
    from gms_jax.distance.evaluate import _cosines, _summary, _switches

    # Pair heads: sample 0 picks pair 1 (exact 0.015 m, nearest 0.010 m: 5 mm farther); in
    # sample 1 the heads pick the nearest, whose two nearest pairs are 1 mm apart (a tie).
    pairs = np.array([[0.010, 0.015, 0.300], [0.050, 0.051, 0.200]])
    heads = np.array([[0.014, 0.012, 0.300], [0.047, 0.052, 0.200]])
    switch, why = _switches(heads, pairs)
    np.testing.assert_array_equal(switch, [True, False])
    assert why["switch_gap_median"] == pytest.approx(0.005)
    assert why["near_tie_rate"] == pytest.approx(0.5)
    assert why["nearest_pair_head_mae"] == pytest.approx((0.004 + 0.003) / 2)

    a = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [0.0, 0.0]])
    b = np.array([[1.0, 0.0], [1.0, 0.0], [-1.0, -1.0], [1.0, 0.0]])  # cos 1, 0, -1, (none)
    crease = np.array([False, True, True, True])  # samples 2, 3 (and 4, no cosine) near one
    switch = np.array([True, False, True, False])  # the network's nearest is another part
    axis = np.array([0.01, 0.03, 0.01, 0.2])  # the nearest pair's axis distances
    c = _cosines(a, b, np.array([-0.1, 0.05, 0.1, 0.1]), np.array([2, 0, 2, 1]), n_links=3,
                 crease=crease, switch=switch, axis=axis)  # fmt: skip
    crossing, mid, far = c["grad_cosine_band_by_axis"]  # [0, 2 cm), [2, 5 cm), beyond
    assert (crossing["samples"], mid["samples"], far["samples"]) == (2, 1, 0)
    assert crossing["cosine"] == pytest.approx(0.0)  # samples 1 and 3: cos 1, -1
    assert crossing["deficit_share"] == pytest.approx(2 / 3) and np.isnan(far["cosine"])
    assert c["grad_cosine_band_switch"] == pytest.approx(0.0)  # samples 1 and 3: cos 1, -1
    assert c["grad_switch_rate"] == pytest.approx(2.0 / 3.0)
    assert c["grad_cosine_band_switch_share"] == pytest.approx(2.0 / 3.0)  # 0 + 2 of 3
    bins = {(b["lo"], b["hi"]): b for b in c["grad_cosine_band_by_distance"]}
    assert [b["samples"] for b in c["grad_cosine_band_by_distance"]] == [1, 0, 1, 1]
    deep, below, above = bins[(-np.inf, -0.02)], bins[(0.0, 0.1)], bins[(0.1, 0.2)]
    assert (deep["cosine"], deep["deficit_share"]) == (pytest.approx(1.0), pytest.approx(0.0))
    assert (below["cosine"], below["deficit_share"]) == (pytest.approx(0.0), pytest.approx(1 / 3))
    assert (above["cosine"], above["deficit_share"]) == (pytest.approx(-1.0), pytest.approx(2 / 3))
    assert c["grad_cosine_band_crease"] == pytest.approx(-0.5)
    assert c["grad_cosine_band_crease_share"] == pytest.approx(3.0 / 3.0)  # (1 + 2) of 0 + 1 + 2
    assert c["grad_cosine_band"] == pytest.approx(0.0)
    assert c["grad_cosine_band_median"] == pytest.approx(0.0)
    assert c["grad_cosine_band_outside"] == pytest.approx(-0.5)  # samples 2 and 3 (d >= 0)
    assert c["grad_cosine_band_inside"] == pytest.approx(1.0)  # sample 1 (d < 0)
    by_link = c["grad_cosine_band_by_link"]  # link 1: only the zero gradient (no cosine)
    assert by_link[0] == pytest.approx(0.0) and by_link[1] is None
    assert by_link[2] == pytest.approx(0.0)  # samples 1 and 3: cos 1 and -1
    true = np.array([0.05, 0.08, 0.095, 0.3])
    pred = np.array([0.12, 0.07, 0.2, 0.3])  # 0.05 called safe; 0.095 is not below 0.09
    s = _summary(pred, true, lam=0.1, band=0.2)
    assert (s["unsafe_samples"], s["false_safe_count"]) == (2, 1)
    assert s["false_safe_rate"] == pytest.approx(0.5)
    assert s["band_mae"] == pytest.approx((0.07 + 0.01 + 0.105) / 3)
    assert s["max_abs_error"] == pytest.approx(0.105)


def _train_ab():
    import importlib.util

    path = C.PROJECT_ROOT / "experiments" / "train_ab.py"
    spec = importlib.util.spec_from_file_location("train_ab", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_train_ab_tabulates_finished_arms_reruns_none_and_reports_a_failed_one(tmp_path):
    ab = _train_ab()
    with pytest.raises(Exception, match="NAME="):
        ab.parse_arm("net=self")  # the name left out
    arm = ab.parse_arm("a=net=self 'net.hidden=[8, 8]'")
    assert arm == ("a", ["net=self", "net.hidden=[8, 8]"])
    for i, name in enumerate(("r1", "r4")):  # finished before: eval.json present, not rerun
        run = tmp_path / name
        run.mkdir()
        (run / "train.json").write_text(json.dumps({"kind": "self", "steps": 100 * (i + 1),
                                                    "train_time_s": 10.0}))  # fmt: skip
        metrics = {"mae": 0.004 + 0.001 * i, "band_mae": 0.005, "grad_cosine_band": 0.9,
                   "false_safe_rate": 1e-4}  # fmt: skip
        (run / "eval.json").write_text(json.dumps({"device": "cpu", "metrics": metrics,
                                                   "test_set": {"sha256": "abc"}}))  # fmt: skip
        (run / "opt_state.safetensors").write_bytes(b"x")
    arms = ["--arm", "r1=net=self train.self.data_reuse=1",
            "--arm", "r4=net=self train.self.data_reuse=4"]  # fmt: skip
    assert ab.main([*arms, "--out", str(tmp_path)]) == 0
    out = json.loads((tmp_path / "ab.json").read_text())
    assert [r["steps"] for r in out["arms"]] == [100, 200]
    assert out["arms"][1]["mae"] == pytest.approx(0.005)
    assert not (tmp_path / "r1" / "opt_state.safetensors").exists()
    table = (tmp_path / "ab.md").read_text()
    assert "| r4 |" in table and "| 200 |" in table and "5.00 / 5.00" in table
    with pytest.raises(SystemExit):  # two arms of one name
        ab.main(["--arm", "a=net=env", "--arm", "a=net=self", "--out", str(tmp_path)])
    broken = ["--arm", "r1=net=self", "--arm", "broken=net=no_such_net"]
    assert ab.main([*broken, "--out", str(tmp_path)]) == 1  # hydra refused its config
    row = json.loads((tmp_path / "ab.json").read_text())["arms"][1]
    assert row["arm"] == "broken" and row["returncode"] != 0 and "mae" not in row
    assert "no_such_net" in (tmp_path / "broken.log").read_text()


def test_training_profiles_give_each_kind_its_architecture():
    """configs/train/*.yaml: each network kind gets its profile's `arch` entry (the self
    network pairwise on the CPU), and command-line `net.*` overrides still win."""
    import importlib.util

    from hydra import compose, initialize_config_dir

    spec = importlib.util.spec_from_file_location("td", C.PROJECT_ROOT / "experiments" /
                                                  "train_distance.py")  # fmt: skip
    td = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(td)
    got = {}
    with initialize_config_dir(config_dir=str(C.PROJECT_ROOT / "configs"), version_base="1.3"):
        for overrides in (["net=env"], ["net=self"], ["net=env", "train=gpu"],
                          ["net=self", "train=gpu"], ["net=self", "net.hidden=[8,8]"],
                          ["net=self", "net.pairwise=false"]):  # fmt: skip
            net, _, _ = td.build(compose("train_distance", overrides=overrides))
            got[" ".join(overrides)] = (net.hidden, net.capsule_heads, net.pairwise)
    assert got == {
        "net=env": ((128, 128, 128), False, False),
        "net=self": ((64, 64, 64), False, True),
        "net=env train=gpu": ((256,) * 4, True, False),
        "net=self train=gpu": ((128, 128, 128), False, True),
        "net=self net.hidden=[8,8]": ((8, 8), False, True),
        "net=self net.pairwise=false": ((64, 64, 64), False, False),
    }
