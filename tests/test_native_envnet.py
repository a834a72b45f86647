"""The C kernel of the env rows around the env network's products (native/envnet.c) against
the numpy env part of `Controller._distances` for a kinematic float32 env network."""

import numpy as np
import pytest

from gms_jax import constants as C
from gms_jax.realtime import Controller, native

pytestmark = pytest.mark.skipif(native.envnet is None, reason="the envnet kernel is not built")


def _cloud(rt, q, rng, n=300):
    """Points around both arms' capsules (within ~0.25 m, some on them) and far away."""
    a, b = rt._capsules(rt._frames(q))
    a, b = a.reshape(-1, 3), b.reshape(-1, 3)
    c = rng.integers(0, a.shape[0], n)
    around = a[c] + rng.uniform(0, 1, (n, 1)) * (b[c] - a[c]) + rng.normal(0, 0.12, (n, 3))
    far = rng.uniform(-2, 2, (n // 4, 3)) + np.array([0.0, 0.0, 3.0])
    return np.concatenate([around, far])


@pytest.mark.parametrize("candidates", [8, None])
def test_env_rows_match_numpy(pairwise_bundle, robot, candidates):
    """60 states, both arms with points near (rows free and gated out): the kernel's env rows
    (distances and joint gradients, both arms' columns) equal the numpy code's to float32
    rounding, on the same kept points and selection."""
    opts = {"net_dtype": "float32", "deadline_s": 10.0, "candidates": candidates}
    ours = Controller.from_bundle(pairwise_bundle, **opts)
    ref = Controller.from_bundle(pairwise_bundle, kernels="numpy", **opts)
    assert ours._env_kernel is not None and ref._env_kernel is None
    rng = np.random.default_rng(11)
    lo, hi = np.asarray(robot.q_min), np.asarray(robot.q_max)
    k2, rows = 2 * ours.env_rows, 0
    for i in range(60):
        q = np.clip(C.Q_HOME + rng.normal(0, 0.4, 14), lo, hi) if i % 2 else rng.uniform(lo, hi)
        S = ref._frames(q)
        kept, d_caps = ref._filter(S, _cloud(ref, q, rng))
        selection = ref._link_points(d_caps)
        d, grad = ours._distances(q, kept, selection, S)
        d_ref, grad_ref = ref._distances(q, kept, selection, S)
        finite = np.isfinite(d_ref[:k2])
        np.testing.assert_array_equal(np.isfinite(d[:k2]), finite)
        np.testing.assert_allclose(d[:k2][finite], d_ref[:k2][finite], rtol=1e-5, atol=1e-6)
        scale = np.abs(grad_ref[:k2]).max(axis=1, keepdims=True) + 1e-9
        np.testing.assert_allclose(grad[:k2] / scale, grad_ref[:k2] / scale, atol=1e-4)
        np.testing.assert_array_equal(grad[:k2][~finite], 0.0)
        rows += finite.sum()
    assert rows >= 60 * 4, rows  # most states give rows on both arms


def test_silu_matches_the_float64_sigmoid():
    """The kernel's silu (its own vectorised exp) against float64, with e^-x capped at e^80
    as `mlp._sigmoid`: ~1 float32 ulp; NaN stays NaN; the bias is added in place."""
    x = np.concatenate(
        [
            np.linspace(-120, 120, 20001),
            [0.0, -0.0, 1e-30, -1e-30, 87.0, -80.0, -88.0, 200.0, -200.0],
        ]
    )
    x = np.tile(x.astype(np.float32), (2, 1))
    bias = np.full(x.shape[1], 0.5, np.float32)
    pre, s, h = x.copy(), np.empty_like(x), np.empty_like(x)
    native.envnet.silu(pre, bias, s, h)
    np.testing.assert_array_equal(pre, x + bias)
    x64 = pre.astype(np.float64)
    exact = 1.0 / (1.0 + np.exp(np.minimum(-x64, 80.0)))
    np.testing.assert_allclose(s, exact, rtol=3e-7)
    np.testing.assert_allclose(h, x64 * exact, rtol=4e-7, atol=1e-40)
    nan = np.full((1, 4), np.nan, np.float32)
    s4, h4 = np.empty_like(nan), np.empty_like(nan)
    native.envnet.silu(nan, np.zeros(4, np.float32), s4, h4)
    assert np.isnan(s4).all() and np.isnan(h4).all()


SHAPES = [(4, 48, 256), (24, 256, 256), (72, 256, 256), (8, 256, 12), (8, 20, 16), (4, 16, 32)]


@pytest.mark.parametrize(("rows", "n_in", "n"), SHAPES)
def test_dense_matches_float64(rows, n_in, n):
    """The kernel's layer products (AVX2 + FMA blocks of 4 rows by 24, 16 or 8 columns where n
    is a multiple of 8)
    against float64: within float32 rounding of the sum of |products|, forward (x @ W) and
    backward (g @ W^T); each row's numbers the same whichever rows are beside it (and with
    the next layer's weights fetched meanwhile)."""
    rng = np.random.default_rng(rows + n_in + n)
    x = rng.standard_normal((rows, n_in)).astype(np.float32)
    W = rng.standard_normal((n_in, n)).astype(np.float32)
    g = rng.standard_normal((rows, n)).astype(np.float32)
    out, back = np.full((rows, n), np.nan, np.float32), np.full((rows, n_in), np.nan, np.float32)
    native.envnet.dense(x, W, out)
    native.envnet.dense_t(g, W, back)
    x64, W64, g64 = (a.astype(np.float64) for a in (x, W, g))
    bound = 4 * n_in * np.finfo(np.float32).eps * (np.abs(x64) @ np.abs(W64))
    assert np.all(np.abs(out - x64 @ W64) <= bound)
    bound = 4 * n * np.finfo(np.float32).eps * (np.abs(g64) @ np.abs(W64).T)
    assert np.all(np.abs(back - g64 @ W64.T) <= bound)
    shuffled = rng.permutation(rows)
    again = np.empty_like(out)
    native.envnet.dense(np.ascontiguousarray(x[shuffled]), W, again, W)  # (W fetched meanwhile)
    np.testing.assert_array_equal(again, out[shuffled])


def test_bad_arguments_raise():
    x, W = np.zeros((6, 8), np.float32), np.zeros((8, 16), np.float32)
    with pytest.raises(ValueError, match="multiple of 4"):
        native.envnet.dense(x, W, np.empty((6, 16), np.float32))
    with pytest.raises(ValueError, match="do not chain"):
        native.envnet.dense(x[:4], W, np.empty((4, 8), np.float32))
    with pytest.raises(ValueError, match="do not chain"):
        native.envnet.dense_t(np.zeros((4, 8), np.float32), W, np.empty((4, 8), np.float32))
    pre = np.zeros((3, 8), np.float32)
    with pytest.raises(ValueError, match="pre must be"):
        native.envnet.silu(pre, np.zeros(5, np.float32), np.empty_like(pre), np.empty_like(pre))
    with pytest.raises(ValueError, match="expected dtype"):
        native.envnet.silu(pre.astype(np.float64), np.zeros(8, np.float32), pre, pre)


def test_rows_bad_arguments_raise(pairwise_bundle):
    """`rows` names what does not fit: the env tuple, k, the world points, grad_out."""
    rt = Controller.from_bundle(pairwise_bundle, net_dtype="float32", deadline_s=10.0)
    kernel, env = rt._env_kernel
    q, S = C.Q_HOME.copy(), rt._frames(C.Q_HOME)
    world, links = np.zeros((5, 3)), np.ones(18, np.uint8)
    d, grad = np.empty(8), np.zeros((12, 14))
    kernel.rows(env, q, S, world, 2, links, 4, d, grad)  # (fits)
    with pytest.raises(ValueError, match="env: expected"):
        kernel.rows(env[:5], q, S, world, 2, links, 4, d, grad)
    with pytest.raises(ValueError, match=r"2 \.\. 16 layers"):
        kernel.rows((*env[:5], env[5][:1], env[6][:1]), q, S, world, 2, links, 4, d, grad)
    with pytest.raises(ValueError, match="env kernels"):
        kernel.rows((*env[:5], env[5][::-1], env[6]), q, S, world, 2, links, 4, d, grad)
    with pytest.raises(ValueError, match="heads out of range"):
        kernel.rows((env[0] + 99, *env[1:]), q, S, world, 2, links, 4, d, grad)
    with pytest.raises(ValueError, match="k: expected"):
        kernel.rows(env, q, S, world, 2, links, 10, np.empty(20), grad)
    with pytest.raises(ValueError, match="world must be"):
        kernel.rows(env, q, S, world, 6, links, 4, d, grad)
    with pytest.raises(ValueError, match="grad_out must be"):
        kernel.rows(env, q, S, world, 2, links, 4, d, grad[:7])
