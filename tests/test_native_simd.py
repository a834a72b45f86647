"""The C kernels' SIMD paths against each other (native/common.h: GMS_NATIVE_ISA caps them):
the AVX-512 loops compute what the AVX2 loops do, bit for bit, and the portable loops the same
to float32 rounding. Each path runs in its own process (the cap is read once per module) on
the same inputs: the layer products at widths that take every block (64, 48, 32, 16 and 8
columns), their backward pass (with a last 8 columns and an odd input count), the silu, the
filter (the box pass's 8 points a vector and its remainder; clouds not a multiple of 8), the
env candidates (with ties) and whole control steps, near and far from the cloud."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gms_jax.realtime import Controller, native

pytestmark = pytest.mark.skipif(
    not all(native.available().values()), reason="the C kernels are not built"
)

ROOT = Path(__file__).resolve().parent.parent

# Run in a process of its own: the inputs (npz at argv[1]) through the kernels, the outputs
# to argv[2].
_RUN = """
import sys, numpy as np
from gms_jax.realtime import Controller, configure_process, native
configure_process(core=None)
x = dict(np.load(sys.argv[1]))
out = {}
for k in sorted(x):
    if k.startswith("dense_x_"):
        tag = k[len("dense_x_"):]
        W = x["dense_W_" + tag]
        o = np.empty((x[k].shape[0], W.shape[1]), np.float32)
        native.envnet.dense(x[k], W, o)
        out["dense_" + tag] = o
        g = np.ascontiguousarray(o)
        b = np.empty((g.shape[0], W.shape[0]), np.float32)
        native.envnet.dense_t(g, W, b)
        out["dense_t_" + tag] = b
pre = x["silu_pre"].copy()
s, h = np.empty_like(pre), np.empty_like(pre)
native.envnet.silu(pre, x["silu_bias"], s, h)
out["silu_s"], out["silu_h"] = s, h
# thresholds above the (untrained) networks' smallest outputs, so that rows bind
barrier = {"lambda_env": 0.25, "mu_self": 0.25, "activation_env": 0.5, "activation_self": 0.5}
rt = Controller.from_bundle(sys.argv[3], net_dtype="float32", deadline_s=10.0, params=barrier)
for i in range(int(x["n_steps"])):
    rt.reset()  # (no warm start from the previous, unrelated state)
    dq, info = rt.step(x[f"q_{i}"], x[f"pts_{i}"], (x[f"tp_{i}"], x[f"tr_{i}"]))
    out[f"dq_{i}"], out[f"d_{i}"] = dq, np.asarray(info.d, float)
    out[f"A_{i}"], out[f"b_{i}"] = (np.asarray(v, float) for v in info.rows[:2])  # the rows
    S = rt._frames(x[f"q_{i}"])
    seg_a, seg_b = rt.chain.vicinity_segments(S, rt.chain.tcp_pose(S))
    a, b = rt._capsules(S)
    pts = x[f"pts_{i}"]
    for f32 in (True, False):
        kept, d = np.empty(len(pts), np.int64), np.empty((len(pts), 24))
        k = native.filter.filter_points(pts, seg_a.reshape(-1, 3), seg_b.reshape(-1, 3),
                                        a.reshape(-1, 3), b.reshape(-1, 3), rt.cap_r_flat,
                                        rt.r_cap, rt.margin, kept, d, f32)
        out[f"kept_{i}_{f32}"], out[f"dcaps_{i}_{f32}"] = kept[:k], d[:k]
    for c in (0, 1, 8):  # the env candidates of the kept points, and of rounded distances (ties)
        for tag, dc in (("", d[:k]), ("r", np.round(d[:k], 2))):
            links, left, right = np.empty(18, bool), np.empty(k, np.int64), np.empty(k, np.int64)
            n = native.filter.link_points(np.ascontiguousarray(dc), rt.link_first,
                                          rt.link_second, 0.2, c, links, left, right)
            out[f"links_{i}_{c}{tag}"] = links
            out[f"left_{i}_{c}{tag}"], out[f"right_{i}_{c}{tag}"] = left[: n[0]], right[: n[1]]
