"""Export bundle and the numpy real-time controller: round trip, tampering, holds, parity."""

import dataclasses
import json
import os
import pickle
import shutil
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gms_jax import constants as C
from gms_jax.control import Controller as JaxController
from gms_jax.control import Observation, QPParams
from gms_jax.distance import LearnedDistance, NetConfig, make_net
from gms_jax.distance.kinematic import KinematicChain
from gms_jax.export import ExportConfig
from gms_jax.perception.cloud import remove_robot_points, vicinity_mask
from gms_jax.realtime import (
    DEADLINE_MISSED,
    INVALID_INPUT,
    STALE_INPUT,
    BundleError,
    Controller,
    read_bundle,
)
from gms_jax.realtime.mlp import NumpyMLP
from gms_jax.robot import geometry_hash, jacobian, rotation_error, tcp_pose
from gms_jax.robot.ik import ik_dls

N_POINTS = 128


BUNDLES = pytest.mark.parametrize("kind", ["sincos", "kinematic"])


def _bundle_and_checkpoints(request, kind):
    if kind == "kinematic":
        return request.getfixturevalue("kin_bundle"), request.getfixturevalue("kin_checkpoints")
    return request.getfixturevalue("bundle"), request.getfixturevalue("checkpoints")


def test_bundle_round_trip(bundle, checkpoints, robot):
    b = read_bundle(bundle)
    m = b.manifest
    assert m["schema"] == "gms_jax.bundle/1" and m["controller"]["env_rows"] == 4
    assert m["controller"]["self_rows"] == 4 and m["controller"]["env_gate"] == 0.3
    assert m["qp_params"]["lambda_env"] == pytest.approx(0.1)
    assert m["robot"]["geometry_hash"] == geometry_hash(robot)
    from safetensors.numpy import load_file

    stored = load_file(str(checkpoints[0] / "params.safetensors"))
    np.testing.assert_array_equal(b.env_net.kernels[1], stored["params/Dense_1/kernel"])
    for kind in ("env", "self"):
        assert m["networks"][kind]["onnx_max_abs_diff_vs_flax"] < 1e-5
    rt = Controller.from_bundle(bundle)
    np.testing.assert_allclose(rt.chain.q_min, np.asarray(robot.q_min))
    assert rt.candidates == m["controller"]["candidates"] == 8
    assert m["controller"]["self_margin"] is None and rt.self_margin is None  # not pairwise
    with pytest.raises(ValueError, match="self_margin is for a pairwise"):
        Controller.from_bundle(bundle, self_margin=0.01)
    assert rt.env_net.dtype == np.float32 and m["controller"]["net_dtype"] == "float32"


@BUNDLES
def test_onnx_matches_flax(request, kind):
    import onnxruntime as ort

    from gms_jax.distance import load_checkpoint

    bundle, checkpoints = _bundle_and_checkpoints(request, kind)
    for net in ("env", "self"):
        assert read_bundle(bundle).manifest["networks"][net]["net"]["features"] == kind

    rng = np.random.default_rng(3)
    for kind, ckpt in zip(("env", "self"), checkpoints, strict=True):
        c = load_checkpoint(ckpt)
        sess = ort.InferenceSession(
            str(bundle / f"{kind}.onnx"), providers=["CPUExecutionProvider"]
        )
        q = rng.uniform(-2, 2, (64, c.cfg.n_joints)).astype(np.float32)
        feeds = {"q": q}
        p = None
        if kind == "env":
            p = rng.uniform(-1, 1, (64, 3)).astype(np.float32)
            feeds["point"] = p
        got = sess.run(["d"], feeds)[0]
        want = np.asarray(
            c.net.apply(c.params, jnp.asarray(q), None if p is None else jnp.asarray(p))
        )
        assert np.max(np.abs(got - want)) < 1e-5


@pytest.mark.parametrize("activation", ["silu", "gelu", "leaky_relu", "tanh", "softplus"])
def test_numpy_mlp_matches_flax(robot, activation):
    cfg = NetConfig(kind="env", hidden=(16, 16), activation=activation)
    lo, hi = np.asarray(robot.q_min)[:7], np.asarray(robot.q_max)[:7]
    net = make_net(cfg, lo, hi)
    params = net.init(jax.random.PRNGKey(0), jnp.zeros(7), jnp.zeros(3))
    layers = params["params"]
    n = len(layers)
    mlp = NumpyMLP(
        "env",
        "sincos",
        activation,
        lo,
        hi,
        tuple(np.asarray(layers[f"Dense_{i}"]["kernel"], np.float64) for i in range(n)),
        tuple(np.asarray(layers[f"Dense_{i}"]["bias"], np.float64) for i in range(n)),
    )
    rng = np.random.default_rng(1)
    q = rng.uniform(lo, hi, (2, 7))
    pts = rng.uniform(-0.8, 0.8, (10, 3))
    owner = np.array([0] * 5 + [1] * 5)
    out, cache = mlp.forward(q, pts, owner)
    want = jax.vmap(lambda qq, p: net.apply(params, qq, p))(jnp.asarray(q[owner]), jnp.asarray(pts))
    np.testing.assert_allclose(out, np.asarray(want), atol=1e-12)
    rows, outs = np.array([0, 3, 7]), np.array([2, 8, 5])
    g = mlp.grad_q(cache, rows, outs)
    for j, (r, o) in enumerate(zip(rows, outs, strict=True)):

        def link(qq, r=r, o=o):
            return net.apply(params, qq, jnp.asarray(pts[r]))[o]

        g_want = jax.grad(link)(jnp.asarray(q[owner[r]]))
        np.testing.assert_allclose(g[j], np.asarray(g_want), atol=1e-10)


