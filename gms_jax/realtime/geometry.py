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

`capsule_pair_bounds` bounds the distance of every left-right capsule pair from the squared
distances between their endpoints alone (which the self network's features already hold).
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


def capsule_pair_bounds(sq: np.ndarray, half: np.ndarray, radius: np.ndarray):
    """Lower and upper bounds (n, n) [m] on the signed distance of left capsule i and right
    capsule j, from the squared distances sq (2n, 2n) [m^2] between their endpoints (rows: the
    left arm's, columns: the right arm's; a of all n capsules, then b), the half-lengths
    (2, n) [m] and radii (2, n) [m] of both arms' capsules.

    Upper: the nearer endpoint pair's distance minus both radii (the segments are no farther
    apart than any two of their points). Lower: the midpoints' distance minus both half-lengths
    and radii (each segment lies within its half-length of its midpoint). With endpoints
    m +- u and m' +- v, the four squared endpoint distances |m - m' +- u -+ v|^2 sum to
    4 |m - m'|^2 + 4 |u|^2 + 4 |v|^2 (the cross terms cancel), so the midpoints' distance needs
    no positions."""
    n = half.shape[1]
    aa, ab, ba, bb = sq[:n, :n], sq[:n, n:], sq[n:, :n], sq[n:, n:]
    h2 = half * half
    mid_sq = 0.25 * (aa + ab + ba + bb) - h2[0][:, None] - h2[1][None, :]
    mid = np.sqrt(np.maximum(mid_sq, 0.0))
    radii = radius[0][:, None] + radius[1][None, :]
    lower = mid - half[0][:, None] - half[1][None, :] - radii
    nearest = np.minimum(np.minimum(aa, ab), np.minimum(ba, bb))
    upper = np.sqrt(np.maximum(nearest, 0.0)) - radii
    return lower, upper
