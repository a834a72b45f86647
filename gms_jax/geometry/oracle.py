"""Exact ("oracle") distances of the dual arm: the ground truth the networks approximate.

`d_env`: per arm, the minimum signed distance from the arm's capsules to a point cloud, with
the closest pair and the gradient with respect to q. `d_self`: the minimum signed distance
between the two arms' capsules, with its gradient. Distances in metres, negative inside.

Gradients use the envelope theorem: at the minimising pair (and segment parameter), the
derivative of the distance is that of the pair's distance with the closest points held fixed
on their links, i.e. -n . v(point), with n the unit normal between the closest axis points and
v the point's linear Jacobian. This is what autodiff of the min gives, at the cost of one
Jacobian instead of a backward pass over every pair (tests compare with finite differences).
"""

from __future__ import annotations

from typing import Protocol

import jax
import jax.numpy as jnp
from flax import struct

from gms_jax import constants as C
from gms_jax.geometry.primitives import (
    capsule_capsule_distance,
    closest_point_on_segment,
    point_capsule_distance,
    safe_norm,
    segment_segment_closest,
)
from gms_jax.robot.kinematics import (
    Capsules,
    arm_capsules,
    arm_fk,
    arm_point_jacobian,
    capsules_world,
    check_q,
)
from gms_jax.robot.model import ArmModel, DualArm

_NO_INDEX = -1


@struct.dataclass
class EnvDistance:
    """Arm-to-cloud minimum distances, one row per arm (left, right).

    Attributes:
        d: (2,) signed minimum distance [m]; +inf when the cloud has no valid point.
        grad_q: (2, 14) gradient of d[arm] w.r.t. q (zero outside the arm's own joints;
            all zero when d is +inf).
        p_robot: (2, 3) closest point on the arm's surface, world [m].
        p_obstacle: (2, 3) the closest cloud point, world [m].
        capsule: (2,) int32 index into `constants.CAPSULES` (-1 when none).
        link: (2,) int32 frame index 0..8 of that capsule (-1 when none).
        point: (2,) int32 index into the cloud (-1 when none).
    """

    d: jax.Array
    grad_q: jax.Array
    p_robot: jax.Array
    p_obstacle: jax.Array
    capsule: jax.Array
    link: jax.Array
    point: jax.Array


@struct.dataclass
class SelfDistance:
    """Arm-to-arm minimum distance.

    Attributes:
        d: () signed minimum distance between the arms' capsules [m].
        grad_q: (14,) gradient of d w.r.t. q.
        p_left, p_right: (3,) closest surface points on each arm, world [m].
        capsule: (2,) int32 capsule index on the left and on the right arm.
    """

    d: jax.Array
    grad_q: jax.Array
    p_left: jax.Array
    p_right: jax.Array
    capsule: jax.Array


