"""Control layer: the paper's QP safety filter, its baselines and their solver (DESIGN.md)."""

from gms_jax.control.controllers import (
    METHODS,
    MODES,
    Controller,
    ControllerState,
    Observation,
    StepInfo,
    make_controller,
)
from gms_jax.control.dense import solve_dense_qp
from gms_jax.control.pallas_qp import solve_box_qp_batch
from gms_jax.control.params import QPParams
from gms_jax.control.problem import (
    BARRIERS,
    Distances,
    QPProblem,
    assemble,
    barrier_rows,
    cbf_rows,
    damped_pinv,
    evaluate_distances,
    joint_box,
    objective_terms,
    rotation_error,
    task_increment,
)
from gms_jax.control.solver import (
    DEFAULT_PENALTY,
    DEFAULT_PENALTY_F32,
    INFEASIBLE,
    INVALID_INPUT,
    MAX_ITER,
    SOLVED,
    QPSolution,
    solve_box_qp,
)

__all__ = [
    "BARRIERS",
    "DEFAULT_PENALTY",
    "DEFAULT_PENALTY_F32",
    "INFEASIBLE",
    "INVALID_INPUT",
    "MAX_ITER",
    "METHODS",
    "MODES",
    "SOLVED",
    "Controller",
    "ControllerState",
    "Distances",
    "Observation",
    "QPParams",
    "QPProblem",
    "QPSolution",
    "StepInfo",
    "assemble",
    "barrier_rows",
    "cbf_rows",
    "damped_pinv",
    "evaluate_distances",
    "joint_box",
    "make_controller",
    "objective_terms",
    "rotation_error",
    "solve_box_qp",
    "solve_box_qp_batch",
    "solve_dense_qp",
    "task_increment",
]
