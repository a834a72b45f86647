"""The C kernel of the point filter and the env candidates (native/filter.c) against the numpy
reference (`Controller._filter`, `Controller._link_points` with kernels="numpy")."""

import numpy as np
import pytest

from gms_jax import constants as C
from gms_jax.realtime import Controller, native

pytestmark = pytest.mark.skipif(native.filter is None, reason="the filter kernel is not built")

# Both sides are float64; numpy's expanded form |p - a|^2 - t (2 (p - a) . d - t |d|^2) loses
# ~1e-16 m^2 to cancellation, ~1e-15 m on a kept point's distance (>= r + margin ~ 3 cm from
# the capsule's axis). The kernel's direct form against a direct numpy one: rounding only.
ATOL_D = 1e-9  # [m]
ATOL_DIRECT = 1e-14  # [m]


@pytest.fixture(scope="module")
def ref(bundle):
    """The numpy reference, float64 filter."""
    return Controller.from_bundle(bundle, filter_dtype="float64", deadline_s=10.0,
                                  kernels="numpy")  # fmt: skip


def _inputs(rt, S):
    """The kernel's segment and capsule arguments at frames S, as the controller builds them."""
    seg_a, seg_b = rt.chain.vicinity_segments(S, rt.chain.tcp_pose(S))
    a, b = rt._capsules(S)
    return seg_a.reshape(-1, 3), seg_b.reshape(-1, 3), a.reshape(-1, 3), b.reshape(-1, 3)


def _filter(rt, S, pts, float32=True):
    """The kernel's kept indices (K,) and capsule distances (K, 24) (float32: its float32
    pre-tests where the CPU has AVX2; else the float64 ones)."""
    kept, d = np.empty(pts.shape[0], np.int64), np.empty((pts.shape[0], 24))
    k = native.filter.filter_points(pts, *_inputs(rt, S), rt.cap_r_flat, rt.r_cap, rt.margin,
                                    kept, d, float32)  # fmt: skip
    return kept[:k], d[:k]


def _link_points(rt, d):
    """The kernel's `_link_points` ([left, right] indices, links (18,) bool) of d (K, 24)."""
    links, left, right = np.empty(18, bool), np.empty(len(d), np.int64), np.empty(len(d), np.int64)
    gate = np.inf if rt.env_gate is None else rt.env_gate
    n_left, n_right = native.filter.link_points(d, rt.link_first, rt.link_second, gate,
                                                rt.candidates or 0, links, left, right)  # fmt: skip
    return [left[:n_left], right[:n_right]], links


