"""Simulation: scenarios as data (targets and obstacles as functions of time)."""

from gms_jax.sim.scenario import (
    MAX_OBSTACLES,
    PAPER_DURATION_S,
    SCENARIOS,
    Scenario,
    make_scenario,
    obstacle_scenario,
    obstacles_at,
    paper_scenario,
    randomized_scenario,
    self_collision_scenario,
    targets_at,
)

__all__ = [
    "MAX_OBSTACLES",
    "PAPER_DURATION_S",
    "SCENARIOS",
    "Scenario",
    "make_scenario",
    "obstacle_scenario",
    "obstacles_at",
    "paper_scenario",
    "randomized_scenario",
    "self_collision_scenario",
    "targets_at",
]