def test_numpy_pair_head_self_net_matches_flax(robot):
    """A pair-head self network: the NumPy d_self is the Flax outputs' minimum, with its
    gradient."""
    from gms_jax.distance.nets import min_distance

    cfg = NetConfig(kind="self", hidden=(16, 16), pair_heads=True)
    lo, hi = np.asarray(robot.q_min), np.asarray(robot.q_max)
    net = make_net(cfg, lo, hi)
    params = net.init(jax.random.PRNGKey(3), jnp.zeros(14))
    layers = params["params"]
    n = len(layers)
    mlp = NumpyMLP(
        "self", "sincos", "silu", lo, hi,
        tuple(np.asarray(layers[f"Dense_{i}"]["kernel"], np.float64) for i in range(n)),
        tuple(np.asarray(layers[f"Dense_{i}"]["bias"], np.float64) for i in range(n)),
    )  # fmt: skip
    q = np.random.default_rng(4).uniform(lo, hi)
    d, g = mlp.value_and_grad(q)
    d_want, g_want = jax.value_and_grad(lambda x: min_distance(net.apply(params, x)))(
        jnp.asarray(q)
    )
    assert net.apply(params, jnp.asarray(q)).shape == (C.N_CAPSULES**2,)
    np.testing.assert_allclose(d, float(d_want), atol=1e-12)
    np.testing.assert_allclose(g, np.asarray(g_want), atol=1e-10)


def test_pairwise_self_net_numpy_and_onnx_match_flax(bundle, robot):
    """A pairwise self network (one MLP shared by the capsule pairs): the NumPy rows (the 4
    nearest pairs, gradients through the keypoint distances and the chain) and the ONNX
    graph against Flax."""
    from gms_jax.export.onnx import mlp_to_onnx, onnx_parity

    cfg = NetConfig(kind="self", hidden=(16, 16), features="kinematic", pair_heads=True,
                    pairwise=True)  # fmt: skip
    lo, hi = np.asarray(robot.q_min), np.asarray(robot.q_max)
    net = make_net(cfg, lo, hi, KinematicChain.from_robot(robot))
    params = net.init(jax.random.PRNGKey(5), jnp.zeros(14))
    layers = params["params"]
    n = len(cfg.hidden) + 1
    arrays = [tuple(np.asarray(layers[f"Dense_{i}"][k], np.float64) for i in range(n))
              for k in ("kernel", "bias")]  # fmt: skip
    mlp = NumpyMLP("self", "kinematic", "silu", lo, hi, *arrays,
                   pair_embedding=np.asarray(layers["pair_embedding"], np.float64))  # fmt: skip
    assert mlp.n_outputs == C.N_CAPSULES**2 and mlp.pairwise
    rt = Controller.from_bundle(bundle)
    rng = np.random.default_rng(6)
    for _ in range(3):
        q = rng.uniform(lo, hi)
        S = rt.chain.frames(q)
        x, cache = rt.features.self_(*rt._capsules(S))
        d, g = mlp.smallest(q, 4, x, lambda g_x, S=S, cache=cache: rt.features.self_grad(
            S, cache, g_x))  # fmt: skip
        out = np.asarray(net.apply(params, jnp.asarray(q)))
        pairs = np.argsort(out, kind="stable")[:4]
        np.testing.assert_allclose(d, out[pairs], atol=1e-12)
        for row, pair in zip(g, pairs, strict=True):
            want = jax.grad(lambda qq, pair=pair: net.apply(params, qq)[pair])(jnp.asarray(q))
            np.testing.assert_allclose(row, np.asarray(want), atol=1e-10)
        # On a subset of the pairs: the 4 smallest of theirs, the same gradients; an empty
        # subset gives +inf rows.
        some = np.flatnonzero(rng.random(C.N_CAPSULES**2) < 0.3)
        d_s, g_s = mlp.smallest(q, 4, x, lambda g_x, S=S, cache=cache: rt.features.self_grad(
            S, cache, g_x), pairs=some)  # fmt: skip
        picked = some[np.argsort(out[some], kind="stable")[:4]]
        np.testing.assert_allclose(d_s, out[picked], atol=1e-12)
        g_all = mlp.smallest(q, 144, x, lambda g_x, S=S, cache=cache: rt.features.self_grad(
            S, cache, g_x))[1]  # fmt: skip
        rank = np.argsort(np.argsort(out, kind="stable"))  # each pair's row in g_all
        np.testing.assert_allclose(g_s, g_all[rank[picked]], atol=1e-12)
        d_e, g_e = mlp.smallest(q, 4, x, None, pairs=some[:0])
        assert np.all(np.isinf(d_e)) and not g_e.any()
    flat = {"params/pair_embedding": np.asarray(layers["pair_embedding"], np.float32)} | {
        f"params/Dense_{i}/{k}": np.asarray(layers[f"Dense_{i}"][k], np.float32)
        for i in range(n) for k in ("kernel", "bias")
    }  # fmt: skip
    model = mlp_to_onnx(cfg, lo, hi, flat, net.chain)
    p32 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), params)
    diff = onnx_parity(model, lambda qq, _: net.apply(p32, jnp.asarray(qq)), cfg, n=64)
    assert diff is not None and diff < 1e-5


def _tampered(bundle, tmp_path, edit):
    dst = tmp_path / "t"
    shutil.copytree(bundle, dst)
    edit(dst)
    return dst


def test_numpy_kinematics_match_jax(bundle, robot):
    """The real-time chain's TCP poses, Jacobians and rotation errors (angles up to pi, both
    of its branches) against the JAX kinematics in float64."""
    from scipy.spatial.transform import Rotation

    from gms_jax.realtime.kinematics import rotation_error as np_rotation_error

    chain = Controller.from_bundle(bundle).chain
    rng = np.random.default_rng(5)
    for _ in range(8):
        q = rng.uniform(chain.q_min, chain.q_max)
        S = chain.frames(q)
        tcp = chain.tcp_pose(S)
        pos, rot = tcp_pose(robot, jnp.asarray(q))
        np.testing.assert_allclose(tcp[:, :3, 3], pos, atol=1e-12)
        np.testing.assert_allclose(tcp[:, :3, :3], rot, atol=1e-12)
        np.testing.assert_allclose(chain.tcp_jacobian(S, tcp), jacobian(robot, jnp.asarray(q)),
                                   atol=1e-12)  # fmt: skip
    axes = Rotation.random(64, random_state=1).as_rotvec()
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([np.linspace(0.0, np.pi, 60), [1e-12, 0.5 * np.pi, np.pi, np.pi]])
    r = Rotation.random(64, random_state=2).as_matrix()
    target = Rotation.from_rotvec(axes * angles[:, None]).as_matrix() @ r
    ours = np.concatenate([np_rotation_error(target[i : i + 2], r[i : i + 2])
                           for i in range(0, 64, 2)])  # fmt: skip
    np.testing.assert_allclose(ours, jax.vmap(rotation_error)(target, r), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(ours, axis=1), angles, atol=1e-7)


