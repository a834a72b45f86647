"""The dual-FR3 robot: model from the MJCF and pure kinematics.

The root of every JAX layer: importing it sets the matmul precision (`gms_jax.numerics`).
"""

from gms_jax import numerics  # noqa: F401  (first: the precision of everything traced below)
from gms_jax.robot.ik import IKResult, ik_dls
from gms_jax.robot.kinematics import (
    Capsules,
    Frames,
    arm_capsules,
    arm_fk,
    arm_jacobian,
    arm_joint_axes,
    arm_point_jacobian,
    arm_tcp,
    arm_vicinity_segments,
    capsules_world,
    check_q,
    fk,
    jacobian,
    jacobian_block,
    joint_limit_violation,
    tcp_pose,
    vicinity_segments,
)
from gms_jax.robot.model import (
    ArmModel,
    DualArm,
    dual_arm_from_mj,
    geometry_hash,
    load_dual_arm,
    load_dual_arm_spec,
    load_mj_model,
)
from gms_jax.robot.spatial import damped_pinv, rotation_error

__all__ = [
    "ArmModel",
    "Capsules",
    "DualArm",
    "Frames",
    "IKResult",
    "arm_capsules",
    "arm_fk",
    "arm_jacobian",
    "arm_joint_axes",
    "arm_point_jacobian",
    "arm_tcp",
    "arm_vicinity_segments",
    "capsules_world",
    "check_q",
    "damped_pinv",
    "dual_arm_from_mj",
    "fk",
    "geometry_hash",
    "ik_dls",
    "jacobian",
    "jacobian_block",
    "joint_limit_violation",
    "load_dual_arm",
    "load_dual_arm_spec",
    "load_mj_model",
    "rotation_error",
    "tcp_pose",
    "vicinity_segments",
]