def _cloud(rt, S, rng, n_near=150, n_surface=100, n_far=50):
    """Points around the vicinity segments (within ~r_cap: kept or not), on the capsules'
    surfaces (removed), far away (outside the box), and NaN and inf rows; shuffled. Returns the
    cloud and a mask of the surface points."""
    seg_a, seg_b, a, b = _inputs(rt, S)
    s = rng.integers(0, 16, n_near)
    near = seg_a[s] + rng.uniform(0, 1, (n_near, 1)) * (seg_b - seg_a)[s]
    near += rng.normal(0, 0.12, (n_near, 3))
    c = rng.integers(0, 24, n_surface)
    u = rng.normal(size=(n_surface, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    surface = a[c] + rng.uniform(0, 1, (n_surface, 1)) * (b - a)[c] + rt.cap_r_flat[c] * u
    far = rng.uniform(3.0, 5.0, (n_far, 3)) * rng.choice([-1.0, 1.0], (n_far, 3))
    bad = near[:6].copy()
    bad[:3, 1], bad[3, 0], bad[4, 2], bad[5] = np.nan, np.inf, -np.inf, np.nan
    pts = np.concatenate([near, surface, far, bad])
    on_surface = np.repeat([False, True, False, False], [n_near, n_surface, n_far, 6])
    order = rng.permutation(len(pts))
    return pts[order], on_surface[order]


def _configurations(robot, rng, n):
    """n configurations: half uniform inside the joint limits, half near home."""
    lo, hi = np.asarray(robot.q_min), np.asarray(robot.q_max)
    home = np.clip(C.Q_HOME + rng.normal(0, 0.3, (n // 2, 14)), lo, hi)
    return np.concatenate([rng.uniform(lo, hi, (n - n // 2, 14)), home])


def test_filter_points_matches_numpy(ref, robot):
    """40 configurations with clouds of points near the arms, on their capsules, far away and
    non-finite: the kernel keeps the numpy filter's points (same order), and their capsule
    distances agree to ATOL_D; its float32 pre-tests and its float64 ones give the same
    numbers, bit for bit."""
    rng = np.random.default_rng(5)
    kept_any, worst = 0, 0.0
    for q in _configurations(robot, rng, 40):
        S = ref.chain.frames(q)
        pts, on_surface = _cloud(ref, S, rng)
        kept, d = _filter(ref, S, pts)
        kept64, d64 = _filter(ref, S, pts, float32=False)
        np.testing.assert_array_equal(kept, kept64)
        np.testing.assert_array_equal(d, d64)
        ref_pts, ref_d = ref._filter(S, pts)
        assert np.all(np.diff(kept) > 0)
        np.testing.assert_array_equal(pts[kept], ref_pts)
        assert not on_surface[kept].any()
        worst = max(worst, np.abs(d - ref_d.T).max(initial=0.0))
        kept_any += len(kept)
    assert kept_any > 40 * 30 and worst < ATOL_D, (kept_any, worst)
    S = ref.chain.frames(C.Q_HOME)
    kept, d = _filter(ref, S, np.zeros((0, 3)))
    assert kept.shape == (0,) and d.shape == (0, 24)


def _direct_sq(p, a, b):
    """Squared distances (N, S) by the direct clamped projection, in numpy."""
    d = b - a
    dd = np.einsum("sx,sx->s", d, d)
    inv = np.where(dd > np.sqrt(np.finfo(np.float64).tiny), 1.0 / np.maximum(dd, 1e-300), 0.0)
    t = np.clip(np.einsum("nsx,sx->ns", p[:, None] - a, d) * inv, 0.0, 1.0)
    return np.sum((p[:, None] - a - t[..., None] * d) ** 2, axis=-1)


def test_filter_points_direct_distances_and_degenerate_segments():
    """Synthetic segments, one of zero length (a point), one of 1e-80 m (|d|^2 below the
    zero-length threshold sqrt(DBL_MIN)) and one of 1e-25 m (above it): the kept set and the
    distances are those of the direct formula in numpy, with points kept only through the
    zero-length segments."""
    rng = np.random.default_rng(8)
    seg_a = rng.uniform(-0.5, 0.5, (16, 3))
    seg_b = seg_a + rng.normal(0, 0.2, (16, 3))
    points = [3, 9, 12]
    seg_b[points] = seg_a[points] + [[0.0, 0.0, 0.0], [1e-80, 0.0, 0.0], [0.0, 1e-25, 0.0]]
    cap_a, cap_b = rng.uniform(-0.5, 0.5, (24, 3)), rng.uniform(-0.5, 0.5, (24, 3))
    cap_a[2:5] = cap_b[2:5] = 5.0  # capsules far from every point remove none
    cap_r = rng.uniform(0.01, 0.05, 24)
    around = seg_a[points].repeat(30, axis=0) + rng.normal(0, 0.06, (90, 3))
    pts = np.concatenate([rng.uniform(-1.0, 1.0, (4000, 3)), around])
    r_cap, margin = 0.1, 0.01
    near = _direct_sq(pts, seg_a, seg_b) <= r_cap**2
    d_ref = np.sqrt(_direct_sq(pts, cap_a, cap_b)) - cap_r
    expect = np.flatnonzero(near.any(axis=1) & (d_ref.min(axis=1) >= margin))
    kept, d = np.empty(len(pts), np.int64), np.empty((len(pts), 24))
    k = native.filter.filter_points(pts, seg_a, seg_b, cap_a, cap_b, cap_r, r_cap, margin, kept,
                                    d)  # fmt: skip
    np.testing.assert_array_equal(kept[:k], expect)
    np.testing.assert_allclose(d[:k], d_ref[expect], rtol=0, atol=ATOL_DIRECT)
    others = np.delete(near, points, axis=1).any(axis=1)
    assert (~others[expect]).sum() > 10  # near the degenerate segments only
    assert 20 < k < near.any(axis=1).sum() - 5  # some removed by the capsules


def test_filter_points_non_finite_segments(ref, robot):
    """A NaN in a vicinity segment or a capsule (no float32 pre-tests then): the same kept
    points and distances as the float64 pre-tests; the other segments keep points, a NaN
    capsule none (no point is clear of it: numpy's minimum)."""
    rng = np.random.default_rng(12)
    S = ref.chain.frames(C.Q_HOME)
    pts = _cloud(ref, S, rng)[0]
    for which in ("segment", "capsule"):
        seg_a, seg_b, a, b = (x.copy() for x in _inputs(ref, S))
        (seg_b if which == "segment" else b)[3, 1] = np.nan
        out = []
        for float32 in (True, False):
            kept, d = np.empty(len(pts), np.int64), np.empty((len(pts), 24))
            k = native.filter.filter_points(pts, seg_a, seg_b, a, b, ref.cap_r_flat, ref.r_cap,
                                            ref.margin, kept, d, float32)  # fmt: skip
            out.append((kept[:k], d[:k]))
        np.testing.assert_array_equal(out[0][0], out[1][0])
        np.testing.assert_array_equal(out[0][1], out[1][1])
        assert (len(out[0][0]) > 10) == (which == "segment"), (which, len(out[0][0]))


@pytest.mark.parametrize("float32", [True, False])
@pytest.mark.parametrize("delta", [1e-12, 1e-6, 1e-3])
def test_filter_points_boundaries(delta, float32):
    """Points delta inside and outside r + margin of a capsule and r_cap of the vicinity
    segment (its side and its end caps): the exact tests decide, not the kernel's boxes or its
    pre-tests (the float64 one's slack ~6e-11 m here; the float32 ones' 128 u R ~1.3e-4 m, R
    ~17 m to the far capsules: 1e-12 and 1e-6 m fall in their shell, 1e-3 m outside)."""
    rng = np.random.default_rng(9)
    seg_a, seg_b = np.zeros((1, 3)), np.array([[0.4, 0.0, 0.0]])
    cap_a, cap_b = np.full((24, 3), 10.0), np.full((24, 3), 10.0)
    cap_a[0], cap_b[0] = seg_a[0], seg_b[0]  # one capsule on the segment, the others far
    cap_r = np.full(24, 0.05)
    r_cap, margin = 0.25, 0.01
    radius = np.array([0.06 + delta, 0.06 - delta, r_cap - delta, r_cap + delta])
    keep = np.array([True, False, True, False])
    u = rng.normal(size=(40, 3))
    side = u.copy()
    side[:, 0] = 0.0  # perpendicular to the axis, from x in (0.05, 0.35)
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    ends = u / np.linalg.norm(u, axis=1, keepdims=True)
    ends[:, 0] = -np.abs(ends[:, 0])  # the end cap around a = 0
    base = np.column_stack([rng.uniform(0.05, 0.35, 40), np.zeros((40, 2))])
    pts = np.concatenate([np.concatenate([base + rho * side, rho * ends]) for rho in radius])
    expect = np.flatnonzero(np.repeat(keep, 80))
    kept, d = np.empty(len(pts), np.int64), np.empty((len(pts), 24))
    k = native.filter.filter_points(pts, seg_a, seg_b, cap_a, cap_b, cap_r, r_cap, margin, kept,
                                    d, float32)  # fmt: skip
    np.testing.assert_array_equal(kept[:k], expect)
    np.testing.assert_allclose(d[:k, 0], np.repeat(radius[keep], 80) - 0.05, rtol=0, atol=1e-15)


@pytest.mark.parametrize("env_gate", [None, 0.2])
@pytest.mark.parametrize("candidates", [None, 1, 8])
def test_link_points_matches_numpy(ref, robot, candidates, env_gate):
    """The gated-in links and the per-arm candidate points equal `_link_points` on the kernel
    filter's distances (clouds of the filter test, and N = 0), and on distances rounded to
    1 cm (many ties: the lower index first, as repeated argmin), some NaN."""
    ref.candidates, ref.env_gate = candidates, env_gate
    rng = np.random.default_rng(6)
    sizes = []
    cases = []
    for q in _configurations(robot, rng, 12):
        S = ref.chain.frames(q)
        cases.append(_filter(ref, S, _cloud(ref, S, rng)[0])[1])
    cases.append(np.zeros((0, 24)))
    # capsules spread over 0 - 0.6 m (links on both sides of the gate), to 1 cm: ties
    spread = np.round(rng.uniform(0, 0.1, (40, 24)) + rng.permutation(np.linspace(0, 0.5, 24)), 2)
    with_nan = spread.copy()
    with_nan[[3, 17, 30], [0, 8, 20]] = np.nan  # numpy: no gate passes, argmin picks it first
    cases += [spread, with_nan]
    for d in cases:
        index, links = _link_points(ref, d)
        ref_index, ref_links = ref._link_points(np.ascontiguousarray(d.T))
        np.testing.assert_array_equal(links, ref_links)
        for side, ref_side in zip(index, ref_index, strict=True):
            np.testing.assert_array_equal(side, ref_side)
        sizes.append([len(index[0]), len(index[1]), links.sum()])
    sizes = np.array(sizes)
    assert sizes[:, :2].max() > 0
    assert (sizes[:, 2].min() < 18) == (env_gate is not None)  # the gate drops some links


def test_bad_arguments_raise(ref):
    S = ref.chain.frames(C.Q_HOME)
    seg_a, seg_b, a, b = _inputs(ref, S)
    pts = np.zeros((5, 3))
    ok = dict(
        points=pts,
        seg_a=seg_a,
        seg_b=seg_b,
        cap_a=a,
        cap_b=b,
        cap_r=ref.cap_r_flat,
        r_cap=0.25,
        margin=0.01,
        kept_out=np.empty(5, np.int64),
        d_out=np.empty((5, 24)),
    )
    assert native.filter.filter_points(*ok.values()) == 0
    bad = [
        ("kept_out", np.empty(4, np.int64), "kept_out: expected 5 elements"),
        ("kept_out", np.empty(5, np.int32), "kept_out: expected dtype"),
        ("d_out", np.empty((5, 23)), "d_out: expected 120 elements"),
        ("points", np.zeros(14), r"points: expected \(N, 3\)"),
        ("seg_b", seg_b[:15], "seg_b: expected 48 elements"),
        ("cap_r", ref.cap_r_flat[:12], "cap_r: expected 24 elements"),
        ("points", pts.astype(np.float32), "points: expected dtype"),
        ("points", np.zeros((3, 5)).T, "points: not a C-contiguous array"),
    ]
    for name, value, message in bad:
        with pytest.raises(ValueError, match=message):
            native.filter.filter_points(*(ok | {name: value}).values())
    d = np.zeros((3, 24))
    links, out = np.empty(18, np.uint8), np.empty(3, np.int64)
    first, second = ref.link_first, ref.link_second
    with pytest.raises(ValueError, match=r"d_caps: expected \(K, 24\)"):
        native.filter.link_points(np.zeros(30), first, second, 0.2, 1, links, out, out)
    with pytest.raises(ValueError, match="right_out: expected 3 elements"):
        native.filter.link_points(d, first, second, 0.2, 1, links, out, out[:2])
    with pytest.raises(ValueError, match="capsules in"):
        native.filter.link_points(d, first + 12, second, 0.2, 1, links, out, out)
    with pytest.raises(ValueError, match="candidates"):
        native.filter.link_points(d, first, second, 0.2, -1, links, out, out)
