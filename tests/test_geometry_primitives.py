"""Exact distance primitives: FCL parity, exact references, degenerate cases, gradients,
hypothesis properties, float32 and jit/vmap equivalence.

Independent references: python-fcl (closed-form capsule routines), exact rational arithmetic
(`fractions.Fraction`, candidate enumeration rather than Ericson's clamping) and dense sampling.
"""

import math
from fractions import Fraction

import fcl
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from jax.test_util import check_grads

from gms_jax.geometry import primitives as P

# Also set by conftest.py; repeated so the module runs alone. No array exists before this line.
jax.config.update("jax_enable_x64", True)

ATOL_FCL = 1e-6  # the acceptance figure for separated pairs
ATOL_EXACT = 1e-12  # float64 against exact rationals; coordinates are O(1) m, errors ~1e-16 seen
ATOL_NEAREST = 1e-9  # unique witness points (non-parallel, sin > 0.05): 1e-16 * 1/sin^2 << this
ATOL_FD = 1e-6  # central differences, step 1e-6: truncation ~h^2/d^2 plus kinks that are C1 only
# float32 against float64 on the same (float32-rounded) inputs: a few roundings of O(1 m)
# quantities, i.e. a handful of eps_f32 = 1.2e-7 times the problem scale (<= ~4 m here).
ATOL_F32 = 2e-6
# Gradients of well-conditioned pairs (sin angle > 0.1): s, t carry up to ~1/sin^2 = 100 times
# the float32 rounding of the inputs.
ATOL_F32_GRAD = 1e-5
ATOL_EXEC = 1e-13  # jit/vmap may fuse ops differently; results stay at float64 rounding level
SEPARATED = 1e-6  # FCL distance above which a pair counts as separated

CC = jax.jit(jax.vmap(P.capsule_capsule_distance))
SC = jax.jit(jax.vmap(P.sphere_capsule_distance))
PC = jax.jit(jax.vmap(P.point_capsule_distance))
SS = jax.jit(jax.vmap(P.segment_segment_distance))
SS_CLOSEST = jax.jit(jax.vmap(P.segment_segment_closest))
PS = jax.jit(jax.vmap(P.point_segment_distance))
PS_CLOSEST = jax.jit(jax.vmap(P.closest_point_on_segment))
cc1 = jax.jit(P.capsule_capsule_distance)
ss1 = jax.jit(P.segment_segment_distance)
ss_closest1 = jax.jit(P.segment_segment_closest)
ps1 = jax.jit(P.point_segment_distance)
ps_closest1 = jax.jit(P.closest_point_on_segment)
pc1 = jax.jit(P.point_capsule_distance)
sc1 = jax.jit(P.sphere_capsule_distance)


# ----------------------------------------------------------------------------- references


def _fr(v):
    return [Fraction(float(x)) for x in v]


def _dot(u, v):
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _sub(u, v):
    return [x - y for x, y in zip(u, v, strict=True)]


def _clamp01(x):
    return min(max(x, Fraction(0)), Fraction(1))


def exact_seg_seg(a0, a1, b0, b1):
    """Exact segment distance: min of a convex quadratic over [0,1]^2 is interior or on an edge."""
    a0, a1, b0, b1 = _fr(a0), _fr(a1), _fr(b0), _fr(b1)
    d1, d2, r = _sub(a1, a0), _sub(b1, b0), _sub(a0, b0)
    a, e, b, c, f = _dot(d1, d1), _dot(d2, d2), _dot(d1, d2), _dot(d1, r), _dot(d2, r)

    def q(s, t):
        w = [r[i] + s * d1[i] - t * d2[i] for i in range(3)]
        return _dot(w, w)

    cands = [q(s, _clamp01((b * s + f) / e) if e else Fraction(0)) for s in (0, 1)]
    cands += [q(_clamp01((b * t - c) / a) if a else Fraction(0), t) for t in (0, 1)]
    den = a * e - b * b
    if den > 0:
        s, t = (b * f - c * e) / den, (a * f - b * c) / den
        if 0 <= s <= 1 and 0 <= t <= 1:
            cands.append(q(s, t))
    return math.sqrt(float(min(cands)))  # correctly rounded twice: within 1 ulp


def exact_point_seg(p, a, b):
    p, a, b = _fr(p), _fr(a), _fr(b)
    d, w = _sub(b, a), _sub(p, a)
    dd = _dot(d, d)
    t = _clamp01(_dot(w, d) / dd) if dd else Fraction(0)
    x = [w[i] - t * d[i] for i in range(3)]
    return math.sqrt(float(_dot(x, x)))


def brute_seg_seg(a0, a1, b0, b1, n=801):
    """Dense (n x n) sampling: an upper bound within (|d1| + |d2|) / (2 (n - 1)) of the truth."""
    s = np.linspace(0.0, 1.0, n)[:, None]
    pa, pb = a0 + s * (a1 - a0), b0 + s * (b1 - b0)
    d = np.linalg.norm(pa[:, None, :] - pb[None, :, :], axis=-1).min()
    slack = (np.linalg.norm(a1 - a0) + np.linalg.norm(b1 - b0)) / (2 * (n - 1))
    return d, slack