out["simd"] = np.array(native.simd())
np.savez(sys.argv[2], **out)
"""


@pytest.fixture(scope="module")
def paths(pairwise_bundle, robot, tmp_path_factory):
    """The outputs of each path: {isa: {name: array}} for isa in default, avx2, portable."""
    tmp = tmp_path_factory.mktemp("simd")
    rng = np.random.default_rng(5)
    x = {}
    for rows, n_in, n in [(4, 27, 8), (8, 9, 24), (12, 33, 40), (4, 16, 56), (8, 64, 72),
                          (4, 32, 112), (12, 256, 256)]:  # fmt: skip
        tag = f"{rows}_{n_in}_{n}"
        x["dense_x_" + tag] = rng.normal(0, 1, (rows, n_in)).astype(np.float32)
        x["dense_W_" + tag] = rng.normal(0, 0.3, (n_in, n)).astype(np.float32)
    x["silu_pre"] = rng.normal(0, 30, (8, 40)).astype(np.float32)
    x["silu_bias"] = rng.normal(0, 1, 40).astype(np.float32)
    rt = Controller.from_bundle(pairwise_bundle, net_dtype="float32", deadline_s=10.0)
    lo, hi = np.asarray(robot.q_min), np.asarray(robot.q_max)
    from gms_jax import constants as C

    steps = 12
    for i in range(steps):
        q = np.clip(C.Q_HOME + rng.normal(0, 0.3, 14), lo, hi)
        a, b = rt._capsules(rt._frames(q))
        a, b = a.reshape(-1, 3), b.reshape(-1, 3)
        n = 61 + 97 * i  # (not multiples of 8 or 4)
        c = rng.integers(0, 24, n)
        pts = a[c] + rng.uniform(0, 1, (n, 1)) * (b[c] - a[c]) + rng.normal(0, 0.1, (n, 3))
        T = rt.chain.tcp_pose(rt._frames(q + rng.normal(0, 0.002, 14)))  # (dq inside its box)
        if i % 3 == 0:
            pts = pts + 3.0  # far: no row
        x[f"q_{i}"], x[f"pts_{i}"] = q, pts
        x[f"tp_{i}"], x[f"tr_{i}"] = T[:, :3, 3].copy(), T[:, :3, :3].copy()
    x["n_steps"] = np.array(steps)
    np.savez(tmp / "in.npz", **x)
    out = {}
    for isa in ("default", "avx2", "portable"):
        env = {k: v for k, v in os.environ.items() if k != "GMS_NATIVE_ISA"}
        if isa != "default":
            env["GMS_NATIVE_ISA"] = isa
        run = subprocess.run([sys.executable, "-c", _RUN, str(tmp / "in.npz"),
                              str(tmp / f"{isa}.npz"), str(pairwise_bundle)],
                             capture_output=True, text=True, cwd=ROOT, env=env)  # fmt: skip
        assert run.returncode == 0, run.stderr
        out[isa] = dict(np.load(tmp / f"{isa}.npz"))
    return out


def test_avx512_equals_avx2_bit_for_bit(paths):
    """Every output of the default path (AVX-512 where the CPU has it) equals the AVX2 path's,
    bit for bit (where the CPU has neither, both are the portable path: trivially)."""
    default, avx2 = paths["default"], paths["avx2"]
    assert str(default["simd"]) in ("avx512", "avx2", "portable")
    assert str(avx2["simd"]) == ("portable" if str(default["simd"]) == "portable" else "avx2")
    assert default.keys() == avx2.keys()
    for name in default.keys() - {"simd"}:
        np.testing.assert_array_equal(default[name], avx2[name], err_msg=name)


def test_portable_path_agrees(paths):
    """The portable loops (no FMA contraction; other sums' order) give the same kept points
    and capsule distances, and the networks' numbers to float32 rounding."""
    default, portable = paths["default"], paths["portable"]
    assert str(portable["simd"]) == "portable"
    for name in default:
        if name == "simd":
            continue
        if name.startswith(("kept_", "dcaps_", "links_", "left_", "right_")):
            np.testing.assert_array_equal(default[name], portable[name], err_msg=name)
        elif name.startswith(("dense", "silu")):
            scale = np.abs(default[name]).max() + 1e-6
            np.testing.assert_allclose(default[name] / scale, portable[name] / scale,
                                       rtol=0, atol=2e-6, err_msg=name)  # fmt: skip
        else:  # dq, d, the rows' A (the networks' gradients) and b
            finite = np.isfinite(default[name])
            np.testing.assert_array_equal(finite, np.isfinite(portable[name]), err_msg=name)
            np.testing.assert_allclose(default[name][finite], portable[name][finite], rtol=0,
                                       atol=1e-5, err_msg=name)  # fmt: skip
    rows = sum(np.isfinite(default[f"d_{i}"]).sum() for i in range(12))
    assert rows > 12, rows  # some steps had rows
    moved = [np.abs(default[f"A_{i}"] - portable[f"A_{i}"]).max() for i in range(12)]
    assert max(moved) > 0.0, moved  # (the paths differ: the cap took effect)