def check_cloud(points: jax.Array, mask: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Validates a cloud and folds non-finite points into the mask.

    Args:
        points: (N, 3) world frame [m], N >= 1 (static shape; pad and mask).
        mask: (N,) bool, True for valid points; None means all valid.

    Returns:
        (points with invalid rows replaced by 0, valid mask (N,)).
    """
    points = jnp.asarray(points)
    if points.ndim != 2 or points.shape[-1] != 3 or points.shape[0] < 1:
        raise ValueError(f"points must have shape (N, 3) with N >= 1, got {points.shape}")
    if not jnp.issubdtype(points.dtype, jnp.floating):
        raise ValueError(f"points must be a floating array, got dtype {points.dtype}")
    if mask is None:
        mask = jnp.ones(points.shape[0], bool)
    mask = jnp.asarray(mask)
    if mask.shape != points.shape[:1] or mask.dtype != jnp.bool_:
        raise ValueError(
            f"mask must be a bool array of shape ({points.shape[0]},), "
            f"got {mask.dtype} {mask.shape}"
        )
    valid = mask & jnp.all(jnp.isfinite(points), axis=-1)
    return jnp.where(valid[:, None], points, 0.0), valid


def arm_point_distances(arm: ArmModel, q: jax.Array, points: jax.Array) -> jax.Array:
    """Signed distances (12, N) [m] from each capsule of one arm (q: (7,)) to points (N, 3)."""
    caps = arm_capsules(arm, arm_fk(arm, q))
    per_capsule = jax.vmap(point_capsule_distance, in_axes=(None, 0, 0, 0))
    return jax.vmap(per_capsule, in_axes=(0, None, None, None))(
        points, caps.a, caps.b, caps.radius
    ).T


def env_labels(robot: DualArm, q: jax.Array, points: jax.Array) -> jax.Array:
    """Exact per-arm minimum distance to every point: (2, N) [m]. The d_env training label."""
    dist = jax.vmap(arm_point_distances, in_axes=(0, 0, None))
    return dist(robot.arms, check_q(q).reshape(2, -1), points).min(axis=1)


def per_link_min(capsule_frame, dist: jax.Array) -> jax.Array:
    """Per-capsule distances (..., 12, N) -> per-link minima (..., 9, N) over each link's
    capsules (capsule_frame: the static frame index of each capsule)."""
    onehot = jnp.asarray(capsule_frame)[:, None] == jnp.arange(C.N_FRAMES)[None]  # (12, 9)
    return jnp.where(onehot[..., None], dist[..., :, None, :], jnp.inf).min(axis=-3)


def env_link_labels(robot: DualArm, q: jax.Array, points: jax.Array) -> jax.Array:
    """Exact per-link minimum distances (2, 9, N) [m] (a link's min over its capsules)."""
    dist = jax.vmap(arm_point_distances, in_axes=(0, 0, None))(
        robot.arms, check_q(q).reshape(2, -1), points
    )
    return per_link_min(robot.arms.capsule_frame, dist)


def _capsule_point_pair(arm: ArmModel, frames, caps: Capsules, k, p):
    """Normal, closest axis point and d-gradient (7,) of capsule k of one arm w.r.t. point p."""
    _, c_axis = closest_point_on_segment(p, caps.a[k], caps.b[k])
    offset = p - c_axis
    normal = offset / jnp.maximum(safe_norm(offset), jnp.finfo(p.dtype).tiny)
    frame = jnp.asarray(arm.capsule_frame)[k]
    # Jacobian of the closest axis point held on its frame (envelope theorem, module docstring).
    grad = -normal @ arm_point_jacobian(arm, frames, c_axis, frame)[:3]
    return normal, c_axis, grad


def _arm_cloud_distances(arm: ArmModel, q, points, valid):
    frames = arm_fk(arm, q)
    caps = arm_capsules(arm, frames)
    per_capsule = jax.vmap(point_capsule_distance, in_axes=(None, 0, 0, 0))
    dist = jax.vmap(per_capsule, in_axes=(0, None, None, None))(points, caps.a, caps.b, caps.radius)
    return frames, caps, jnp.where(valid[:, None], dist, jnp.inf)  # (N, 12)


def _arm_env(arm: ArmModel, q: jax.Array, points: jax.Array, valid: jax.Array, smooth):
    frames, caps, dist = _arm_cloud_distances(arm, q, points, valid)
    flat = jnp.argmin(dist)
    n, k = jnp.unravel_index(flat, dist.shape)
    d = dist[n, k]
    any_valid = jnp.any(valid)
    p = points[n]
    normal, c_axis, grad = _capsule_point_pair(arm, frames, caps, k, p)
    frame = jnp.asarray(arm.capsule_frame)[k]
    if smooth is not None:
        d, grad = _smooth_env(arm, q, points, valid, smooth)
    return EnvDistance(
        d=jnp.where(any_valid, d, jnp.inf),
        grad_q=jnp.where(any_valid, grad, 0.0),
        p_robot=c_axis + normal * caps.radius[k],
        p_obstacle=p,
        capsule=jnp.where(any_valid, k, _NO_INDEX).astype(jnp.int32),
        link=jnp.where(any_valid, frame, _NO_INDEX).astype(jnp.int32),
        point=jnp.where(any_valid, n, _NO_INDEX).astype(jnp.int32),
    )


def _arm_env_rows(arm: ArmModel, q, points, valid, k: int, opposed: bool = False):
    """The k capsules of one arm closest to the cloud: distances (k,), gradients (k, 7);
    with `opposed`, (2k,) and (2k, 7): then for each of the k capsules its nearest point on
    the other side (see `d_env_rows`)."""
    frames, caps, dist = _arm_cloud_distances(arm, q, points, valid)
    per_capsule = dist.min(axis=0)  # (12,)
    neg, idx = jax.lax.top_k(-per_capsule, k)
    nearest = jnp.argmin(dist[:, idx], axis=0)  # (k,) closest point of each chosen capsule
    pair = jax.vmap(lambda c, n: _capsule_point_pair(arm, frames, caps, c, points[n]))
    normal, _, grad = pair(idx, nearest)
    d = -neg
    if opposed:

        def other_side(c, n):
            axis = jax.vmap(closest_point_on_segment, in_axes=(0, None, None))
            _, c_axis = axis(points, caps.a[c], caps.b[c])
            behind = (points - c_axis) @ n < 0  # the half-space opposite the nearest point
            d_c = jnp.where(behind, dist[:, c], jnp.inf)
            j = jnp.argmin(d_c)
            return d_c[j], j

        d_opp, j_opp = jax.vmap(other_side)(idx, normal)
        _, _, g_opp = pair(idx, j_opp)
        d, grad = jnp.concatenate([d, d_opp]), jnp.concatenate([grad, g_opp])
    return d, jnp.where(jnp.isfinite(d)[:, None], grad, 0.0)


def _smooth_env(arm, q, points, valid, temperature):
    """Soft minimum -t log sum exp(-d / t) over valid pairs, and its autodiff gradient."""

    def soft(q):
        dist = arm_point_distances(arm, q, points)
        dist = jnp.where(valid[None], dist, jnp.inf)
        return -temperature * jax.nn.logsumexp(-dist / temperature)

    return jax.value_and_grad(soft)(q)


def d_env(
    robot: DualArm,
    q: jax.Array,
    points: jax.Array,
    mask: jax.Array | None = None,
    *,
    smooth: float | None = None,
) -> EnvDistance:
    """Minimum signed distance from each arm to a point cloud, with gradient w.r.t. q.

    Args:
        robot: the dual arm.
        q: (14,) joint angles [rad].
        points: (N, 3) cloud, world frame [m]; static N, invalid rows masked.
        mask: (N,) bool valid points (None: all). NaN/inf points count as invalid.
        smooth: None for the true minimum (default); a temperature [m] for a soft minimum
            (then `capsule`, `point` and the closest points still describe the hard minimum).

    Returns:
        `EnvDistance`; with no valid point, d = +inf and grad_q = 0 for both arms.
    """
    q = check_q(q)
    points, valid = check_cloud(points, mask)
    points = points.astype(robot.dtype)
    res = jax.vmap(_arm_env, in_axes=(0, 0, None, None, None))(
        robot.arms, q.reshape(2, -1).astype(robot.dtype), points, valid, smooth
    )
    zero = jnp.zeros_like(res.grad_q)
    grad_q = jnp.concatenate(
        [jnp.stack([res.grad_q[0], zero[1]]), jnp.stack([zero[0], res.grad_q[1]])], axis=1
    )
    return res.replace(grad_q=grad_q)


def d_env_rows(
    robot: DualArm,
    q: jax.Array,
    points: jax.Array,
    mask: jax.Array | None = None,
    k: int = 1,
    opposed: bool = False,
) -> tuple[jax.Array, jax.Array]:
    """The k capsules of each arm nearest the cloud, as separate constraint rows.

    Returns (d (2, k) [m], grad (2, k, 14)): per arm, the k smallest per-capsule minimum
    distances (ascending; d[:, 0] is `d_env`) and their gradients (zero on the other arm's
    joints). A QP with a row per nearby capsule does not chatter when the closest capsule
    changes from one step to the next, as a single min row does.

    `opposed` adds, for each of those capsules, the distance to its nearest point on the
    other side (d (2, 2k): the k rows above, then k more, +inf where there is none): the
    nearest point among those whose direction from the capsule's axis is more than 90 deg
    from the nearest point's. With one row per capsule a capsule squeezed between two
    obstacles sees only the nearer; escaping it can drive the link into the other unseen.
    """
    if not 1 <= k <= C.N_CAPSULES:
        raise ValueError(f"k must be in [1, {C.N_CAPSULES}], got {k}")
    q = check_q(q)
    points, valid = check_cloud(points, mask)
    d, g = jax.vmap(_arm_env_rows, in_axes=(0, 0, None, None, None, None))(
        robot.arms, q.reshape(2, -1).astype(robot.dtype), points.astype(robot.dtype), valid, k,
        opposed,
    )  # fmt: skip
    zero = jnp.zeros_like(g)
    grad = jnp.stack([jnp.concatenate([g[0], zero[0]], -1), jnp.concatenate([zero[1], g[1]], -1)])
    return d, grad


def capsule_pair_distances(caps: Capsules) -> jax.Array:
    """Signed distances (K, K) [m] between every left capsule (rows) and right capsule of
    world capsules `caps` (leading axis 2 = left, right; K = 12 for the FR3)."""
    row = jax.vmap(capsule_capsule_distance, in_axes=(None, None, None, 0, 0, 0))
    return jax.vmap(row, in_axes=(0, 0, 0, None, None, None))(
        caps.a[0], caps.b[0], caps.radius[0], caps.a[1], caps.b[1], caps.radius[1]
    )


def self_distance_matrix(robot: DualArm, q: jax.Array) -> jax.Array:
    """Signed distances (12, 12) [m] between every left capsule (rows) and right capsule."""
    return capsule_pair_distances(capsules_world(robot, q))


def _self_pair(robot: DualArm, frames, caps: Capsules, i, j):
    """Closest points, normal and d-gradient (14,) of left capsule i and right capsule j."""
    _, _, c_l, c_r = segment_segment_closest(caps.a[0, i], caps.b[0, i], caps.a[1, j], caps.b[1, j])
    offset = c_r - c_l
    normal = offset / jnp.maximum(safe_norm(offset), jnp.finfo(c_l.dtype).tiny)
    frame = jnp.asarray(robot.arms.capsule_frame)

    def point_jac(side, c, f):
        arm, fr = jax.tree.map(lambda x: x[side], (robot.arms, frames))
        return arm_point_jacobian(arm, fr, c, f)[:3]

    grad = jnp.concatenate(
        [-normal @ point_jac(0, c_l, frame[i]), normal @ point_jac(1, c_r, frame[j])]
    )
    return c_l, c_r, normal, grad


def _self_geometry(robot: DualArm, q: jax.Array):
    q = check_q(q).astype(robot.dtype)
    frames = jax.vmap(arm_fk)(robot.arms, q.reshape(2, -1))
    caps = jax.vmap(arm_capsules)(robot.arms, frames)
    return frames, caps, capsule_pair_distances(caps)


def d_self(robot: DualArm, q: jax.Array) -> SelfDistance:
    """Minimum signed distance between the two arms, with its gradient w.r.t. q (14,)."""
    frames, caps, dist = _self_geometry(robot, q)
    i, j = jnp.unravel_index(jnp.argmin(dist), dist.shape)
    c_l, c_r, normal, grad = _self_pair(robot, frames, caps, i, j)
    return SelfDistance(
        d=dist[i, j],
        grad_q=grad,
        p_left=c_l + normal * caps.radius[0, i],
        p_right=c_r - normal * caps.radius[1, j],
        capsule=jnp.stack([i, j]).astype(jnp.int32),
    )


def d_self_rows(robot: DualArm, q: jax.Array, k: int = 1) -> tuple[jax.Array, jax.Array]:
    """The k closest left-right capsule pairs as separate rows: d (k,) [m] ascending
    (d[0] is `d_self`) and gradients (k, 14)."""
    if not 1 <= k <= C.N_CAPSULES**2:
        raise ValueError(f"k must be in [1, {C.N_CAPSULES**2}], got {k}")
    frames, caps, dist = _self_geometry(robot, q)
    neg, flat = jax.lax.top_k(-dist.ravel(), k)
    i, j = jnp.unravel_index(flat, dist.shape)
    grad = jax.vmap(lambda a, b: _self_pair(robot, frames, caps, a, b)[3])(i, j)
    return -neg, grad


class DistanceModel(Protocol):
    """What the controllers and rollouts need from a distance model (DESIGN.md).

    Exact (`ExactCapsuleDistance`) and learned implementations share this interface.
    """

    def d_env(
        self, q: jax.Array, points: jax.Array, mask: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        """(2,) per-arm minimum distance [m] to the masked cloud and its (2, 14) gradient."""
        ...

    def d_self(self, q: jax.Array) -> tuple[jax.Array, jax.Array]:
        """() arm-arm minimum distance [m] and its (14,) gradient."""
        ...

    # Optional, for controllers with several rows per constraint (`Controller.env_rows` /
    # `self_rows` > 1): the k nearest parts, ascending, as `d_env_rows` / `d_self_rows` give.
    # def env_rows(self, q, points, mask, k) -> ((2, k), (2, k, 14))
    # def self_rows(self, q, k) -> ((k,), (k, 14))


@struct.dataclass
class ExactCapsuleDistance:
    """`DistanceModel` from the exact capsule geometry (the paper's FCL ground truth)."""

    robot: DualArm

    def d_env(self, q, points, mask):
        res = d_env(self.robot, q, points, mask)
        return res.d, res.grad_q

    def d_self(self, q):
        res = d_self(self.robot, q)
        return res.d, res.grad_q

    def env_rows(self, q, points, mask, k, opposed=False):
        return d_env_rows(self.robot, q, points, mask, k, opposed)

    def self_rows(self, q, k):
        return d_self_rows(self.robot, q, k)