def _unit(rng, n):
    u = rng.normal(size=(n, 3))
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def _quat_to_rot(q):
    """(..., 3, 3) rotation matrices from (..., 4) unit quaternions (w, x, y, z)."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(row, -1) for row in rows], -2)


def _rotations(rng, n):
    q = rng.normal(size=(n, 4))
    return _quat_to_rot(q / np.linalg.norm(q, axis=1, keepdims=True))


def _frame_z_along(u):
    """(3, 3) rotation whose third column is the unit vector u (fcl.Capsule's axis is local z)."""
    x = np.cross(np.eye(3)[np.argmin(np.abs(u))], u)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(u, x), u], axis=1)


def _fcl_capsule(p0, p1, r):
    length = float(np.linalg.norm(p1 - p0))
    rot = _frame_z_along((p1 - p0) / length) if length > 0 else np.eye(3)
    return fcl.CollisionObject(fcl.Capsule(r, length), fcl.Transform(rot, (p0 + p1) / 2))


def _fcl_distance(o1, o2):
    res = fcl.DistanceResult()
    d = fcl.distance(o1, o2, fcl.DistanceRequest(enable_nearest_points=True), res)
    return d, np.array(res.nearest_points)


# ----------------------------------------------------------------------------- random sets


def capsule_pairs(rng, n):
    """n capsule pairs (a0, a1, ra, b0, b1, rb) [m], mixing generic and hard cases.

    Kinds by index: 50 % generic, 15 % near-parallel (angle 1e-12..1e-2 rad), 10 % parallel or
    antiparallel and offset, 10 % short (1e-12..1e-3 m), 15 % one or both of zero length.
    """
    kind = np.searchsorted(np.cumsum([0.5, 0.15, 0.1, 0.1]), np.arange(n) / n, side="right")
    a0, b0 = rng.uniform(-1, 1, (n, 3)), rng.uniform(-1, 1, (n, 3))
    ua, ub = _unit(rng, n), _unit(rng, n)
    la, lb = rng.uniform(0, 1, n), rng.uniform(0, 1, n)
    sign = np.where(rng.uniform(size=(n, 1)) < 0.5, -1.0, 1.0)
    tilt = ua + rng.normal(size=(n, 3)) * 10.0 ** rng.uniform(-12, -2, (n, 1))
    ub = np.where((kind == 1)[:, None], sign * tilt, ub)
    ub = np.where((kind == 2)[:, None], sign * ua, ub)
    b0 = np.where((kind == 2)[:, None], a0 + rng.normal(size=(n, 3)) * 0.3, b0)
    short = kind == 3
    la = np.where(short & (rng.uniform(size=n) < 0.7), 10.0 ** rng.uniform(-12, -3, n), la)
    lb = np.where(short & (rng.uniform(size=n) < 0.7), 10.0 ** rng.uniform(-12, -3, n), lb)
    zero = rng.integers(1, 4, n)  # 1: A, 2: B, 3: both
    la = np.where((kind == 4) & (zero & 1 > 0), 0.0, la)
    lb = np.where((kind == 4) & (zero & 2 > 0), 0.0, lb)
    ra, rb = rng.uniform(0.005, 0.2, n), rng.uniform(0.005, 0.2, n)
    return a0, a0 + la[:, None] * ua, ra, b0, b0 + lb[:, None] * ub, rb


