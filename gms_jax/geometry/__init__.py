"""Exact geometry: distance primitives [m] and the dual arm's exact distance oracles."""

from gms_jax.geometry.oracle import (
    DistanceModel,
    EnvDistance,
    ExactCapsuleDistance,
    SelfDistance,
    arm_point_distances,
    check_cloud,
    d_env,
    d_self,
    env_labels,
    env_link_labels,
    self_distance_matrix,
)
from gms_jax.geometry.primitives import (
    capsule_capsule_distance,
    closest_point_on_segment,
    point_capsule_distance,
    point_segment_distance,
    safe_norm,
    segment_segment_closest,
    segment_segment_distance,
    sphere_capsule_distance,
)

__all__ = [
    "DistanceModel",
    "EnvDistance",
    "ExactCapsuleDistance",
    "SelfDistance",
    "arm_point_distances",
    "capsule_capsule_distance",
    "check_cloud",
    "closest_point_on_segment",
    "d_env",
    "d_self",
    "env_labels",
    "env_link_labels",
    "point_capsule_distance",
    "point_segment_distance",
    "safe_norm",
    "segment_segment_closest",
    "segment_segment_distance",
    "self_distance_matrix",
    "sphere_capsule_distance",
]
