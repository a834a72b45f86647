"""Figures (matplotlib). Nothing here imports rerun-sdk at module import time."""

from gms_jax.viz.figures import draw_capsules, histogram_figure, scene_figure

__all__ = ["draw_capsules", "histogram_figure", "scene_figure"]
