"""Exact distances between points, segments, spheres and capsules, in pure JAX.

Every function takes one instance ((3,) vectors in a common frame [m], scalar radii [m]); batch
with `jax.vmap` at the call site. Computations run in the dtype of the inputs (float32 or float64)
and are safe under jit, vmap and grad: no Python branching on values, and no NaN in values or
gradients at zero distance, for zero-length segments or for parallel segments.

Gradients stay finite because every division is `num / where(ok, den, 1)` behind a
`where(ok, ...)` ("double where"), so the branch not taken cannot leak inf * 0 = NaN, and because
the parameter ratios carry a custom JVP that never forms den**-2 (see `_unit_ratio_jvp`).

A capsule is the set of points within radius r of the segment [a, b]; signed distances are
negative on overlap, with penetration depth -d.
"""

import jax
import jax.numpy as jnp

__all__ = [
    "capsule_capsule_distance",
    "closest_point_on_segment",
    "point_capsule_distance",
    "point_segment_distance",
    "safe_norm",
    "segment_segment_closest",
    "segment_segment_distance",
    "sphere_capsule_distance",
]


def _as_float(*xs):
    # The weak Python float promotes ints to the default float and leaves float32/64 unchanged.
    dtype = jnp.result_type(*xs, 1.0)
    return dtype, tuple(jnp.asarray(x, dtype) for x in xs)


def _dot(u, v):
    """u . v over the last axis (3): three products, not a dot_general. Under vmap XLA then
    vectorises the batch instead of reducing an innermost axis of 3 (the capsule pair matrix
    of a batch of configurations: ~2.7x faster on a CPU), and no matmul precision applies."""
    return u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1] + u[..., 2] * v[..., 2]


def _cross(u, v):
    """u x v over the last axis (3), component-wise as `_dot`."""
    x = u[..., 1] * v[..., 2] - u[..., 2] * v[..., 1]
    y = u[..., 2] * v[..., 0] - u[..., 0] * v[..., 2]
    z = u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
    return jnp.stack([x, y, z], axis=-1)


def _floor(dtype):
    # Smallest denominator a taken branch divides by; keeps derivatives (~1 / den) finite.
    return jnp.sqrt(jnp.finfo(dtype).tiny)


@jax.custom_jvp
def _unit_ratio(num, den, ok):
    """clip(num / den, 0, 1) where ok (den > 0 there), else 0."""
    den = jnp.where(ok, den, 1)
    return jnp.where(ok, jnp.clip(num, 0, den) / den, 0)


@_unit_ratio.defjvp
def _unit_ratio_jvp(primals, tangents):
    # Autodiff of num / den forms num * den**-2, which overflows float32 for den ~ 1e-19 (tiny
    # segments, near-parallel lines) even when the derivative itself is moderate; the quotient
    # rule written as (num' - q den') / den with q in [0, 1] never forms den**-2.
    num, den, ok = primals
    num_dot, den_dot, _ = tangents
    q = _unit_ratio(num, den, ok)
    active = ok & (num > 0) & (num < den)
    q_dot = jnp.where(active, (num_dot - q * den_dot) / jnp.where(active, den, 1), 0)
    return q, q_dot


def safe_norm(x, axis=-1, keepdims=False):
    """Euclidean norm whose gradient is 0 (not NaN) at the origin.

    Args:
      x: array of any shape, e.g. (3,) or (N, 3).
      axis: axis reduced over.
      keepdims: keep the reduced axis with size 1.

    Returns:
      The norm, x's shape without `axis` (or with size 1 there if `keepdims`), in x's units.
    """
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    nonzero = sq > 0
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1)), 0)


def closest_point_on_segment(p, a, b):
    """Closest point to p on the segment [a, b].

    Args:
      p: (3,) query point [m].
      a, b: (3,) segment endpoints [m], same frame as p.

    Returns:
      t: () segment parameter in [0, 1]; 0 for a zero-length segment (a == b).
      c: (3,) closest point a + t (b - a) [m].
    """
    dtype, (p, a, b) = _as_float(p, a, b)
    d = b - a
    dd = _dot(d, d)
    t = _unit_ratio(_dot(p - a, d), dd, dd > _floor(dtype))
    return t, a + t * d