def test_linalg_solve_matches_numpy(monkeypatch):
    """The LAPACK ufunc path of `realtime.linalg.solve` (batched and single right-hand sides)
    equals np.linalg.solve, and so does its fallback."""
    from gms_jax.realtime import linalg

    rng = np.random.default_rng(4)
    a = rng.normal(size=(2, 6, 6))
    a = a @ a.transpose(0, 2, 1) + 0.01 * np.eye(6)
    b, b1 = rng.normal(size=(2, 6, 1)), rng.normal(size=6)

    def check():
        np.testing.assert_allclose(linalg.solve(a, b), np.linalg.solve(a, b), rtol=1e-12)
        np.testing.assert_allclose(linalg.solve(a[0], b1), np.linalg.solve(a[0], b1), rtol=1e-12)

    assert linalg._gesv is not None  # the pinned numpy has the ufunc
    check()
    monkeypatch.setattr(linalg, "_gesv", None)
    check()


def test_tampered_bundles_are_refused(bundle, tmp_path):
    def flip_weights(d):
        raw = bytearray((d / "env.safetensors").read_bytes())
        raw[-1] ^= 1
        (d / "env.safetensors").write_bytes(bytes(raw))

    def edit_manifest(d):
        m = json.loads((d / "manifest.json").read_text())
        m["qp_params"]["lambda_env"] = 0.01
        (d / "manifest.json").write_text(json.dumps(m))

    def rehash_edit(d):  # an edit whose content digest is recomputed still fails the geometry
        from gms_jax.realtime.bundle import manifest_digest

        m = json.loads((d / "manifest.json").read_text())
        m["robot"]["arrays"]["capsule_radius"][0][0] += 0.01
        m["content_sha256"] = manifest_digest(m)
        (d / "manifest.json").write_text(json.dumps(m))

    cases = [
        (flip_weights, "env.safetensors: SHA-256"),
        (edit_manifest, "edited after export"),
        (rehash_edit, "geometry_hash does not match"),
        (lambda d: (d / "self.onnx").unlink(), "self.onnx is missing"),
        (lambda d: (d / "manifest.json").write_text("{"), "not valid JSON"),
        (lambda d: (d / "manifest.json").unlink(), "no manifest.json"),
    ]
    for i, (edit, message) in enumerate(cases):
        path = _tampered(bundle, tmp_path / str(i), edit)
        with pytest.raises(BundleError, match=message):
            Controller.from_bundle(path)


_TCP = {}


def _state(robot, rng):
    """A random state near home: q, TCP targets near the TCPs, a cloud around the hands."""
    if "f" not in _TCP:
        _TCP["f"] = jax.jit(lambda q: tcp_pose(robot, q))
    q = np.clip(C.Q_HOME + rng.normal(0, 0.3, 14), np.asarray(robot.q_min), np.asarray(robot.q_max))
    tp, tr = _TCP["f"](jnp.asarray(q + rng.normal(0, 0.1, 14)))
    tcp, _ = _TCP["f"](jnp.asarray(q))
    pts = np.asarray(tcp).mean(0) + rng.normal(0, 0.25, (N_POINTS, 3))
    return q, np.asarray(tp), np.asarray(tr), pts


