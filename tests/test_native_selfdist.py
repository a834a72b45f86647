"""The C kernel of the arm-arm rows (native/selfdist.c) against the numpy self part of
`Controller._distances` for a pairwise kinematic self network in float32."""

import dataclasses
import itertools

import numpy as np
import pytest

from gms_jax import constants as C
from gms_jax.realtime import Controller, native

pytestmark = pytest.mark.skipif(native.selfdist is None, reason="the selfdist kernel is not built")

PAIR_KEYPOINTS = np.asarray(C.PAIR_KEYPOINTS, np.int64)
RTOL_D = 1e-5  # float32 network: the kernel's sums in another order (and fused) than numpy's
ATOL_D = 1e-6  # [m], the same on outputs near 0
RTOL_G = 1e-4  # of the row's gradient norm: float32 backward pass, then float64 chain rule
ATOL_G = 1e-12  # [m / rad]: a flat (saturated) output's gradient, the chain rule's cancellation
TIE = 1e-6  # [m]: rows this close may come in either order (float32 rounding)


def _states(robot, n: int) -> np.ndarray:
    """(n, 14): half uniform in the joint limits, half near home with the first joints turned
    towards the other arm (capsules within a few cm, some overlapping)."""
    rng = np.random.default_rng(5)
    lo, hi = np.asarray(robot.q_min), np.asarray(robot.q_max)
    uniform = rng.uniform(lo, hi, (n - n // 2, 14))
    close = C.Q_HOME + rng.normal(0.0, 0.2, (n // 2, 14))
    close[:, 0] -= 1.2
    close[:, 7] += 1.2
    return np.concatenate([uniform, np.clip(close, lo, hi)])


def _net_args(net) -> tuple:
    """The network arguments of `self_rows` from a float32 pairwise NumpyMLP."""
    return (PAIR_KEYPOINTS, net.kernels[0], net._pair_bias, tuple(net.kernels[1:-1]),
            tuple(net.biases[1:-1]), np.ascontiguousarray(net.kernels[-1][:, 0]),
            float(net.biases[-1][0]))  # fmt: skip


def _geometry(rt: Controller, S: np.ndarray) -> tuple:
    a, b = rt._capsules(S)
    return a, b, S, rt.features.moved_by, rt.cap_radius


def _kernel(rt: Controller, S: np.ndarray):
    """(d (k,), grad (k, 14), pairs evaluated) from the kernel."""
    k = rt.self_rows
    d, grad = np.full(k, np.nan), np.full((k, 14), np.nan)
    margin = np.inf if rt.self_margin is None else rt.self_margin
    gate = np.inf if rt.self_gate is None else rt.self_gate
    m = native.selfdist.self_rows(*_geometry(rt, S), margin, gate, k,
                                  *_net_args(rt.self_net), d, grad)  # fmt: skip
    return d, grad, m


def _reference(rt: Controller, q: np.ndarray, S: np.ndarray):
    """The same from the numpy code (`Controller._distances`' self part)."""
    a, b = rt._capsules(S)
    x, cache = rt.features.self_(a, b)
    pairs = None if rt.self_margin is None else rt._self_evaluated(q, x, a, b)
    d, grad = rt.self_net.smallest(q, rt.self_rows, x,
                                   lambda g_x: rt.features.self_grad(S, cache, g_x),
                                   rt.self_gate, pairs)  # fmt: skip
    return d, grad, C.N_CAPSULES**2 if pairs is None else pairs.size


def _assert_rows_match(d, grad, d_ref, grad_ref):
    np.testing.assert_allclose(d, d_ref, rtol=RTOL_D, atol=ATOL_D)
    finite = np.isfinite(d_ref)
    np.testing.assert_array_equal(grad[~finite], 0.0)  # gated or missing rows
    for i in np.flatnonzero(finite):
        tied = np.flatnonzero(np.abs(d_ref - d_ref[i]) <= TIE)
        err = min(np.linalg.norm(grad[j] - grad_ref[i]) for j in tied)
        assert err <= RTOL_G * np.linalg.norm(grad_ref[i]) + ATOL_G, (i, grad[i], grad_ref[i])


def _compare(rt: Controller, qs: np.ndarray) -> dict:
    """Asserts the kernel's rows equal numpy's at every q; returns what the states covered."""
    seen = {"finite": 0, "gated": 0, "pairs": []}
    for q in qs:
        S = rt.chain.frames(q)
        d, grad, m = _kernel(rt, S)
        d_ref, grad_ref, m_ref = _reference(rt, q, S)
        assert m == m_ref
        _assert_rows_match(d, grad, d_ref, grad_ref)
        seen["finite"] += int(np.isfinite(d_ref).sum())
        seen["gated"] += int(np.isinf(d_ref).sum())
        seen["pairs"].append(m)
    return seen


@pytest.mark.parametrize("gate", ["auto", None])
@pytest.mark.parametrize("margin", ["bundle", None])
def test_self_rows_match_numpy(pairwise_bundle, robot, gate, margin):
    """d, grad and the pairs evaluated equal the numpy self part, with and without the self
    gate and the self margin (None: every pair), on states with the arms far and close."""
    rt = Controller.from_bundle(pairwise_bundle, net_dtype="float32", deadline_s=10.0,
                                self_gate=gate, self_margin=margin)  # fmt: skip
    assert rt.self_net.dtype == np.float32 and rt.self_rows == 4
    assert (rt.self_gate is None) == (gate is None)
    assert (rt.self_margin is None) == (margin is None)
    seen = _compare(rt, _states(robot, 24))
    assert seen["finite"] > 10  # rows with a backward pass
    if gate is None:
        assert seen["gated"] == 0
    elif margin is not None:  # (over all 144 pairs the fixture's network has 4 below the gate)
        assert seen["gated"] > 10  # rows dropped at the gate or missing
    if margin is None:
        assert set(seen["pairs"]) == {C.N_CAPSULES**2}
    else:
        assert min(seen["pairs"]) < 20 and max(seen["pairs"]) > 4


@pytest.mark.parametrize(("width", "hidden"), [(12, 1), (16, 0), (24, 3)])
def test_other_network_shapes_match_numpy(pairwise_bundle, robot, width, hidden):
    """Networks of other widths and depths (a width not a multiple of 8 takes the portable
    loops, 16 and 24 the AVX2 ones where the CPU has them), random weights, no gate (some of
    these networks put every output above it)."""
    rt = Controller.from_bundle(pairwise_bundle, net_dtype="float32", deadline_s=10.0,
                                self_gate=None)  # fmt: skip
    rng = np.random.default_rng(width)
    sizes = [4] + [width] * (hidden + 1) + [1]
    kernels = tuple(rng.normal(0, 1 / np.sqrt(i), (i, o)).astype(np.float32)
                    for i, o in itertools.pairwise(sizes))  # fmt: skip
    biases = tuple(rng.normal(0, 0.1, o).astype(np.float32) for o in sizes[1:])
    embedding = rng.normal(0, 0.3, (C.N_CAPSULES**2, width)).astype(np.float32)
    rt.self_net = dataclasses.replace(rt.self_net, kernels=kernels, biases=biases,
                                      pair_embedding=embedding)  # fmt: skip
    seen = _compare(rt, _states(robot, 12))
    assert seen["finite"] > 4


@pytest.mark.parametrize("margin", [0.0, 0.02, 0.1, 0.5])
@pytest.mark.parametrize("gate", [None, 0.05, 0.3])
def test_self_pairs_match_numpy(pairwise_bundle, robot, margin, gate):
    """The kernel's candidate pairs (exact distances only where bounds leave a pair in reach)
    are `Controller._self_pairs`' (every exact distance), in the kernel's order: by exact
    distance, then index; on states far apart and close (near the cutoffs)."""
    from gms_jax.realtime.geometry import capsule_pair_distances

    rt = Controller.from_bundle(pairwise_bundle, self_margin=margin, self_gate=gate)
    out, counts = np.empty(C.N_CAPSULES**2, np.int64), []
    for q in _states(robot, 60):
        a, b = rt._capsules(rt.chain.frames(q))
        D = capsule_pair_distances(a, b, rt.cap_radius).reshape(-1)
        ref = rt._self_pairs(a, b, D)
        inf_gate = np.inf if gate is None else gate
        m = native.selfdist.self_pairs(a, b, rt.cap_radius, margin, inf_gate, rt.self_rows, out)
        np.testing.assert_array_equal(out[:m], ref[np.lexsort((ref, D[ref]))])
        counts.append(m)
    if 0.0 < margin < 0.5:  # (margin 0: the k nearest; 0.5: often every pair)
        assert len(set(counts)) > 3 and max(counts) < C.N_CAPSULES**2, counts


def test_nan_geometry_as_numpy(pairwise_bundle, robot):
    """NaN capsule endpoints: every pair's output NaN; without a gate NaN rows (the controller
    then holds), with one +inf rows, as the numpy code."""
    q = _states(robot, 2)[0]
    for gate in (None, "auto"):
        rt = Controller.from_bundle(pairwise_bundle, net_dtype="float32", deadline_s=10.0,
                                    self_gate=gate, self_margin=None)  # fmt: skip
        S = rt.chain.frames(q)
        S[0, :, :3, 3] = np.nan
        d, grad, m = _kernel(rt, S)
        with np.errstate(invalid="ignore"):
            d_ref, grad_ref, _ = _reference(rt, q, S)
        assert m == C.N_CAPSULES**2
        np.testing.assert_array_equal(d, d_ref)  # NaN == NaN here
        np.testing.assert_array_equal(np.isnan(grad), np.isnan(grad_ref))
        assert np.isnan(d).all() if gate is None else np.isinf(d).all()


def test_wrong_arguments_raise(pairwise_bundle, robot):
    rt = Controller.from_bundle(pairwise_bundle, net_dtype="float32", deadline_s=10.0)
    S = rt.chain.frames(_states(robot, 2)[0])
    geometry, net = list(_geometry(rt, S)), list(_net_args(rt.self_net))
    d, grad = np.empty(4), np.empty((4, 14))

    def call(geometry=geometry, margin=0.02, gate=0.3, k=4, net=net, d=d, grad=grad):
        return native.selfdist.self_rows(*geometry, margin, gate, k, *net, d, grad)

    assert 0 < call() <= C.N_CAPSULES**2
    cases = [
        ("cap_a", dict(geometry=[np.ascontiguousarray(geometry[0][:, :11]), *geometry[1:]])),
        ("S", dict(geometry=[*geometry[:2], geometry[2].astype(np.float32), *geometry[3:]])),
        ("moved_by", dict(geometry=[*geometry[:3], geometry[3][:6], *geometry[4:]])),
        ("W0", dict(net=[net[0], net[1][:3], *net[2:]])),
        ("pair_bias", dict(net=[net[0], net[1], net[2].astype(np.float64), *net[3:]])),
        ("hidden_W", dict(net=[*net[:3], (net[3][0][:8],), *net[4:]])),
        ("hidden_b", dict(net=[*net[:4], (net[4][0][:8],), *net[5:]])),
        ("hidden_b", dict(net=[*net[:4], (), *net[5:]])),  # a bias per kernel
        ("w_out", dict(net=[*net[:5], net[5][:8], net[6]])),
        ("pair_keypoints", dict(net=[np.zeros_like(PAIR_KEYPOINTS), *net[1:]])),
        ("d_out", dict(d=np.empty(3))),
        ("grad_out", dict(grad=np.empty((4, 13)))),
        ("self_margin", dict(margin=-0.01)),
        ("k", dict(k=0)),
    ]
    assert len(net[3]) == 1  # the fixture's one middle layer
    for name, kwargs in cases:
        with pytest.raises(ValueError, match=name):
            call(**kwargs)