def point_segment_distance(p, a, b):
    """Unsigned distance [m], shape (), from point p (3,) to segment [a, b] ((3,) each)."""
    _, c = closest_point_on_segment(p, a, b)
    return safe_norm(p - c)


def segment_segment_closest(a0, a1, b0, b1):
    """Closest points between the segments [a0, a1] and [b0, b1].

    Ericson, Real-Time Collision Detection (2005), Sec. 5.1.9: solve the two infinite lines,
    clamp s, project to get t, clamp t and project back to get s. The branches (degenerate
    segments, parallel lines) are merged with `jnp.where`.

    Args:
      a0, a1: (3,) endpoints of segment A [m].
      b0, b1: (3,) endpoints of segment B [m], same frame.

    Returns:
      s: () parameter on A in [0, 1].
      t: () parameter on B in [0, 1].
      c_a: (3,) point a0 + s (a1 - a0) [m].
      c_b: (3,) point b0 + t (b1 - b0) [m].
      For parallel segments the closest pair is not unique; one valid pair is returned.
    """
    dtype, (a0, a1, b0, b1) = _as_float(a0, a1, b0, b1)
    eps2 = jnp.finfo(dtype).eps ** 2
    floor = _floor(dtype)
    d1, d2, r = a1 - a0, b1 - b0, a0 - b0
    a, e = _dot(d1, d1), _dot(d2, d2)
    b, c, f = _dot(d1, d2), _dot(d1, r), _dot(d2, r)
    # A segment shorter than eps times the problem scale is a point to working precision, so
    # treating it as one costs at most one rounding error (eps alone, not eps**2, would cost
    # sqrt(eps) relative: 3e-4 in float32).
    scale2 = a + e + _dot(r, r)
    ok1 = a > jnp.maximum(eps2 * scale2, floor)
    ok2 = e > jnp.maximum(eps2 * scale2, floor)
    # |d1 x d2|^2 instead of a*e - b^2: the latter cancels catastrophically near parallel and
    # only resolves sin(angle) down to sqrt(eps); the cross product resolves it down to eps.
    n = _cross(d1, d2)
    nn = _dot(n, n)
    skew = ok1 & ok2 & (nn > jnp.maximum(eps2 * a * e, floor))
    # Line-line parameter; for (near-)parallel lines any start works, so take s = 0.
    s = _unit_ratio(_dot(_cross(d2, r), n), nn, skew)
    t = _unit_ratio(b * s + f, e, ok2)
    s = _unit_ratio(b * t - c, a, ok1)
    return s, t, a0 + s * d1, b0 + t * d2


def segment_segment_distance(a0, a1, b0, b1):
    """Unsigned distance [m], shape (), between segments [a0, a1] and [b0, b1] ((3,) each).

    The gradient is the envelope (Danskin) gradient: (s, t) minimise over a fixed box, so their
    own derivatives do not contribute, and stopping them drops the ill-conditioned ~1/|d1 x d2|^2
    terms near parallel segments. First derivatives are exact; second derivatives are not.
    """
    _, (a0, a1, b0, b1) = _as_float(a0, a1, b0, b1)
    s, t = jax.lax.stop_gradient(segment_segment_closest(a0, a1, b0, b1)[:2])
    return safe_norm(a0 + s * (a1 - a0) - b0 - t * (b1 - b0))


def point_capsule_distance(p, a, b, r):
    """Signed distance [m], shape (), from point p (3,) to the capsule ([a, b], radius r [m])."""
    return point_segment_distance(p, a, b) - r


def sphere_capsule_distance(c, rs, a, b, r):
    """Signed distance [m], shape (), between sphere (centre c (3,), radius rs) and capsule.

    The capsule is segment [a, b] ((3,) each) with radius r; all in one frame [m].
    """
    return point_segment_distance(c, a, b) - rs - r


def capsule_capsule_distance(a0, a1, ra, b0, b1, rb):
    """Signed distance [m], shape (), between capsules ([a0, a1], ra) and ([b0, b1], rb).

    Exact also on overlap: the Minkowski difference is a parallelogram swept by a ball of radius
    ra + rb, so the translational penetration depth is ra + rb - segment distance.
    """
    return segment_segment_distance(a0, a1, b0, b1) - ra - rb
