"""Forward kinematics, TCP pose, Jacobians and world capsules of the dual arm.

Pure functions of (robot, q) with q: (14,) = (left 7, right 7) [rad]. Per-arm functions
(`arm_*`) take one arm's `ArmModel` and q: (7,); the dual versions `vmap` them over the arm
axis. Everything is jit/vmap/grad-able and follows the dtype of `robot`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from gms_jax import constants as C
from gms_jax.robot.model import ArmModel, DualArm


@struct.dataclass
class Frames:
    """World poses of the 9 frames of each arm (link0..link7, hand).

    Attributes:
        pos: (..., 9, 3) frame origins in the world [m].
        rot: (..., 9, 3, 3) rotations world <- frame.
    """

    pos: jax.Array
    rot: jax.Array


@struct.dataclass
class Capsules:
    """Capsules in the world frame.

    Attributes:
        a, b: (..., K, 3) segment endpoints [m].
        radius: (..., K) [m].
    """

    a: jax.Array
    b: jax.Array
    radius: jax.Array


def check_q(q: jax.Array, n: int = C.N_JOINTS) -> jax.Array:
    """Returns q as an array after checking its static shape (n,) and floating dtype."""
    q = jnp.asarray(q)
    if q.shape != (n,):
        raise ValueError(f"q must have shape ({n},) [rad], got {q.shape}")
    if not jnp.issubdtype(q.dtype, jnp.floating):
        raise ValueError(f"q must be a floating array, got dtype {q.dtype}")
    return q


def axis_angle_to_rot(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """Rodrigues' formula. axis: (3,) unit; angle [rad] -> (3, 3)."""
    x, y, z = axis
    k = jnp.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]], dtype=axis.dtype)
    s, c = jnp.sin(angle), jnp.cos(angle)
    return jnp.eye(3, dtype=axis.dtype) + s * k + (1.0 - c) * (k @ k)


def arm_fk(arm: ArmModel, q: jax.Array) -> Frames:
    """World frames of one arm. q: (7,) [rad] -> Frames with pos (9, 3), rot (9, 3, 3).

    Same composition as MuJoCo: frame = parent * offset, then the hinge turns the frame about
    its axis through its anchor by q - q_ref.
    """
    q = jnp.asarray(q, arm.base_pos.dtype)
    pos, rot = [arm.base_pos], [arm.base_rot]
    for i in range(C.N_FRAMES - 1):
        p = pos[-1] + rot[-1] @ arm.body_pos[i]
        r = rot[-1] @ arm.body_rot[i]
        if i < C.N_ARM_JOINTS:
            anchor = p + r @ arm.joint_anchor[i]
            r = r @ axis_angle_to_rot(arm.joint_axis[i], q[i] - arm.q_ref[i])
            p = anchor - r @ arm.joint_anchor[i]
        pos.append(p)
        rot.append(r)
    return Frames(pos=jnp.stack(pos), rot=jnp.stack(rot))


def arm_tcp(arm: ArmModel, frames: Frames) -> tuple[jax.Array, jax.Array]:
    """TCP position (3,) [m] and rotation (3, 3) world <- TCP of one arm."""
    hand_p, hand_r = frames.pos[C.HAND_FRAME], frames.rot[C.HAND_FRAME]
    return hand_p + hand_r @ arm.tcp_pos, hand_r @ arm.tcp_rot


def arm_joint_axes(arm: ArmModel, frames: Frames) -> tuple[jax.Array, jax.Array]:
    """World hinge axes (7, 3) and anchors (7, 3) [m] of one arm."""
    rot, pos = frames.rot[1 : C.N_ARM_JOINTS + 1], frames.pos[1 : C.N_ARM_JOINTS + 1]
    axes = jnp.einsum("jab,jb->ja", rot, arm.joint_axis)
    anchors = pos + jnp.einsum("jab,jb->ja", rot, arm.joint_anchor)
    return axes, anchors


