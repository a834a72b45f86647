"""Perception: the masked obstacle point cloud the controller observes (paper, FACTS 6)."""

from gms_jax.perception.cloud import (
    DEFAULT_CAMERAS,
    N_CANDIDATES,
    ROBOT_MARGIN,
    observe,
    remove_robot_points,
    sample_obstacle_cloud,
    vicinity_mask,
)

__all__ = [
    "DEFAULT_CAMERAS",
    "N_CANDIDATES",
    "ROBOT_MARGIN",
    "observe",
    "remove_robot_points",
    "sample_obstacle_cloud",
    "vicinity_mask",
]