def test_invalid_input_gives_hold(bundle, robot):
    rt = Controller.from_bundle(bundle, max_age_s=0.1, deadline_s=10.0)
    q, tp, tr, pts = _state(robot, np.random.default_rng(0))
    bad_q = q.copy()
    bad_q[3] = np.nan
    cases = [
        ((bad_q, pts, (tp, tr)), {}, INVALID_INPUT),
        ((q[:7], pts, (tp, tr)), {}, INVALID_INPUT),
        ((q, pts[:, :2], (tp, tr)), {}, INVALID_INPUT),
        ((q, pts, (tp * np.nan, tr)), {}, INVALID_INPUT),
        ((q, pts, np.zeros((2, 3))), {}, INVALID_INPUT),
        ((q, "not points", (tp, tr)), {}, INVALID_INPUT),
        ((q, pts, (tp, tr)), {"stamp": time.monotonic() - 1.0}, STALE_INPUT),
    ]
    for args, kw, status in cases:
        dq, info = rt.step(*args, **kw)
        assert info.status == status and info.hold and info.message, info
        np.testing.assert_array_equal(dq, 0.0)
    tight = Controller.from_bundle(bundle, deadline_s=1e-9)
    dq, info = tight.step(q, pts, (tp, tr))
    assert info.status == DEADLINE_MISSED and not dq.any()
    # Targets as a list of two 4 x 4 poses equal the (pos, rot) tuple.
    poses = [
        np.block([[r, p[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])
        for p, r in zip(tp, tr, strict=True)
    ]
    rt.reset()
    dq_a, _ = rt.step(q, pts, poses)
    rt.reset()
    dq_b, _ = rt.step(q, pts, (tp, tr))
    np.testing.assert_array_equal(dq_a, dq_b)
    # NaN points are dropped, not a hold; the step still solves.
    pts_nan = pts.copy()
    pts_nan[::7] = np.nan
    dq, info = rt.step(q, pts_nan, (tp, tr))
    assert not info.hold and np.all(np.isfinite(dq))


def test_float32_filter_keeps_the_same_points(bundle, robot):
    """The numpy float32 filter (its default) against float64, and the kernel's (float64, the
    direct formula) against both, on random states with points placed on the robot's capsules
    and in the cloud around the hands: the same points kept, their capsule distances within
    1e-5 m (1e-12 m for the kernel), and the same dq."""
    f32 = Controller.from_bundle(bundle, deadline_s=10.0, kernels="numpy")
    f64 = Controller.from_bundle(bundle, filter_dtype="float64", deadline_s=10.0, kernels="numpy")
    fc = Controller.from_bundle(bundle, deadline_s=10.0)  # the kernel where built
    assert f32.filter_dtype == np.float32 and f64.filter_dtype == np.float64
    rng = np.random.default_rng(11)
    kept_any = 0
    for _ in range(20):
        q, tp, tr, pts = _state(robot, rng)
        S = f64.chain.frames(q)
        a, b = f64._capsules(S)
        c = rng.integers(0, 24, 100)
        u = rng.normal(size=(100, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        on_robot = (a.reshape(-1, 3)[c] + rng.uniform(0, 1, (100, 1)) * (b - a).reshape(-1, 3)[c]
                    + f64.cap_r_flat[c] * u)  # fmt: skip
        cloud = np.concatenate([pts, on_robot])
        k32, d32 = f32._filter(S, cloud)
        k64, d64 = f64._filter(S, cloud)
        assert d32.dtype == np.float32 and d64.dtype == np.float64
        np.testing.assert_array_equal(k32, k64)
        np.testing.assert_allclose(d32, d64, rtol=0, atol=1e-5)
        kept_any += k64.shape[0]
        kc, dc = fc._filter(S, cloud)
        np.testing.assert_array_equal(kc, k64)
        np.testing.assert_allclose(dc, d64, rtol=0, atol=1e-12)
        dq64 = f64.step(q, cloud, (tp, tr))[0]
        np.testing.assert_allclose(f32.step(q, cloud, (tp, tr))[0], dq64, rtol=0, atol=1e-12)
        np.testing.assert_allclose(fc.step(q, cloud, (tp, tr))[0], dq64, rtol=0, atol=1e-12)
    assert kept_any > 100
    with pytest.raises(ValueError, match="filter_dtype"):
        Controller.from_bundle(bundle, filter_dtype="float16")
    # Coinciding anchors up to rounding: a segment with |d|^2 ~ 1e-50 m^2 overflows 1 / |d|^2 in
    # float32; it must count as a point there (finite, the float64 distances), not give NaN.
    from gms_jax.realtime.geometry import Segments, point_features

    a = np.array([[0.1, 0.2, 0.3], [0.0, 0.0, 0.5]])
    seg = Segments.of(a, a + np.array([[1e-25, 0.0, 0.0], [0.0, 0.1, 0.0]]))
    X = point_features(np.random.default_rng(0).normal(size=(3, 50)))
    with np.errstate(all="raise"):
        sq32 = seg.astype(np.float32).sq_distances(X.astype(np.float32))
    np.testing.assert_allclose(sq32, seg.sq_distances(X), rtol=1e-5, atol=1e-6)


def test_env_gate_skips_far_links(bundle, robot):
    """Links farther than env_gate from the cloud (exact distance) give no row and no network
    run; with every link inside the gate the rows are the ungated ones."""
    q, tp, tr, _ = _state(robot, np.random.default_rng(2))
    assert Controller.from_bundle(bundle).env_gate == 0.3
    full = Controller.from_bundle(bundle, env_gate=None, deadline_s=10.0)
    tcp, _ = _TCP["f"](jnp.asarray(q))
    u = np.random.default_rng(3).normal(size=(64, 3))
    pts = np.asarray(tcp)[0] + 0.2 * u / np.linalg.norm(u, axis=1, keepdims=True)
    kept, d_caps = full._filter(full.chain.frames(q), pts)
    d_arm = d_caps[:12].min()  # the left arm's nearest capsule to the kept cloud
    assert kept.shape[0] > 0 and 0.0 < d_arm and d_caps[12:].min() > d_arm
    _, info_full = full.step(q, pts, (tp, tr))
    assert np.isfinite(info_full.d[:3]).all()
    far = Controller.from_bundle(bundle, env_gate=0.5 * d_arm, deadline_s=10.0)
    _, info = far.step(q, pts, (tp, tr))
    assert np.all(np.isinf(info.d[:6])), info.d
    wide = Controller.from_bundle(bundle, env_gate=d_caps.max() + 1.0, deadline_s=10.0)
    full.reset()
    dq_full, info_full = full.step(q, pts, (tp, tr))
    dq, info = wide.step(q, pts, (tp, tr))
    np.testing.assert_array_equal(info.d, info_full.d)
    np.testing.assert_array_equal(dq, dq_full)
    with pytest.raises(ValueError, match="env_gate"):
        Controller.from_bundle(bundle, env_gate=-1.0)
    with pytest.raises(ValueError, match="self_rows"):
        ExportConfig(self_rows=0)
    with pytest.raises(ValueError, match="env_gate"):
        ExportConfig(env_gate="never")
    from gms_jax.export.bundle import resolve_env_gate

    class Unevaluated:  # a checkpoint directory without eval.json: no gate
        path = bundle.parent

    assert resolve_env_gate(ExportConfig(), Unevaluated()) is None
    assert resolve_env_gate(ExportConfig(env_gate=0.25), Unevaluated()) == 0.25


def test_self_gate_drops_only_far_arm_arm_rows(bundle, robot):
    """The auto self gate is the largest d_self at which a log row can bind in one step
    (d ln(d / mu) = 28 m x 0.01 rad); rows at or above a gate come back as +inf without a
    backward pass, the rest as without it, and dq is unchanged (the test networks' rows lie
    near 0.3 m, so each state's gate is set between its rows)."""
    gated = Controller.from_bundle(bundle, deadline_s=10.0)
    full = Controller.from_bundle(bundle, self_gate=None, deadline_s=10.0)
    d = gated.self_gate
    assert d is not None and 0.25 < d < 0.3
    np.testing.assert_allclose(d * np.log(d / 0.1), 28.0 * 0.01, rtol=1e-9)
    rng = np.random.default_rng(11)
    for _ in range(20):
        q, tp, tr, pts = _state(robot, rng)
        full.reset()
        dq_full, info_full = full.step(q, pts, (tp, tr))
        rows = info_full.d[8:]
        gated.self_gate = float(np.median(rows))
        far = rows >= gated.self_gate
        assert far.any() and not far.all()
        gated.reset()
        dq, info = gated.step(q, pts, (tp, tr))
        assert np.all(np.isinf(info.d[8:][far]))
        np.testing.assert_array_equal(info.d[8:][~far], rows[~far])
        np.testing.assert_allclose(dq, dq_full, rtol=0, atol=1e-9)
    for bad in (-1.0, "never"):
        with pytest.raises(ValueError, match="self_gate"):
            Controller.from_bundle(bundle, self_gate=bad)
    # The bound behind the gate: |grad d|_1 <= the joints' lever arms (distance of a capsule's
    # surface from the axis) summed, under 3.7 m per arm, well below SELF_GATE_GRAD_BOUND / 2.
    from gms_jax.realtime.controller import SELF_GATE_GRAD_BOUND
    from gms_jax.realtime.kinematics import cross

    radius = np.tile(gated.cap_r_flat.reshape(2, 12), 2)  # (2, 24): a of all, then b
    lever_sums = []
    for _ in range(500):
        S = gated.chain.frames(rng.uniform(gated.chain.q_min, gated.chain.q_max))
        kp = np.concatenate(gated._capsules(S), axis=1)  # (2, 24, 3)
        z, anchor = S[:, 1:8, :3, 2], S[:, 1:8, :3, 3]
        lever = np.linalg.norm(cross(z[:, :, None], kp[:, None] - anchor[:, :, None]), axis=-1)
        lever = (lever + radius[:, None]) * gated.features.moved_by  # (2, 7, 24)
        lever_sums.append(lever.max(-1).sum(-1))
    assert np.max(lever_sums) < 3.7 < SELF_GATE_GRAD_BOUND / 4


def test_self_pairs_keep_every_pair_that_can_give_a_row(pairwise_bundle, robot):
    """The numpy capsule-pair distances equal the JAX oracle's (float64), and for any outputs
    within the bundle's self margin of the exact distances the 4 smallest below the self gate
    are among the pairs the controller evaluates."""
    from gms_jax.geometry.oracle import self_distance_matrix
    from gms_jax.realtime.geometry import capsule_pair_distances

    rt = Controller.from_bundle(pairwise_bundle, deadline_s=10.0)
    assert read_bundle(pairwise_bundle).controller["self_margin"] == rt.self_margin == 0.02
    assert Controller.from_bundle(pairwise_bundle, self_margin=None).self_margin is None
    with pytest.raises(ValueError, match="self_margin"):
        Controller.from_bundle(pairwise_bundle, self_margin=-0.01)
    with pytest.raises(ValueError, match="self_margin"):
        ExportConfig(self_margin="always")
    pair_distances = jax.jit(lambda q: self_distance_matrix(robot, q))
    rng = np.random.default_rng(12)
    kept_counts = []
    for i in range(40):
        q = _state(robot, rng)[0] if i % 2 else rng.uniform(rt.chain.q_min, rt.chain.q_max)
        a, b = rt._capsules(rt.chain.frames(q))
        exact = np.asarray(pair_distances(jnp.asarray(q)))
        np.testing.assert_allclose(capsule_pair_distances(a, b, rt.cap_radius), exact,
                                   rtol=0, atol=1e-12)  # fmt: skip
        kept = rt._self_pairs(a, b)
        for _ in range(50):
            out = (exact + rng.uniform(-rt.self_margin, rt.self_margin, exact.shape)).ravel()
            rows = np.argsort(out, kind="stable")[:4]
            assert np.isin(rows[out[rows] < rt.self_gate], kept).all()
        kept_counts.append(kept.size)
    assert min(kept_counts) < 10 and max(kept_counts) > 4, kept_counts


def test_self_evaluated_pairs_give_the_rows_of_every_pair(pairwise_bundle, robot):
    """With every output within the self margin of its exact pair distance (a stand-in for
    the network, as far off as the margin allows, or a quarter of that as the bundle's
    network), the pairs `_self_evaluated` stops at hold the same rows (the 4 smallest outputs
    below the self gate) as all 144 pairs; the nearer the outputs, the fewer pairs."""
    from gms_jax.realtime.geometry import capsule_pair_distances

    rt = Controller.from_bundle(pairwise_bundle, deadline_s=10.0)
    m, gate, rng = rt.self_margin, rt.self_gate, np.random.default_rng(13)

    class StandIn:  # outputs: exact distances + noise within the margin
        out = np.zeros(C.N_CAPSULES**2, np.float32)

        def forward(self, q, x, pairs):
            return self.out[pairs][None], None

    rt.self_net = StandIn()

    def rows(pairs, out):  # the 4 smallest outputs below the gate (ties: the lower pair)
        j = pairs[np.lexsort((pairs, out[pairs]))][:4]
        return j[out[j] < gate]

    evaluated = {1.0: 0, 0.25: 0}
    candidates = 0
    for i in range(120):
        q = C.Q_HOME + rng.normal(0.0, 0.2, 14)  # the first joints turned to the other arm
        q[0], q[7] = q[0] - 1.2, q[7] + 1.2  # (capsules within a few cm: many candidates)
        q = np.clip(q, rt.chain.q_min, rt.chain.q_max) if i % 4 < 2 else _state(robot, rng)[0]
        a, b = rt._capsules(rt.chain.frames(q))
        off = 1.0 if i % 2 else 0.25
        out = capsule_pair_distances(a, b, rt.cap_radius).ravel()
        out = (out + rng.uniform(-off * m, off * m, out.shape)).astype(np.float32)
        rt.self_net.out = out
        pairs = rt._self_evaluated(q, np.zeros(1), a, b)
        np.testing.assert_array_equal(rows(pairs, out), rows(np.arange(out.size), out))
        assert np.isin(pairs, rt._self_pairs(a, b)).all() and np.all(np.diff(pairs) > 0)
        evaluated[off] += pairs.size
        candidates += rt._self_pairs(a, b).size if off == 0.25 else 0
    assert evaluated[0.25] < 0.8 * candidates, (evaluated, candidates)


def test_capsule_pair_distances_on_degenerate_segments():
    """Parallel, collinear, crossing and zero-length segments: the numpy pair distances equal
    the JAX primitive's (float64) minus the radii."""
    from gms_jax.geometry.primitives import segment_segment_distance
    from gms_jax.realtime.geometry import capsule_pair_distances

    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(2, 12, 3)), rng.normal(size=(2, 12, 3))
    b[0, 0] = a[0, 0]  # a point
    b[1, 1] = a[1, 1] + 1e-30  # a point up to rounding
    b[1, 2] = a[1, 2] + 2.0 * (b[0, 2] - a[0, 2])  # parallel to left 2
    a[1, 3] = a[0, 3] + 0.3 * (b[0, 3] - a[0, 3])  # collinear, overlapping left 3
    b[1, 3] = a[0, 3] + 1.7 * (b[0, 3] - a[0, 3])
    a[1, 4], b[1, 4] = a[0, 4] - 0.1, a[0, 4] + 0.1  # crossing left 4 at its start
    radius = rng.uniform(0.0, 0.1, (2, 12))
    exact = jax.vmap(jax.vmap(segment_segment_distance, (None, None, 0, 0)), (0, 0, None, None))(
        *map(jnp.asarray, (a[0], b[0], a[1], b[1]))
    )
    expected = np.asarray(exact) - radius[0][:, None] - radius[1][None, :]
    np.testing.assert_allclose(capsule_pair_distances(a, b, radius), expected, rtol=0,
                               atol=1e-12)  # fmt: skip


@BUNDLES
def test_parity_with_the_jax_controller(request, kind, robot):
    """1,000 random states, 4 env rows per arm and 4 arm-arm rows of a pair-head self network:
    the numpy step's dq equals the JAX controller's (float64) to 1e-5 rad (the median state to
    ~1e-16; rows free, binding and infeasible); with float32 network arithmetic to 1e-5 rad in
    >= 98 % of them (a state near a discontinuity, e.g. two links tied for a row, may take the
    other branch). Both input features: the paper's (sin/cos) and `kinematic` (the numpy
    chain rule through the forward kinematics against JAX's autodiff)."""
    bundle, checkpoints = _bundle_and_checkpoints(request, kind)
    model = LearnedDistance.from_checkpoints(robot, *checkpoints)
    c = read_bundle(bundle).controller
    ctrl = JaxController(robot=robot, distance=model, barrier="log", env_rows=c["env_rows"],
                         self_rows=c["self_rows"])  # fmt: skip
    assert (c["env_rows"], c["self_rows"]) == (4, 4)
    params = QPParams.create()

    def jstep(q, pts, tp, tr):
        mask = remove_robot_points(
            robot, q, pts, vicinity_mask(robot, q, pts, jnp.ones(N_POINTS, bool))
        )
        q_de = ik_dls(robot, q, tp, tr, iters=5).q
        obs = Observation(q=q, q_de=q_de, target_pos=tp, target_rot=tr, points=pts, mask=mask)
        dq, (_, info) = ctrl.step(params, ctrl.init(), obs)
        return dq, info.status

    rng = np.random.default_rng(7)
    states = [np.stack(x) for x in zip(*(_state(robot, rng) for _ in range(1000)), strict=True)]
    q, tp, tr, pts = states
    dq_jax, status_jax = (np.asarray(x) for x in jax.jit(jax.vmap(jstep))(q, pts, tp, tr))
    # A generous deadline: a loaded CI machine must not turn a slow step into a hold here.
    exact = {"candidates": None, "env_gate": None, "self_gate": None, "filter_dtype": "float64",
             "deadline_s": 10.0}  # fmt: skip
    rt64 = Controller.from_bundle(bundle, net_dtype="float64", **exact)
    rt32 = Controller.from_bundle(bundle, net_dtype="float32", **exact)
    numpy64 = Controller.from_bundle(bundle, net_dtype="float64", kernels="numpy", **exact)
    err64, err32, agree, kernels = [], [], [], []
    for i, (q, tp, tr, pts) in enumerate(zip(*states, strict=True)):
        for rt in (rt64, rt32, numpy64):
            rt.reset()
        dq, info = rt64.step(q, pts, (tp, tr))
        err64.append(np.abs(dq_jax[i] - dq).max())
        kernels.append(np.abs(numpy64.step(q, pts, (tp, tr))[0] - dq).max())
        err32.append(np.abs(dq_jax[i] - rt32.step(q, pts, (tp, tr))[0]).max())
        agree.append(info.status == status_jax[i])
    assert max(err64) <= 1e-5 and np.median(err64) <= 1e-12, (max(err64), np.median(err64))
    # the C kernels (where built) and the numpy stages: the same step to rounding
    assert np.median(kernels) <= 1e-14 and np.mean(np.asarray(kernels) <= 1e-9) >= 0.99
    assert np.mean(np.asarray(err32) <= 1e-5) >= 0.98, sorted(err32)[-10:]
    assert np.mean(agree) >= 0.98, np.mean(agree)


def test_env_rows_match_the_jax_model(kin_bundle, kin_checkpoints, robot):
    """The numpy env rows (distance and joint gradient of every link, 9 rows per arm) equal
    `LearnedDistance.env_rows` in float64, here for a network with capsule heads: a link's row
    is the minimum of its capsules' heads and its gradient that of the nearer head."""
    b = read_bundle(kin_bundle)
    rows9 = b.controller | {"env_rows": 9}
    b = dataclasses.replace(b, manifest={**b.manifest, "controller": rows9})
    model = LearnedDistance.from_checkpoints(robot, *kin_checkpoints)
    rt = Controller(b, net_dtype="float64", candidates=None, env_gate=None, self_gate=None,
                    filter_dtype="float64")  # fmt: skip
    assert rt.env_net.link_heads == C.LINK_CAPSULES
    rows = jax.jit(lambda q, p, m: model.env_rows(q, p, m, 9))
    rng = np.random.default_rng(5)
    for _ in range(5):
        q, _, _, pts = _state(robot, rng)
        S = rt.chain.frames(q)
        kept, d_caps = rt._filter(S, pts)
        d, g = rt._distances(q, kept, rt._link_points(d_caps), S)
        padded = np.zeros((N_POINTS, 3))
        padded[: len(kept)] = kept
        d_j, g_j = rows(jnp.asarray(q), jnp.asarray(padded), jnp.arange(N_POINTS) < len(kept))
        np.testing.assert_allclose(d[:18], np.asarray(d_j).reshape(-1), rtol=0, atol=1e-9)
        np.testing.assert_allclose(g[:18], np.asarray(g_j).reshape(18, 14), rtol=0, atol=1e-8)


def test_realtime_imports_no_jax(bundle, robot):
    q, tp, tr, pts = _state(robot, np.random.default_rng(1))
    np.savez(bundle.parent / "state.npz", q=q, tp=tp, tr=tr, pts=pts)
    code = f"""
import sys, numpy as np
from gms_jax.realtime import Controller, configure_process
configure_process(core=None)
s = np.load({str(bundle.parent / "state.npz")!r})
rt = Controller.from_bundle({str(bundle)!r}, deadline_s=10.0)
dq, info = rt.step(s['q'], s['pts'], (s['tp'], s['tr']))
assert not info.hold, info
bad = [m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'flax', 'optax')]
assert not bad, bad
print('ok')
"""
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parent.parent,
    )
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr


def test_fast_step_equals_the_stage_by_stage_step(pairwise_bundle, robot):
    """Where every stage has its C kernel (`Controller._plan`), the step runs in its kernel:
    the same numbers as the stage-by-stage step, bit for bit, over a warm-started sequence of
    states near and far from the cloud (rows free and binding), with a non-finite point, a
    hold and an empty cloud between; the infos keep their step's numbers after the steps after
    (the kernel's buffers are the next step's: each info reads its own copy), and print and
    pickle whole; the SQP mode, SLSQP and the numpy stages keep the stage-by-stage step."""
    from gms_jax.realtime import native

    if not all(native.available().values()):
        pytest.skip("the C kernels are not built")
    # thresholds above the fixture's (untrained) networks' smallest outputs, so rows bind
    barrier = {"lambda_env": 0.25, "mu_self": 0.25, "activation_env": 0.5, "activation_self": 0.5}
    options = {"net_dtype": "float32", "deadline_s": 10.0, "params": barrier}
    fast, slow = (Controller.from_bundle(pairwise_bundle, **options) for _ in range(2))
    slow.__dict__["_plan"] = None  # (a cached property)
    assert fast._plan is not None
    rng = np.random.default_rng(21)
    near = binding = 0
    fields = ("status", "iterations", "n_points", "n_kept", "kkt_residual", "max_violation",
              "d", "active", "rows", "q_de", "slack", "message")  # fmt: skip
    steps = []
    for i in range(60):
        q, tp, tr, pts = _state(robot, rng)
        if i % 3 == 0:
            pts = pts + 5.0  # far from both arms: no env row
        elif i % 3 == 1:  # a cluster 6 cm from the left TCP, the target beyond it: binds
            u = rng.normal(size=3)
            u /= np.linalg.norm(u)
            tcp = np.asarray(_TCP["f"](jnp.asarray(q))[0])[0]
            pts = tcp + 0.06 * u + rng.normal(0, 0.005, (N_POINTS, 3))
            tp = tp.copy()
            tp[0] = tcp + 0.15 * u
        if i == 30:
            pts[0] = np.nan  # dropped by the filter
        if i == 40:
            q = q * np.nan  # a hold: both forget their warm starts alike
        if i == 50:
            pts = pts[:0]  # an empty cloud
        (dq, info), (dq_ref, ref) = fast.step(q, pts, (tp, tr)), slow.step(q, pts, (tp, tr))
        np.testing.assert_array_equal(dq, dq_ref)
        if i % 2:  # (the others' fields read only after the last step)
            for name in fields:
                np.testing.assert_equal(getattr(info, name), getattr(ref, name), err_msg=name)
        assert info.stages_s.keys() == ref.stages_s.keys()
        near += ref.n_kept > 0
        binding += ref.slack is not None and bool(np.any(ref.slack <= 1e-7))
        steps.append((dq, info, dq_ref, ref))
    assert near >= 20 and binding >= 3, (near, binding)
    for dq, info, dq_ref, ref in steps:
        np.testing.assert_array_equal(dq, dq_ref)
        copy = pickle.loads(pickle.dumps(info))
        for name in fields:
            np.testing.assert_equal(getattr(info, name), getattr(ref, name), err_msg=name)
            np.testing.assert_equal(getattr(copy, name), getattr(ref, name), err_msg=name)
        assert repr(info).startswith(f"StepInfo(status={ref.status},")
        assert f"n_kept={ref.n_kept}," in repr(info) and "stages_s={" in repr(info)
    # A cloud beyond the kernel's buffers (they grow); inputs the kernel takes only converted
    # (lists, float32, Fortran order); invalid inputs: the same holds, naming the same check
    # (the kernel checks, `_validate` names).
    q, tp, tr, pts = _state(robot, rng)
    big = np.concatenate([pts + rng.normal(0, 0.05, pts.shape) for _ in range(3)])
    big = np.resize(big, (fast._plan.capacity + 7, 3))
    T = np.tile(np.eye(4), (2, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = tr, tp
    T_nan = T.copy()
    T_nan[1, 3, 0] = np.nan  # the last row too
    T_far = T.copy()
    T_far[0, 0, 3] = 1.79e308  # finite, but the task term is not: the non-finite hold
    T_huge = T_far.copy()
    T_huge[1, 0, 3] = 1.79e308  # finite entries whose sum overflows: the same hold
    old = time.monotonic() - 1.0
    cases = [((q, big, T), None), ((q, pts, T), None), ((list(q), pts.astype(np.float32),
              [T[0], T[1]]), None), ((q, np.asfortranarray(pts), (tp, tr)), None),
             ((q * np.nan, pts, T), None),
             ((q[:7], pts, T), None), ((q.reshape(2, 7), pts, T), None),
             ((q, pts[:, :2], T), None), ((q, pts.reshape(-1), T), None),
             ((q, pts, (tp * np.nan, tr)), None), ((q, pts, (tp, tr[:1])), None),
             ((q, pts, T_nan), None), ((q, pts, T[:, :3]), None), ((q, "x", T), None),
             ((q, pts, T), old), ((q * np.nan, pts, T), old), ((q, pts, T_far), None),
             ((q, pts, T_huge), None)]  # fmt: skip
    for rt in (fast, slow):
        rt.max_age_s = 0.1
    for i, (args, stamp) in enumerate(cases):
        (dq, info), (dq_ref, ref) = fast.step(*args, stamp=stamp), slow.step(*args, stamp=stamp)
        np.testing.assert_array_equal(dq, dq_ref)
        assert info.status == ref.status and info.message[:14] == ref.message[:14], (info, ref)
        assert info.hold == (i >= 4), (i, info)
        np.testing.assert_equal(info.d, ref.d)
    assert fast._plan.capacity > big.shape[0] - 7
    for other in ({"qp_solver": "slsqp"}, {"kernels": "numpy"}, {"net_dtype": "float64"}):
        assert Controller.from_bundle(pairwise_bundle, **options | other)._plan is None
    # The env network on every kept point (its scratch in the plan grows past its first 64
    # points), and a plan without the env network (the numpy env rows between its two calls).
    wide = {**options, "candidates": None}
    for plan_env in (True, False):
        fast, slow = (Controller.from_bundle(pairwise_bundle, **wide) for _ in range(2))
        slow.__dict__["_plan"] = None
        if not plan_env:
            fast.__dict__["_env_kernel"] = slow.__dict__["_env_kernel"] = None
        most = 0
        for i in range(6):
            q, tp, tr, pts = _state(robot, rng)
            tcp = np.asarray(_TCP["f"](jnp.asarray(q))[0])[0]
            pts = np.concatenate([pts, tcp + rng.normal(0, 0.08, (40 * i, 3))])
            (dq, info), (dq_ref, ref) = fast.step(q, pts, (tp, tr)), slow.step(q, pts, (tp, tr))
            np.testing.assert_array_equal(dq, dq_ref)
            np.testing.assert_equal(info.d, ref.d)
            most = max(most, int(fast._plan.stats[2] + fast._plan.stats[3]))
        assert most > 64, most


@pytest.mark.skipif(not os.environ.get("CI"), reason="on CI, where the install builds them")
def test_the_c_kernels_are_built():
    """`pip install` builds every kernel of gms_jax/realtime/native (setup.py): on CI a kernel
    that failed to build must fail here, not leave its stage on the numpy path unnoticed."""
    from gms_jax.realtime import native

    assert all(native.available().values()), native.available()


_FAULTS = """
import sys, numpy as np
from gms_jax.realtime.process import configure_process, minor_faults
if sys.argv[1] == "keep":
    setup = configure_process(core=None, keep_memory=True)
    assert setup.keep_memory and setup.core is None, setup
def step():  # 12 MiB of temporaries at once, as the filter has at 10,000 points
    xs = [np.ones(1 << 18) for _ in range(6)]
    return sum(x.sum() for x in xs)
for _ in range(3):
    step()
start = minor_faults()
for _ in range(50):
    step()
print((minor_faults() - start) / 50)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_keep_memory_stops_the_page_faults_of_repeated_temporaries():
    """By default glibc trims the heap top the six freed 2 MiB blocks leave (more than twice
    the largest block) and the next step faults their 3,072 pages in again; with
    `keep_memory` the heap keeps them (each in a fresh process: the setting is
    process-wide)."""
    faults = {}
    for mode in ("default", "keep"):
        out = subprocess.run([sys.executable, "-c", _FAULTS, mode], capture_output=True,
                             text=True, cwd=Path(__file__).resolve().parent.parent)  # fmt: skip
        assert out.returncode == 0, out.stderr
        faults[mode] = float(out.stdout.split()[-1])
    assert faults["default"] > 100, faults
    assert faults["keep"] < 1, faults


def test_configure_process_checks_the_core():
    from gms_jax.realtime.process import configure_process

    with pytest.raises(ValueError, match="core 100000 is not one"):
        configure_process(core=100000, keep_memory=False)
    with pytest.raises(ValueError, match="core must be"):
        configure_process(core="last", keep_memory=False)
    assert configure_process(core=None, keep_memory=False).to_dict() == {
        "core": None, "keep_memory": False, "lock_memory": False, "notes": []}  # fmt: skip


def test_latency_figure_draws_each_panel(tmp_path):
    """bench_realtime's figure: one panel per cloud size, a PNG."""
    from gms_jax.viz import latency_figure

    rng = np.random.default_rng(0)
    panels = {f"{n} points": {"ours": rng.lognormal(7.5, 0.3, 50), "exact": rng.lognormal(8, 1, 50)}
              for n in (500, 2000)}  # fmt: skip
    path = latency_figure(tmp_path / "lat.png", panels, 1000.0, "test")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="at least one panel"):
        latency_figure(tmp_path / "x.png", {}, 1000.0, "empty")


def test_bench_versus_rev_builds_the_revisions_kernels(pairwise_bundle, robot):
    """bench_realtime's `--versus-rev`: the controller of a git revision (HEAD here) with its
    C kernels built as its setup.py lists them, so that its step runs in its own kernel (not
    the numpy stages), to the tree's dq."""
    import importlib.util

    from gms_jax.realtime import native

    if not all(native.available().values()):
        pytest.skip("the C kernels are not built (no compiler)")
    path = Path(__file__).resolve().parent.parent / "experiments" / "bench_realtime.py"
    spec = importlib.util.spec_from_file_location("bench_realtime", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    options = {"net_dtype": "float32", "deadline_s": 10.0}
    old = bench.controller_at("HEAD").from_bundle(pairwise_bundle, **options)
    new = Controller.from_bundle(pairwise_bundle, **options)
    assert type(old).__module__ != type(new).__module__ and old._plan is not None
    assert type(old._plan.plan).__module__ != type(new._plan.plan).__module__
    q, tp, tr, pts = _state(robot, np.random.default_rng(5))
    (dq_old, info_old), (dq_new, _) = old.step(q, pts, (tp, tr)), new.step(q, pts, (tp, tr))
    assert not info_old.hold
    np.testing.assert_allclose(dq_old, dq_new, rtol=0, atol=1e-6)