def arm_point_jacobian(
    arm: ArmModel, frames: Frames, p_world: jax.Array, frame: int | jax.Array
) -> jax.Array:
    """Geometric Jacobian (6, 7) of a point fixed to `frame` (0..8, may be traced), at p_world.

    Rows: linear velocity [m/rad], then angular velocity [1]; joints after `frame` give zeros.
    """
    axes, anchors = arm_joint_axes(arm, frames)
    jv = jnp.cross(axes, p_world - anchors)
    moves = (jnp.arange(C.N_ARM_JOINTS) < frame)[:, None]
    return jnp.concatenate([jnp.where(moves, jv, 0.0).T, jnp.where(moves, axes, 0.0).T])


def arm_jacobian(arm: ArmModel, q: jax.Array) -> jax.Array:
    """Geometric TCP Jacobian (6, 7) of one arm: [linear; angular], as `mj_jacSite`."""
    frames = arm_fk(arm, q)
    p_tcp, _ = arm_tcp(arm, frames)
    return arm_point_jacobian(arm, frames, p_tcp, C.HAND_FRAME)


def arm_capsules(arm: ArmModel, frames: Frames) -> Capsules:
    """World capsules of one arm: a, b (12, 3) [m], radius (12,)."""
    idx = jnp.asarray(arm.capsule_frame)
    pos, rot = frames.pos[idx], frames.rot[idx]
    a = pos + jnp.einsum("kab,kb->ka", rot, arm.capsule_a)
    b = pos + jnp.einsum("kab,kb->ka", rot, arm.capsule_b)
    return Capsules(a=a, b=b, radius=arm.capsule_radius)


def arm_vicinity_segments(arm: ArmModel, frames: Frames) -> tuple[jax.Array, jax.Array]:
    """The paper's vicinity model: segments between adjacent joint centres (FACTS 5c).

    Centres: the base origin, the 7 hinge anchors, the TCP; returns a, b: (8, 3) [m]. Some
    segments have zero length (anchors 1-2 and 5-6 coincide on the FR3); as capsules of radius
    r_cap they are spheres, which is what the paper's model gives there.
    """
    _, anchors = arm_joint_axes(arm, frames)
    p_tcp, _ = arm_tcp(arm, frames)
    centres = jnp.concatenate([frames.pos[:1], anchors, p_tcp[None]])
    return centres[:-1], centres[1:]


# ---- dual-arm wrappers: q (14,) ------------------------------------------------------------


def _per_arm(q: jax.Array) -> jax.Array:
    return check_q(q).reshape(2, C.N_ARM_JOINTS)


def fk(robot: DualArm, q: jax.Array) -> Frames:
    """World frames of both arms: pos (2, 9, 3) [m], rot (2, 9, 3, 3)."""
    return jax.vmap(arm_fk)(robot.arms, _per_arm(q))


def tcp_pose(robot: DualArm, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """TCP positions (2, 3) [m] and rotations (2, 3, 3) world <- TCP."""
    return jax.vmap(arm_tcp)(robot.arms, fk(robot, q))


def jacobian(robot: DualArm, q: jax.Array) -> jax.Array:
    """Geometric TCP Jacobians (2, 6, 7) of both arms: rows [linear; angular]."""
    return jax.vmap(arm_jacobian)(robot.arms, _per_arm(q))


def jacobian_block(robot: DualArm, q: jax.Array) -> jax.Array:
    """Block-diagonal (12, 14) Jacobian: rows (left v, left w, right v, right w)."""
    jac = jacobian(robot, q)
    zero = jnp.zeros_like(jac[0])
    return jnp.block([[jac[0], zero], [zero, jac[1]]])


def capsules_world(robot: DualArm, q: jax.Array) -> Capsules:
    """World capsules of both arms: a, b (2, 12, 3) [m], radius (2, 12)."""
    return jax.vmap(arm_capsules)(robot.arms, fk(robot, q))


def vicinity_segments(robot: DualArm, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Vicinity segments of both arms: a, b (2, 8, 3) [m] (see `arm_vicinity_segments`)."""
    return jax.vmap(arm_vicinity_segments)(robot.arms, fk(robot, q))


def joint_limit_violation(robot: DualArm, q: jax.Array) -> jax.Array:
    """(14,) distance of each joint outside [q_min, q_max] [rad]; 0 inside.

    Kinematics and distances evaluate any q; this reports what a configuration violates.
    """
    q = check_q(q)
    return jnp.maximum(robot.q_min - q, 0.0) + jnp.maximum(q - robot.q_max, 0.0)
