"""Figures (matplotlib) and rerun recordings (`recording`, imports rerun-sdk lazily)."""

from gms_jax.viz.figures import (
    distance_figure,
    draw_capsules,
    histogram_figure,
    latency_figure,
    replay_figure,
    scene_figure,
    trajectory_figure,
)

__all__ = [
    "distance_figure",
    "draw_capsules",
    "histogram_figure",
    "latency_figure",
    "replay_figure",
    "scene_figure",
    "trajectory_figure",
]
