"""Damped-least-squares inverse kinematics of both TCPs (the paper's q_de, FACTS 6).

Written for one robot: q (14,), one target pose per arm; callers `vmap` over a batch. The
iteration count is static (a Python int: one `lax.fori_loop` of fixed length, no convergence
test, so every batch member costs the same); damping, step clip and rotation weight may be
traced, so a sweep over them is a vmap axis.

Each iteration, per arm (damped least squares: Wampler 1986, Nakamura & Hanafusa 1986):
    e  = [p* - p;  rot_weight * log(R* R^T)]            (6,)  [m; rad]
    dq = J_w^T (J_w J_w^T + damping^2 I)^-1 e            (7,)  J_w: J with rotation rows weighted
    dq <- dq * min(1, step_clip / max|dq|)               keeps the direction of the step
    q  <- clip(q + dq, q_min, q_max)

The damping keeps every step finite at singularities and on unreachable targets (the iterate
then settles at a damped least-squares compromise and the residual is reported, not raised).

The rotation error and the damped pseudo-inverse come from `gms_jax.robot.spatial`, shared with
the controllers' task term; the rotation error stays accurate near pi, where large initial
errors of an IK solve can sit.
"""

from __future__ import annotations

import numbers

import jax
import jax.numpy as jnp
from flax import struct

from gms_jax import constants as C
from gms_jax.robot.kinematics import arm_fk, arm_point_jacobian, arm_tcp, check_q
from gms_jax.robot.model import ArmModel, DualArm
from gms_jax.robot.spatial import damped_pinv, rotation_error


@struct.dataclass
class IKResult:
    """Outcome of `ik_dls` for one robot.

    Attributes:
        q: (14,) joint angles after the last iteration, inside [q_min, q_max] [rad].
        pos_error: (2,) |p* - p| of each TCP at q [m].
        rot_error: (2,) angle of R* R^T of each TCP at q [rad] (unweighted).
    """

    q: jax.Array
    pos_error: jax.Array
    rot_error: jax.Array


def _arm_residual(arm: ArmModel, q: jax.Array, p_star: jax.Array, r_star: jax.Array):
    frames = arm_fk(arm, q)
    p, r = arm_tcp(arm, frames)
    jac = arm_point_jacobian(arm, frames, p, C.HAND_FRAME)
    e_rot = rotation_error(r_star, r)
    angle = jnp.linalg.norm(e_rot)
    return p_star - p, e_rot, angle, jac


def _arm_step(arm, q, p_star, r_star, damping, step_clip, rot_weight):
    e_pos, e_rot, _, jac = _arm_residual(arm, q, p_star, r_star)
    # Weighting rows of J and e alike is the weighted least-squares problem |W (J dq - e)|.
    w = jnp.concatenate([jnp.ones(3, q.dtype), jnp.full(3, rot_weight, q.dtype)])
    dq = damped_pinv(w[:, None] * jac, damping) @ (w * jnp.concatenate([e_pos, e_rot]))
    biggest = jnp.max(jnp.abs(dq))
    dq = dq * jnp.minimum(1.0, step_clip / jnp.maximum(biggest, jnp.finfo(q.dtype).tiny))
    return jnp.clip(q + dq, arm.q_min, arm.q_max)


def _check_positive(name: str, value, allow_zero: bool = False) -> None:
    # Concrete Python/NumPy numbers are validated; traced leaves (inside vmap/jit) are not.
    if isinstance(value, numbers.Real) and not (
        float(value) >= 0 if allow_zero else float(value) > 0
    ):
        raise ValueError(f"ik_dls: {name} must be {'>= 0' if allow_zero else '> 0'}, got {value}")


def ik_dls(
    robot: DualArm,
    q_init: jax.Array,
    target_pos: jax.Array,
    target_rot: jax.Array,
    *,
    iters: int = 10,
    damping: float | jax.Array = 0.05,
    step_clip: float | jax.Array = 0.2,
    rot_weight: float | jax.Array = 1.0,
) -> IKResult:
    """Damped-least-squares IK of both TCPs from a warm start (module docstring).

    Args:
        robot: the dual arm.
        q_init: (14,) warm start [rad] (the paper: the last command); clamped into the limits.
        target_pos: (2, 3) TCP targets (left, right), world frame [m].
        target_rot: (2, 3, 3) TCP target rotations world <- TCP.
        iters: static number of iterations (>= 0).
        damping: DLS damping (> 0) [m]; larger is more robust near singularities, slower.
        step_clip: largest joint change per iteration (> 0) [rad].
        rot_weight: weight of the rotation error against the position error (>= 0) [m/rad].

    Returns:
        `IKResult`: q within [q_min, q_max] and the residual errors at q.
    """
    if not isinstance(iters, numbers.Integral) or iters < 0:
        raise ValueError(f"ik_dls: iters must be a static int >= 0, got {iters!r}")
    _check_positive("damping", damping)
    _check_positive("step_clip", step_clip)
    _check_positive("rot_weight", rot_weight, allow_zero=True)
    dtype = robot.dtype
    q = jnp.clip(check_q(q_init).astype(dtype), robot.q_min, robot.q_max).reshape(2, -1)
    target_pos = jnp.asarray(target_pos, dtype)
    target_rot = jnp.asarray(target_rot, dtype)
    if target_pos.shape != (2, 3) or target_rot.shape != (2, 3, 3):
        raise ValueError(
            "ik_dls: target_pos must be (2, 3) and target_rot (2, 3, 3), "
            f"got {target_pos.shape} and {target_rot.shape}"
        )
    gains = tuple(jnp.asarray(x, dtype) for x in (damping, step_clip, rot_weight))
    step = jax.vmap(_arm_step, in_axes=(0, 0, 0, 0, None, None, None))

    def body(_, q):
        return step(robot.arms, q, target_pos, target_rot, *gains)

    q = jax.lax.fori_loop(0, iters, body, q)
    e_pos, _, angle, _ = jax.vmap(_arm_residual)(robot.arms, q, target_pos, target_rot)
    return IKResult(q=q.reshape(-1), pos_error=jnp.linalg.norm(e_pos, axis=-1), rot_error=angle)