def sphere_capsule_set(rng, n):
    """n (centre, rs, a, b, r) [m]: generic, short and zero-length capsules, centres near axes."""
    a = rng.uniform(-1, 1, (n, 3))
    length = np.where(np.arange(n) < 0.8 * n, rng.uniform(0, 1, n), 0.0)
    length[: n // 10] = 10.0 ** rng.uniform(-12, -3, n // 10)
    b = a + length[:, None] * _unit(rng, n)
    c = rng.uniform(-1, 1, (n, 3))
    near = rng.uniform(size=n) < 0.3  # centre close to the axis: interior projections
    c = np.where(near[:, None], a + rng.uniform(0, 1, (n, 1)) * (b - a) + 0.3 * _unit(rng, n), c)
    return c, rng.uniform(0.005, 0.3, n), a, b, rng.uniform(0.005, 0.2, n)


@pytest.fixture(scope="module")
def cc_parity():
    a0, a1, ra, b0, b1, rb = args = capsule_pairs(np.random.default_rng(0), 10_000)
    ref, near = zip(
        *(
            _fcl_distance(_fcl_capsule(a0[i], a1[i], ra[i]), _fcl_capsule(b0[i], b1[i], rb[i]))
            for i in range(len(a0))
        ),
        strict=True,
    )
    return args, np.asarray(CC(*args)), np.array(ref), np.array(near)


@pytest.fixture(scope="module")
def sc_parity():
    c, rs, a, b, r = args = sphere_capsule_set(np.random.default_rng(1), 10_000)
    ref, near = zip(
        *(
            _fcl_distance(
                fcl.CollisionObject(fcl.Sphere(rs[i]), fcl.Transform(c[i])),
                _fcl_capsule(a[i], b[i], r[i]),
            )
            for i in range(len(c))
        ),
        strict=True,
    )
    return args, np.asarray(SC(*args)), np.array(ref), np.array(near)


# ----------------------------------------------------------------------------- 1. FCL parity


def test_capsule_capsule_matches_fcl(cc_parity):
    # FCL 0.7 dispatches capsule-capsule to a closed-form routine (not GJK): it agrees with us to
    # ~1e-15 m except near parallel, where it is off by up to ~5e-9 m against exact rationals
    # (see test_near_parallel_matches_exact_reference); that is consistent with an a*e - b^2
    # denominator and well inside ATOL_FCL.
    _, ours, ref, _ = cc_parity
    sep = ref > SEPARATED
    err = np.abs(ours - ref)[sep]
    assert sep.sum() > 9000
    assert err.max() < ATOL_FCL, f"max |ours - fcl| = {err.max():.3e} m over {sep.sum()} pairs"
    # For overlaps this routine returns segment distance - ra - rb, the same (exact) signed depth.
    err_in = np.abs(ours - ref)[~sep]
    assert (~sep).sum() > 100
    assert err_in.max() < ATOL_FCL, f"overlaps: max |ours - fcl| = {err_in.max():.3e} m"


def test_capsule_capsule_nearest_points_match_fcl(cc_parity):
    (a0, a1, ra, b0, b1, rb), _, ref, near = cc_parity
    _, _, c_a, c_b = map(np.asarray, SS_CLOSEST(a0, a1, b0, b1))
    da, db = a1 - a0, b1 - b0
    la, lb = np.linalg.norm(da, axis=1), np.linalg.norm(db, axis=1)
    sin = np.linalg.norm(np.cross(da, db), axis=1) / np.maximum(la * lb, 1e-300)
    # Witness points are unique only for non-parallel segments.
    ok = (ref > SEPARATED) & (sin > 0.05) & (la > 0.05) & (lb > 0.05)
    n = (c_b - c_a) / np.linalg.norm(c_b - c_a, axis=1, keepdims=True)
    err_a = np.linalg.norm(c_a + ra[:, None] * n - near[:, 0], axis=1)[ok]
    err_b = np.linalg.norm(c_b - rb[:, None] * n - near[:, 1], axis=1)[ok]
    assert ok.sum() > 3000
    assert max(err_a.max(), err_b.max()) < ATOL_NEAREST, (err_a.max(), err_b.max())


def test_sphere_capsule_matches_fcl(sc_parity):
    # FCL's sphere-capsule routine is closed-form too (errors ~1e-15 m); on overlap it returns -1
    # rather than a depth, so overlaps are only checked for agreement that they overlap.
    (c, rs, a, b, r), ours, ref, near = sc_parity
    sep = ref > SEPARATED
    err = np.abs(ours - ref)[sep]
    assert sep.sum() > 5000 and (~sep).sum() > 100
    assert err.max() < ATOL_FCL, f"max |ours - fcl| = {err.max():.3e} m over {sep.sum()} pairs"
    assert np.all(ours[~sep] < SEPARATED)
    _, c_seg = map(np.asarray, PS_CLOSEST(c, a, b))
    n = (c_seg - c) / np.linalg.norm(c_seg - c, axis=1, keepdims=True)
    err_s = np.linalg.norm(c + rs[:, None] * n - near[:, 0], axis=1)[sep]
    err_c = np.linalg.norm(c_seg - r[:, None] * n - near[:, 1], axis=1)[sep]
    assert max(err_s.max(), err_c.max()) < ATOL_NEAREST, (err_s.max(), err_c.max())


def test_near_parallel_matches_exact_reference():
    rng = np.random.default_rng(2)
    n = 1000
    a0, u = rng.uniform(-1, 1, (n, 3)), _unit(rng, n)
    a1 = a0 + u * rng.uniform(0.05, 1, (n, 1))
    b0 = a0 + rng.normal(size=(n, 3)) * 0.5
    tilt = u + rng.normal(size=(n, 3)) * 10.0 ** rng.uniform(-12, -3, (n, 1))
    b1 = b0 + tilt * rng.uniform(-1, 1, (n, 1))
    ours = np.asarray(SS(a0, a1, b0, b1))
    exact = np.array([exact_seg_seg(a0[i], a1[i], b0[i], b1[i]) for i in range(n)])
    fcl_d = np.array(
        [
            _fcl_distance(_fcl_capsule(a0[i], a1[i], 0.0), _fcl_capsule(b0[i], b1[i], 0.0))[0]
            for i in range(n)
        ]
    )
    sep = fcl_d > SEPARATED
    fcl_err = np.abs(fcl_d - exact)[sep].max()
    err = np.abs(ours - exact).max()
    assert err < ATOL_EXACT, f"ours {err:.3e} m (FCL {fcl_err:.3e} m) from exact"


# ----------------------------------------------------------------------------- 2. overlaps


def _rigid(rng, n, *points):
    """Apply one random rotation + translation per row to each (n, 3) array of points."""
    rot, shift = _rotations(rng, n), rng.uniform(-1, 1, (n, 3))
    return [np.einsum("nij,nj->ni", rot, p) + shift for p in points]


def test_penetration_parallel_capsules():
    rng = np.random.default_rng(3)
    n = 200
    ra, rb = rng.uniform(0.02, 0.2, n), rng.uniform(0.02, 0.2, n)
    h = rng.uniform(0, 1, n) * (ra + rb)  # axis offset, includes coincident axes when h ~ 0
    h[:10] = 0.0
    z = np.zeros(n)
    a0, a1 = np.stack([z, z, z], 1), np.stack([z, z, z + 1], 1)
    lo = rng.uniform(-0.5, 0.9, n)  # B's span overlaps A's in z
    b0, b1 = np.stack([h, z, lo], 1), np.stack([h, z, lo + rng.uniform(0.6, 1, n)], 1)
    a0, a1, b0, b1 = _rigid(rng, n, a0, a1, b0, b1)
    d = np.asarray(CC(a0, a1, ra, b0, b1, rb))
    np.testing.assert_allclose(d, h - ra - rb, rtol=0, atol=ATOL_EXACT)


def test_penetration_crossing_capsules():
    rng = np.random.default_rng(4)
    n = 200
    ra, rb = rng.uniform(0.02, 0.2, n), rng.uniform(0.02, 0.2, n)
    h = rng.uniform(0, 1, n) * (ra + rb)  # gap between the axes along the common normal
    h[:10] = 0.0  # axes intersect
    phi = rng.uniform(0.1, np.pi - 0.1, n)
    ta, tb = rng.uniform(0.1, 0.9, n), rng.uniform(0.1, 0.9, n)  # crossing at interior params
    z = np.zeros(n)
    ua, ub = np.stack([z + 1, z, z], 1), np.stack([np.cos(phi), np.sin(phi), z], 1)
    a0 = -ta[:, None] * ua
    b0 = np.stack([z, z, h], 1) - tb[:, None] * ub
    a0, a1, b0, b1 = _rigid(rng, n, a0, a0 + ua, b0, b0 + ub)
    d = np.asarray(CC(a0, a1, ra, b0, b1, rb))
    np.testing.assert_allclose(d, h - ra - rb, rtol=0, atol=ATOL_EXACT)


def test_penetration_point_and_sphere_inside_capsule():
    rng = np.random.default_rng(5)
    n = 200
    r, rs = rng.uniform(0.02, 0.2, n), rng.uniform(0.0, 0.1, n)
    rho = rng.uniform(0, 1, n) * r  # distance of the point from the axis, < r
    rho[:5] = 0.0
    z = np.zeros(n)
    a, b = np.stack([z, z, z], 1), np.stack([z, z, z + 1], 1)
    # Half the points beside the cylinder, half in the cap past a (direction with v_z <= 0).
    side = np.stack([rho, z, rng.uniform(0, 1, n)], 1)
    v = _unit(rng, n)
    v[:, 2] = -np.abs(v[:, 2])
    cap = rho[:, None] * v
    p = np.where((np.arange(n) % 2 == 0)[:, None], side, cap)
    a, b, p = _rigid(rng, n, a, b, p)
    np.testing.assert_allclose(np.asarray(PC(p, a, b, r)), rho - r, rtol=0, atol=ATOL_EXACT)
    np.testing.assert_allclose(
        np.asarray(SC(p, rs, a, b, r)), rho - rs - r, rtol=0, atol=ATOL_EXACT
    )


def test_penetration_coincident_segments():
    rng = np.random.default_rng(6)
    n = 100
    a0, a1 = rng.uniform(-1, 1, (n, 3)), rng.uniform(-1, 1, (n, 3))
    ra, rb = rng.uniform(0.02, 0.2, n), rng.uniform(0.02, 0.2, n)
    want = -(ra + rb)
    np.testing.assert_allclose(np.asarray(CC(a0, a1, ra, a0, a1, rb)), want, atol=ATOL_EXACT)
    np.testing.assert_allclose(np.asarray(CC(a0, a1, ra, a1, a0, rb)), want, atol=ATOL_EXACT)


# ----------------------------------------------------------------------------- 3. degenerate

_X, _Y, _Z, _O = np.eye(3)[0], np.eye(3)[1], np.eye(3)[2], np.zeros(3)
SEGMENT_CASES = {
    # name: (a0, a1, b0, b1, analytic distance [m])
    "parallel_offset": (_O, _X, _Y, _Y + _X, 1.0),
    "parallel_shifted": (_O, _X, _Y + 0.5 * _X, _Y + 2 * _X, 1.0),
    "parallel_disjoint": (_O, _X, _Y + 2 * _X, _Y + 3 * _X, math.sqrt(2.0)),
    "antiparallel": (_O, _X, 0.3 * _Z + _X, 0.3 * _Z, 0.3),
    "collinear_overlap": (_O, _X, 0.5 * _X, 2 * _X, 0.0),
    "collinear_contained": (_O, 3 * _X, _X, 2 * _X, 0.0),
    "collinear_disjoint": (_O, _X, 2.5 * _X, 4 * _X, 1.5),
    "collinear_touching": (_O, _X, _X, 2 * _X, 0.0),
    "crossing": (-_X, _X, -_Y, _Y, 0.0),
    "crossing_oblique": (-_X, _X, -_Y - 0.3 * _X, _Y + 0.3 * _X, 0.0),
    "t_junction": (-_X, _X, _O, _Y, 0.0),
    "skew_interior": (-_X, _X, -_Y + 0.25 * _Z, _Y + 0.25 * _Z, 0.25),
    "skew_endpoints": (_O, _X, 2 * _X + _Y, 2 * _X + 2 * _Y, math.sqrt(2.0)),
    "zero_a": (0.5 * _X + _Y, 0.5 * _X + _Y, _O, _X, 1.0),
    "zero_b": (_O, _X, 2 * _X, 2 * _X, 1.0),
    "zero_both_apart": (_O, _O, _X + _Y, _X + _Y, math.sqrt(2.0)),
    "zero_both_same": (_X, _X, _X, _X, 0.0),
    "zero_a_on_b": (0.3 * _X, 0.3 * _X, _O, _X, 0.0),
    "identical": (_O, _X + _Y, _O, _X + _Y, 0.0),
    "identical_reversed": (_O, _X + _Y, _X + _Y, _O, 0.0),
    "near_parallel": (_O, _X, _Y, _Y + _X + 1e-9 * _Z, 1.0),
    "tiny_a": (_Y, _Y + 1e-14 * _X, _O, _X, 1.0),
}


@pytest.mark.parametrize("name", SEGMENT_CASES)
def test_segment_degenerate_cases(name):
    a0, a1, b0, b1, want = SEGMENT_CASES[name]
    s, t, c_a, c_b = map(np.asarray, ss_closest1(a0, a1, b0, b1))
    d = float(ss1(a0, a1, b0, b1))
    brute, slack = brute_seg_seg(a0, a1, b0, b1)
    assert d == pytest.approx(want, abs=ATOL_EXACT)
    assert d == pytest.approx(exact_seg_seg(a0, a1, b0, b1), abs=ATOL_EXACT)
    assert brute - slack - ATOL_EXACT <= d <= brute + ATOL_EXACT
    assert 0 <= s <= 1 and 0 <= t <= 1
    np.testing.assert_allclose(c_a, a0 + s * (a1 - a0), atol=ATOL_EXACT)
    np.testing.assert_allclose(c_b, b0 + t * (b1 - b0), atol=ATOL_EXACT)
    assert np.linalg.norm(c_a - c_b) == pytest.approx(d, abs=ATOL_EXACT)


POINT_CASES = {
    # name: (p, a, b, analytic distance [m], t)
    "interior": (_Y, -_X, _X, 1.0, 0.5),
    "beyond_b": (3 * _X + _Y, -_X, _X, math.sqrt(5.0), 1.0),
    "before_a": (-2 * _X, -_X, _X, 1.0, 0.0),
    "on_segment": (0.5 * _X, -_X, _X, 0.0, 0.75),
    "on_endpoint": (_X, -_X, _X, 0.0, 1.0),
    "zero_length": (_X + _Y, _Z, _Z, math.sqrt(3.0), 0.0),
    "zero_length_on_point": (_Z, _Z, _Z, 0.0, 0.0),
}


@pytest.mark.parametrize("name", POINT_CASES)
def test_point_segment_degenerate_cases(name):
    p, a, b, want, want_t = POINT_CASES[name]
    t, c = map(np.asarray, ps_closest1(p, a, b))
    d = float(ps1(p, a, b))
    samples = a + np.linspace(0, 1, 100_001)[:, None] * (b - a)
    brute = np.linalg.norm(samples - p, axis=1).min()
    assert d == pytest.approx(want, abs=ATOL_EXACT)
    assert d == pytest.approx(exact_point_seg(p, a, b), abs=ATOL_EXACT)
    assert brute - np.linalg.norm(b - a) / 2e5 - ATOL_EXACT <= d <= brute + ATOL_EXACT
    assert t == pytest.approx(want_t, abs=ATOL_EXACT)
    np.testing.assert_allclose(c, a + t * (b - a), atol=ATOL_EXACT)


# ----------------------------------------------------------------------------- 4. gradients


def _well_conditioned_pairs(rng, n):
    """Separated (>= 5 cm), clearly non-parallel capsule pairs, where distance is smooth."""
    a0, a1, ra, b0, b1, rb = capsule_pairs(rng, 4 * n)
    da, db = a1 - a0, b1 - b0
    la, lb = np.linalg.norm(da, axis=1), np.linalg.norm(db, axis=1)
    sin = np.linalg.norm(np.cross(da, db), axis=1) / np.maximum(la * lb, 1e-300)
    ok = (np.asarray(SS(a0, a1, b0, b1)) > 0.05) & (sin > 0.1) & (la > 0.1) & (lb > 0.1)
    return [x[ok][:n] for x in (a0, a1, ra, b0, b1, rb)]


def test_check_grads_point_and_capsule_capsule():
    rng = np.random.default_rng(7)
    caps = _well_conditioned_pairs(rng, 4)
    for i in range(4):
        args = tuple(x[i] for x in caps)
        check_grads(cc1, args, order=1, modes=("fwd", "rev"))
        p = args[3] + 0.3 * _unit(rng, 1)[0]
        check_grads(pc1, (p, *args[:3]), order=1, modes=("fwd", "rev"))


def _central_differences(f, args, h=1e-6):
    """Gradient of the scalar f w.r.t. every entry of every argument, by central differences."""
    shapes = [jnp.shape(x) for x in args]
    sizes = [math.prod(s) for s in shapes]
    flat = jnp.concatenate([jnp.ravel(x) for x in args])

    def f_flat(x):
        parts = jnp.split(x, np.cumsum(sizes)[:-1])
        return f(*(q.reshape(s) for q, s in zip(parts, shapes, strict=True)))

    steps = h * jnp.eye(flat.size, dtype=flat.dtype)
    return (jax.vmap(f_flat)(flat + steps) - jax.vmap(f_flat)(flat - steps)) / (2 * h)


@pytest.mark.parametrize("fn", ["capsule_capsule", "point_capsule", "sphere_capsule"])
def test_gradients_match_central_differences(fn):
    rng = np.random.default_rng(8)
    a0, a1, ra, b0, b1, rb = _well_conditioned_pairs(rng, 200)
    if fn == "capsule_capsule":
        f, args = P.capsule_capsule_distance, (a0, a1, ra, b0, b1, rb)
    else:
        # Points >= 5 cm from segment [a0, a1]: there the distance is C1 (C2 off the end planes).
        p = b0 + 0.5 * (b1 - b0) + 0.3 * _unit(rng, len(a0))
        keep = np.asarray(PS(p, a0, a1)) > 0.05
        p, a0, a1, ra, rb = p[keep], a0[keep], a1[keep], ra[keep], rb[keep]
        if fn == "point_capsule":
            f, args = P.point_capsule_distance, (p, a0, a1, ra)
        else:
            f, args = P.sphere_capsule_distance, (p, rb, a0, a1, ra)
    grads = jax.jit(jax.vmap(jax.grad(f, argnums=tuple(range(len(args))))))(*args)
    ours = np.concatenate([np.reshape(g, (len(args[0]), -1)) for g in grads], axis=1)
    fd = jax.jit(jax.vmap(lambda *a: _central_differences(f, a)))(*args)
    err = np.abs(ours - np.asarray(fd)).max()
    assert len(args[0]) > 100
    assert err < ATOL_FD, f"max |grad - fd| = {err:.3e}"


DEGENERATE_GRAD_CASES = [k for k, v in SEGMENT_CASES.items() if v[4] == 0]
DEGENERATE_GRAD_CASES += ["zero_both_apart", "zero_b", "zero_a", "tiny_a", "near_parallel"]


def _closest(a0, a1, r, b0, b1, rb):
    return P.segment_segment_closest(a0, a1, b0, b1)


def _point(a0, a1, r, b0, b1, rb):
    return P.point_capsule_distance(a0, b0, b1, r)


def _sphere(a0, a1, r, b0, b1, rb):
    return P.sphere_capsule_distance(a0, rb, b0, b1, r)


def _norm(a0, a1, r, b0, b1, rb):
    return P.safe_norm(a0 - a0)


# Every function takes the six capsule-pair arguments; derivatives w.r.t. all of them.
_GRAD_FNS = [
    ("cc_rev", P.capsule_capsule_distance, jax.grad),
    ("cc_fwd", P.capsule_capsule_distance, jax.jacfwd),
    ("closest_rev", _closest, jax.jacrev),
    ("closest_fwd", _closest, jax.jacfwd),
    ("pc_rev", _point, jax.grad),
    ("pc_fwd", _point, jax.jacfwd),
    ("sc_rev", _sphere, jax.grad),
    ("norm_rev", _norm, jax.grad),
]
DEGENERATE_GRADS = jax.jit(
    jax.vmap(lambda *args: {name: d(f, (0, 1, 2, 3, 4, 5))(*args) for name, f, d in _GRAD_FNS})
)
# Found by fuzzing: a shared endpoint with a short, nearly parallel second segment, where plain
# autodiff of the parameter ratio formed den**-2 -> inf and then inf * 0 = NaN (exact values).
FUZZ_CASES = {
    "fuzz_f32": [
        [0.016376474872231483, -0.018211940303444862, 0.013204405084252357],
        [0.1801479458808899, 1.2144767045974731, 0.3129982352256775],
        [0.016376474872231483, -0.018211940303444862, 0.013204405084252357],
        [0.01637687161564827, -0.018208950757980347, 0.013205132447183132],
    ],
    "fuzz_f64": [
        [-2.629391674457569e-31, 1.3281773063569152e-31, -3.8067485593471377e-32],
        [-3.065632675171718e-31, -8.818272027077081e-32, -4.3122702834133463e-32],
        [-2.629391674457569e-31, 1.3281773063569152e-31, -3.8067485593471377e-32],
        [-2.6293916744575737e-31, 1.328177306356886e-31, -3.806748559347151e-32],
    ],
}


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_gradients_finite_at_degenerate_configurations(dtype):
    # Zero distance (crossing, touching, identical, point on segment) and zero-length segments:
    # a plain norm or an unguarded division gives NaN here.
    cases = {k: SEGMENT_CASES[k][:4] for k in DEGENERATE_GRAD_CASES} | FUZZ_CASES
    a0, a1, b0, b1 = (np.array([c[i] for c in cases.values()], dtype) for i in range(4))
    r = np.full(len(a0), 0.1, dtype)
    bad = []
    for name, out in DEGENERATE_GRADS(a0, a1, r, b0, b1, r).items():
        finite = np.ones(len(a0), bool)
        for leaf in jax.tree_util.tree_leaves(out):
            finite &= np.isfinite(np.asarray(leaf)).reshape(len(a0), -1).all(axis=1)
        bad += [(name, list(cases)[i]) for i in np.flatnonzero(~finite)]
    assert not bad, f"non-finite gradients: {bad}"


def test_gradient_values_at_zero_distance_and_zero_length():
    # On the segment the unsigned distance has a kink; safe_norm picks the zero subgradient.
    g_on = jax.grad(P.point_segment_distance)(0.5 * _X, -_X, _X)
    np.testing.assert_array_equal(np.asarray(g_on), 0.0)
    # Zero-length segment: distance to a point, gradient the unit vector away from it.
    g_p, g_a = jax.grad(P.point_segment_distance, (0, 1))(_X + _Y, _Z, _Z)
    u = (_X + _Y - _Z) / math.sqrt(3.0)
    np.testing.assert_allclose(np.asarray(g_p), u, atol=ATOL_EXACT)
    np.testing.assert_allclose(np.asarray(g_a), -u, atol=ATOL_EXACT)
    g_cc = jax.grad(P.capsule_capsule_distance, (0, 3))(_O, _O, 0.1, _X + _Y, _X + _Y, 0.1)
    u = (_X + _Y) / math.sqrt(2.0)
    np.testing.assert_allclose(np.asarray(g_cc[0]), -u, atol=ATOL_EXACT)
    np.testing.assert_allclose(np.asarray(g_cc[1]), u, atol=ATOL_EXACT)


# ----------------------------------------------------------------------------- 5. properties

_coord = st.floats(-2, 2, allow_nan=False, allow_infinity=False)
_vec = hnp.arrays(np.float64, (3,), elements=_coord)
_radius = st.floats(0, 0.5)


@st.composite
def segment_pairs(draw):
    """Two segments, often in a degenerate relation: parallel, collinear, equal, zero-length."""
    a0, a1, b0 = draw(_vec), draw(_vec), draw(_vec)
    mode = draw(st.sampled_from(["free", "parallel", "collinear", "equal", "zero_a", "zero_b"]))
    k = draw(st.floats(-2, 2))
    b1 = draw(_vec)
    if mode == "parallel":
        b1 = b0 + k * (a1 - a0)
    elif mode == "collinear":
        b0, b1 = a0 + k * (a1 - a0), a0 + draw(st.floats(-2, 2)) * (a1 - a0)
    elif mode == "equal":
        b0, b1 = (a0, a1) if k > 0 else (a1, a0)
    elif mode == "zero_a":
        a1 = a0.copy()
    elif mode == "zero_b":
        b1 = b0.copy()
    return a0, a1, b0, b1


def _scalar(x):
    return float(np.asarray(x))


@settings(max_examples=200, deadline=None)
@given(segment_pairs(), _radius, _radius)
def test_property_symmetry(seg, ra, rb):
    a0, a1, b0, b1 = seg
    d = _scalar(cc1(a0, a1, ra, b0, b1, rb))
    for args in [
        (b0, b1, rb, a0, a1, ra),
        (a1, a0, ra, b0, b1, rb),
        (a0, a1, ra, b1, b0, rb),
        (b1, b0, rb, a1, a0, ra),
    ]:
        assert _scalar(cc1(*args)) == pytest.approx(d, abs=ATOL_EXACT)


@settings(max_examples=200, deadline=None)
@given(segment_pairs(), _radius, _radius, _vec, _radius)
def test_property_bounds(seg, ra, rb, p, r):
    a0, a1, b0, b1 = seg
    d_seg = _scalar(ss1(a0, a1, b0, b1))
    assert d_seg >= 0
    assert _scalar(cc1(a0, a1, ra, b0, b1, rb)) >= -(ra + rb)
    assert _scalar(cc1(a0, a1, ra, b0, b1, rb)) == pytest.approx(d_seg - ra - rb, abs=ATOL_EXACT)
    assert _scalar(pc1(p, a0, a1, r)) >= -r
    assert _scalar(sc1(p, rb, a0, a1, r)) >= -(rb + r)


_quat = hnp.arrays(np.float64, (4,), elements=st.floats(-1, 1))


@settings(max_examples=200, deadline=None)
@given(segment_pairs(), _radius, _radius, _quat, _vec)
def test_property_rigid_invariance(seg, ra, rb, q, shift):
    assume(np.linalg.norm(q) > 0.1)
    rot = _quat_to_rot(q / np.linalg.norm(q))
    moved = [rot @ x + shift for x in seg]
    d = _scalar(cc1(seg[0], seg[1], ra, seg[2], seg[3], rb))
    d_moved = _scalar(cc1(moved[0], moved[1], ra, moved[2], moved[3], rb))
    # Distance is 2-Lipschitz in the endpoints, so rounding the moved points (|x| <= ~6 m) moves
    # it by ~1e-15 m.
    assert d_moved == pytest.approx(d, abs=ATOL_EXACT)


@settings(max_examples=200, deadline=None)
@given(segment_pairs())
def test_property_closest_points(seg):
    a0, a1, b0, b1 = seg
    s, t, c_a, c_b = (np.asarray(x) for x in ss_closest1(a0, a1, b0, b1))
    d = _scalar(ss1(a0, a1, b0, b1))
    assert 0 <= s <= 1 and 0 <= t <= 1
    assert _scalar(ps1(c_a, a0, a1)) <= ATOL_EXACT
    assert _scalar(ps1(c_b, b0, b1)) <= ATOL_EXACT
    assert np.linalg.norm(c_a - c_b) == pytest.approx(d, abs=ATOL_EXACT)
    assert d == pytest.approx(exact_seg_seg(a0, a1, b0, b1), abs=ATOL_EXACT)
    for p, (x0, x1) in [(a0, (b0, b1)), (a1, (b0, b1)), (b0, (a0, a1)), (b1, (a0, a1))]:
        assert d <= _scalar(ps1(p, x0, x1)) + ATOL_EXACT


@settings(max_examples=200, deadline=None)
@given(_vec, _vec, _vec, st.booleans())
def test_property_point_segment(p, a, b, zero_length):
    if zero_length:
        b = a.copy()
    t, c = (np.asarray(x) for x in ps_closest1(p, a, b))
    d = _scalar(ps1(p, a, b))
    assert 0 <= t <= 1
    assert d <= np.linalg.norm(p - a) + ATOL_EXACT
    assert d <= np.linalg.norm(p - b) + ATOL_EXACT
    assert np.linalg.norm(p - c) == pytest.approx(d, abs=ATOL_EXACT)
    assert d == pytest.approx(exact_point_seg(p, a, b), abs=ATOL_EXACT)


# ----------------------------------------------------------------------------- 6. float32


def test_float32_agrees_with_float64(cc_parity, sc_parity):
    cc_args, sc_args = cc_parity[0], sc_parity[0]
    cc32 = [np.asarray(x, np.float32) for x in cc_args]
    sc32 = [np.asarray(x, np.float32) for x in sc_args]
    # Compare on the float32-rounded inputs, so only the arithmetic differs.
    out = {
        "cc": (CC(*cc32), CC(*(x.astype(np.float64) for x in cc32))),
        "sc": (SC(*sc32), SC(*(x.astype(np.float64) for x in sc32))),
        "pc": (PC(*sc32[:1], *sc32[2:]), PC(*(x.astype(np.float64) for x in sc32[:1] + sc32[2:]))),
    }
    for name, (d32, d64) in out.items():
        assert d32.dtype == jnp.float32 and d64.dtype == jnp.float64, name
        err = np.abs(np.asarray(d32, np.float64) - np.asarray(d64)).max()
        assert err < ATOL_F32, f"{name}: max |f32 - f64| = {err:.3e} m"


def test_float32_gradients_agree_with_float64():
    rng = np.random.default_rng(9)
    args = _well_conditioned_pairs(rng, 500)
    grad = jax.jit(jax.vmap(jax.grad(P.capsule_capsule_distance, argnums=(0, 1, 3, 4))))
    g32 = grad(*(np.asarray(x, np.float32) for x in args))
    g64 = grad(*(np.asarray(x, np.float32).astype(np.float64) for x in args))
    err = max(
        np.abs(np.asarray(a, np.float64) - np.asarray(b)).max()
        for a, b in zip(g32, g64, strict=True)
    )
    assert all(g.dtype == jnp.float32 for g in g32)
    assert err < ATOL_F32_GRAD, f"max |grad f32 - grad f64| = {err:.3e}"


# ----------------------------------------------------------------------------- 7. jit / vmap


def test_vmap_matches_python_loop_and_jit_matches_eager():
    cases = [SEGMENT_CASES[k][:4] for k in list(SEGMENT_CASES)[::3]]
    a0, a1, b0, b1 = (np.stack(x) for x in zip(*cases, strict=True))
    r = np.linspace(0.01, 0.1, len(a0))
    batched = np.asarray(CC(a0, a1, r, b0, b1, r))
    closest = [np.asarray(x) for x in SS_CLOSEST(a0, a1, b0, b1)]
    pc = np.asarray(PC(a0, b0, b1, r))
    for i in range(len(a0)):
        eager = P.capsule_capsule_distance(a0[i], a1[i], r[i], b0[i], b1[i], r[i])
        jitted = cc1(a0[i], a1[i], r[i], b0[i], b1[i], r[i])
        assert float(eager) == pytest.approx(batched[i], abs=ATOL_EXEC)
        assert float(jitted) == pytest.approx(float(eager), abs=ATOL_EXEC)
        for got, want in zip(
            P.segment_segment_closest(a0[i], a1[i], b0[i], b1[i]), closest, strict=True
        ):
            np.testing.assert_allclose(np.asarray(got), want[i], atol=ATOL_EXEC)
        assert float(P.point_capsule_distance(a0[i], b0[i], b1[i], r[i])) == pytest.approx(
            pc[i], abs=ATOL_EXEC
        )


def test_safe_norm():
    x = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(np.asarray(P.safe_norm(x)), [5.0, 0.0])
    assert P.safe_norm(x, axis=0, keepdims=True).shape == (1, 3)
    np.testing.assert_array_equal(np.asarray(jax.grad(P.safe_norm)(np.zeros(3))), 0.0)
    np.testing.assert_allclose(np.asarray(jax.grad(P.safe_norm)(x[0])), [0.6, 0.8, 0.0])
