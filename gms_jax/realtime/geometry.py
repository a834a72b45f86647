"""Point-to-segment and point-to-capsule distances for many points at once, in numpy.

One point against one segment is the formula of `gms_jax.geometry.point_segment_distance`
(closest parameter t = clip((p - a) . d / |d|^2, 0, 1), t = 0 for a zero-length segment),
arranged so that the S x N work is one matrix product and a few elementwise passes:
with the point features X = [p, |p|^2, 1] (5,),

    |p - a|^2   = [-2 a, 1, |a|^2] . X,        (p - a) . d = [d, 0, -a . d] . X,
    |p - a - t d|^2 = |p - a|^2 - t (2 (p - a) . d - t |d|^2).

Arrays are laid out (segments, points) so reductions over the segments run along the leading
axis (contiguous, vectorised). In float64 the expansion costs ~1e-16 m^2 of cancellation, in
float32 (`Segments.astype`, the real-time filter's default) ~1e-7 m^2 for points within ~1 m
of the origin: ~1 um on a distance of a few cm.

`capsule_pair_distances` gives the signed distance of every left-right capsule pair (the self
network's pair labels), which decides the pairs a pairwise self network runs on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_FLOOR = np.sqrt(np.finfo(np.float64).tiny)  # zero-length threshold of the JAX primitive


def point_features(points_t: np.ndarray, dtype=np.float64) -> np.ndarray:
    """(5, N) features [p, |p|^2, 1] of points given transposed, (3, N), in `dtype`."""
    X = np.empty((5, points_t.shape[1]), dtype)
    X[:3] = points_t
    x, y, z = points_t
    X[3] = x * x + y * y + z * z
    X[4] = 1.0
    return X


@dataclass(frozen=True)
class Segments:
    """S segments prepared for `sq_distances`."""

    coeffs: np.ndarray  # (2S, 5): rows of |p - a|^2, then of (p - a) . d
    dd: np.ndarray  # (S, 1) |d|^2
    inv_dd: np.ndarray  # (S, 1) 1 / |d|^2, 0 for zero length

    @classmethod
    def of(cls, a: np.ndarray, b: np.ndarray) -> Segments:
        """From endpoints a, b (..., 3)."""
        a, b = a.reshape(-1, 3), b.reshape(-1, 3)
        d = b - a
        s = a.shape[0]
        dd = np.einsum("sx,sx->s", d, d)
        coeffs = np.zeros((2 * s, 5))
        coeffs[:s, :3] = -2.0 * a
        coeffs[:s, 3] = 1.0
        coeffs[:s, 4] = np.einsum("sx,sx->s", a, a)
        coeffs[s:, :3] = d
        coeffs[s:, 4] = -np.einsum("sx,sx->s", a, d)
        ok = dd > _FLOOR
        inv = np.where(ok, 1.0 / np.where(ok, dd, 1.0), 0.0)
        return cls(coeffs, dd[:, None], inv[:, None])

    def astype(self, dtype) -> Segments:
        """The same segments in `dtype` (float32 halves the passes' memory traffic). A segment
        too short for 1 / |d|^2 in `dtype` (|d|^2 at most the square root of its smallest
        normal number: ~1e-19 m^2 in float32) counts as zero-length there (t = 0), off by at
        most its length (~3e-10 m)."""
        ok = self.dd > np.sqrt(np.finfo(dtype).tiny)
        inv = np.where(ok, self.inv_dd, 0.0)
        return Segments(self.coeffs.astype(dtype), self.dd.astype(dtype),
                        inv.astype(dtype))  # fmt: skip

    def sq_distances(self, X: np.ndarray) -> np.ndarray:
        """Squared distances (S, N) [m^2] to the points with features X (5, N)."""
        s = self.dd.shape[0]
        Y = self.coeffs @ X
        pp, pad = Y[:s], Y[s:]
        t = np.minimum(np.maximum(pad * self.inv_dd, 0.0), 1.0)
        sq = pp - t * (2.0 * pad - t * self.dd)
        return np.maximum(sq, 0.0, out=sq)


def in_box(points_t: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(N,) bool: finite points (3, N) inside the box [lo, hi] (3,) each."""
    x, y, z = points_t
    return (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1]) & (z >= lo[2]) & (z <= hi[2])


def bounding_box(a: np.ndarray, b: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box (lo, hi) (3,) containing every point within `margin` of the segments."""
    ends = np.concatenate([a.reshape(-1, 3), b.reshape(-1, 3)])
    return ends.min(axis=0) - margin, ends.max(axis=0) + margin


def capsule_pair_distances(a: np.ndarray, b: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Signed distances (n, n) [m] of every left capsule i (rows) and right capsule j, from the
    world endpoints a, b (2, n, 3) and radii (2, n): the distance of their segments minus both
    radii, by the formula of `gms_jax.geometry.segment_segment_closest` (Ericson's: the lines'
    closest parameter s, clamped; t from s, clamped; s again from t, clamped; a segment shorter
    than eps times the problem's scale is a point, near-parallel lines start from s = 0)."""
    eps2, floor = np.finfo(np.float64).eps ** 2, _FLOOR
    a0, a1 = a[0][:, None], b[0][:, None]  # (n, 1, 3): left
    b0, b1 = a[1][None], b[1][None]  # (1, n, 3): right
    d1, d2, r = a1 - a0, b1 - b0, a0 - b0

    def dot(x, y):
        return np.einsum("...i,...i->...", x, y)

    aa, ee, bd, c, f = dot(d1, d1), dot(d2, d2), dot(d1, d2), dot(d1, r), dot(d2, r)
    scale2 = aa + ee + dot(r, r)
    ok1 = aa > np.maximum(eps2 * scale2, floor)
    ok2 = ee > np.maximum(eps2 * scale2, floor)
    n = np.cross(d1, d2)
    nn = dot(n, n)
    skew = ok1 & ok2 & (nn > np.maximum(eps2 * aa * ee, floor))

    def unit_ratio(num, den, ok):
        den = np.where(ok, den, 1.0)
        return np.where(ok, np.clip(num, 0.0, den) / den, 0.0)

    s = unit_ratio(dot(np.cross(d2, r), n), nn, skew)
    t = unit_ratio(bd * s + f, ee, ok2)
    s = unit_ratio(bd * t - c, aa, ok1)
    gap = r + s[..., None] * d1 - t[..., None] * d2
    return np.sqrt(dot(gap, gap)) - radius[0][:, None] - radius[1][None, :]
