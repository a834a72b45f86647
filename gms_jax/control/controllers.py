"""Controllers with one interface: `step(params, state, obs) -> (dq, info)`, for one robot.

Methods (FACTS 6): `log_barrier_qp` (the paper, Eq. 4-5; `linearized` or `sqp`), `cbf_qp`
(discrete CBF rows, K = 0.9), `dawn_ik` (collision as a penalty weight / d^2 below eps),
`collision_ik` (groove loss), and `unfiltered` (the objective alone). The QP methods use
`solver.solve_box_qp`; the penalty methods minimise objective + penalty over the box with a
fixed budget of projected Gauss-Newton steps, as the paper's baselines ran SLSQP with maxiter 2.
Batching is `jax.vmap` by the caller; the batch-1 jitted step is the real-time path.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from gms_jax.checks import require
from gms_jax.control import solver
from gms_jax.control.params import QPParams
from gms_jax.control.problem import (
    BARRIERS,
    assemble,
    barrier_rows,
    cbf_rows,
    evaluate_distances,
    joint_box,
    n_rows,
    objective_terms,
    task_increment,
)
from gms_jax.numerics import tf32_round
from gms_jax.robot import DualArm, check_q

METHODS = ("log_barrier_qp", "cbf_qp", "dawn_ik", "collision_ik", "unfiltered")
MODES = ("linearized", "sqp")


@struct.dataclass
class Observation:
    """What the controller sees at one control step.

    Attributes:
        q: (14,) measured joints q_c [rad].
        q_de: (14,) desired joints (IK of the targets) [rad].
        target_pos: (2, 3) TCP targets, world [m]; target_rot: (2, 3, 3) world <- TCP.
        points: (N, 3) filtered obstacle cloud, world [m]; mask: (N,) valid points.
    """

    q: jax.Array
    q_de: jax.Array
    target_pos: jax.Array
    target_rot: jax.Array
    points: jax.Array
    mask: jax.Array


@struct.dataclass
class ControllerState:
    """Carried between steps: the last row multipliers (QP warm start)."""

    y: jax.Array


@struct.dataclass
class StepInfo:
    """Diagnostics of one step (all data, so they batch and scan).

    Attributes:
        status: solver status (`solver.SOLVED`, ...); INVALID_INPUT for a hold on bad input.
        iterations: solver or optimiser iterations.
        kkt_residual, max_violation: from the last QP (0 for the penalty methods' KKT).
        active: (R,) rows switched on (env left, env right, self; R = 3 for the paper's one
            row per constraint, 2 env_rows + self_rows in general).
        slack: (R,) row value at dq (ln(d/lambda) + grad . dq for the barrier); +inf if off.
        d: (R,) distances at q_c [m].
        dq_task: (14,) the task increment J+ v_de.
    """

    status: jax.Array
    iterations: jax.Array
    kkt_residual: jax.Array
    max_violation: jax.Array
    active: jax.Array
    slack: jax.Array
    d: jax.Array
    dq_task: jax.Array


def _finite(*xs) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in xs]))


PENALTY_CAP = 1e8  # bound on the penalty baselines' derivatives (see `_bounded_penalty`)


@struct.dataclass
class Controller:
    """A safety-filter controller for the dual arm.

    Attributes:
        robot: the `DualArm`.
        distance: a `DistanceModel` (exact or learned).
        method: one of METHODS (static).
        mode: `linearized` (one QP at q_c) or `sqp` (rows re-linearised at q_c + dq) (static).
        barrier: `paper` or `log` form of the barrier row (`problem.barrier_rows`) (static).
        env_rows: rows per arm for the obstacles: 1 (the paper) is the arm's minimum distance;
            k > 1 gives one row to each of the k capsules nearest the cloud (static).
        self_rows: arm-arm rows: 1 (the paper) is the minimum; k > 1 gives one row to each of
            the k closest capsule pairs (static). More rows keep the linearised constraints
            valid when the closest part changes between steps (no chattering); they need a
            `DistanceModel` with `env_rows` / `self_rows`.
        sqp_iters: QPs solved per step in `sqp` mode (static).
        solver_iters: Newton iteration budget of each QP (static).
        penalty_iters: Gauss-Newton steps of the penalty baselines (static).
        opposed_rows: each env row's capsule also gets a row for its nearest cloud point on
            the other side (`geometry.d_env_rows(opposed=True)`; 2 env_rows per arm), so a
            link between two obstacles sees both (static).
        emulate_tf32: round the inputs of the penalty baselines' Gauss-Newton products to TF32
            (`numerics.tf32_round`), emulating a GPU's default float32 matmul on any device;
            for precision studies only (experiments/tf32_baselines.py; static).
    """

    robot: DualArm
    distance: object
    method: str = struct.field(pytree_node=False, default="log_barrier_qp")
    mode: str = struct.field(pytree_node=False, default="linearized")
    barrier: str = struct.field(pytree_node=False, default="paper")
    env_rows: int = struct.field(pytree_node=False, default=1)
    self_rows: int = struct.field(pytree_node=False, default=1)
    sqp_iters: int = struct.field(pytree_node=False, default=3)
    solver_iters: int = struct.field(pytree_node=False, default=20)
    penalty_iters: int = struct.field(pytree_node=False, default=5)
    opposed_rows: bool = struct.field(pytree_node=False, default=False)
    emulate_tf32: bool = struct.field(pytree_node=False, default=False)

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"Controller.method must be one of {METHODS}, got {self.method!r}")
        if self.mode not in MODES:
            raise ValueError(f"Controller.mode must be one of {MODES}, got {self.mode!r}")
        if self.barrier not in BARRIERS:
            raise ValueError(f"Controller.barrier must be one of {BARRIERS}, got {self.barrier!r}")
        require("Controller", ">= 1", env_rows=self.env_rows, self_rows=self.self_rows,
                sqp_iters=self.sqp_iters, solver_iters=self.solver_iters,
                penalty_iters=self.penalty_iters)  # fmt: skip

    def init(self, dtype=None) -> ControllerState:
        rows = n_rows(self.env_rows, self.self_rows, self.opposed_rows)
        return ControllerState(y=jnp.zeros(rows, dtype or self.robot.dtype))

    def distances(self, q, points, mask):
        """The controller's rows' distances and gradients at q (`problem.Distances`)."""
        return evaluate_distances(self.distance, q, points, mask, env_rows=self.env_rows,
                                  self_rows=self.self_rows, opposed=self.opposed_rows)  # fmt: skip

    def step(
        self, params: QPParams, state: ControllerState, obs: Observation
    ) -> tuple[jax.Array, tuple[ControllerState, StepInfo]]:
        """One control step: dq (14,) [rad per period], and (next state, info).

        Non-finite q, q_de, targets, distances or gradients give the hold command dq = 0 with
        status INVALID_INPUT; dq is never NaN.
        """
        q = check_q(obs.q)
        dist = self.distances(q, obs.points, obs.mask)
        dq_task = task_increment(self.robot, params, q, obs.target_pos, obs.target_rot)
        if self.method in ("dawn_ik", "collision_ik"):
            dq, info = self._penalty_step(params, q, obs.q_de, dq_task, dist)
            y = state.y
        else:
            dq, y, info = self._qp_step(params, state, q, obs, dq_task, dist)
        valid = _finite(q, obs.q_de, obs.target_pos, obs.target_rot, dist.grad, dq_task)
        valid &= ~jnp.any(jnp.isnan(dist.d))  # +inf is legal: no point in the cloud
        dq = jnp.where(valid, dq, 0.0)
        info = info.replace(status=jnp.where(valid, info.status, solver.INVALID_INPUT))
        return dq, (ControllerState(y=jnp.where(valid, y, 0.0)), info)

    # ---- QP methods ------------------------------------------------------------------------

    def _rows(self, params, dist):
        if self.method == "log_barrier_qp":
            return barrier_rows(params, dist, self.barrier)
        A, b, on = cbf_rows(params, dist)
        if self.method == "unfiltered":
            on = jnp.zeros_like(on)
        return A, b, on

    def _solve(self, problem, y0):
        return solver.solve_box_qp(
            problem.h, problem.g, problem.A, problem.b, problem.lo, problem.hi,
            problem.row_mask, max_iter=self.solver_iters, y_init=y0,
        )  # fmt: skip

    def _qp_step(self, params, state, q, obs, dq_task, dist):
        A, b, on = self._rows(params, dist)
        problem = assemble(self.robot, params, q, obs.q_de, dq_task, (A, b, on))
        sol = self._solve(problem, state.y)
        iterations = sol.iterations
        if self.method == "log_barrier_qp" and self.mode == "sqp":
            for _ in range(self.sqp_iters - 1):
                # Re-linearise the rows at q_c + dq: ln(d_k/lambda) + grad_k . (dq - dq_k) >= 0.
                dist_k = self.distances(q + sol.x, obs.points, obs.mask)
                A_k, b_k, _ = barrier_rows(params, dist_k, self.barrier)
                b_k = b_k + A_k @ sol.x
                sol = self._solve(problem.replace(A=A_k, b=jnp.where(on, b_k, 0.0)), sol.y)
                iterations = iterations + sol.iterations
            A, b = problem.A, problem.b  # report slacks of the first linearisation
        slack = jnp.where(on, A @ sol.x - b, jnp.inf)
        info = StepInfo(
            status=sol.status, iterations=iterations, kkt_residual=sol.kkt_residual,
            max_violation=sol.max_violation, active=on, slack=slack, d=dist.d, dq_task=dq_task,
        )  # fmt: skip
        return sol.x, sol.y, info

    # ---- penalty methods (DawnIK, CollisionIK) ---------------------------------------------

    def _penalty(self, params, d):
        """Penalty on linearised distances d (R,) and its first two derivatives in d."""
        if self.method == "dawn_ik":
            # weight / d^2 below eps, shifted by its value at eps so the cost is continuous.
            dd = jnp.maximum(d, params.d_floor)
            on = d < params.dawn_eps
            w = params.dawn_weight
            value = jnp.where(on, w * (1.0 / dd**2 - 1.0 / params.dawn_eps**2), 0.0)
            return value, jnp.where(on, -2.0 * w / dd**3, 0.0), jnp.where(on, 6.0 * w / dd**4, 0.0)
        # Groove loss f(x) = -exp(-x^2 / (2 c^2)) + r x^4 on x = (5 eps)^2 / d^2 (target t = 0).

        def groove(d):
            x = (5.0 * params.groove_eps) ** 2 / jnp.maximum(d, params.d_floor) ** 2
            return params.groove_weight * (
                -jnp.exp(-(x**2) / (2 * params.groove_c**2)) + params.groove_r * x**4
            )

        value = jax.vmap(groove)(d)
        grad = jax.vmap(jax.grad(groove))(d)
        curv = jnp.maximum(jax.vmap(jax.grad(jax.grad(groove)))(d), 0.0)
        return value, grad, curv

    def _bounded_penalty(self, params, d):
        """`_penalty`, its derivatives clipped to +-PENALTY_CAP: near d_floor both penalties
        grow like d^-4 or faster and overflow float32 (inf * 0 -> NaN in the Newton step)."""
        return tuple(
            jnp.clip(jnp.nan_to_num(x, posinf=PENALTY_CAP, neginf=-PENALTY_CAP), -PENALTY_CAP,
                     PENALTY_CAP)
            for x in self._penalty(params, d)
        )  # fmt: skip

    def _penalty_step(self, params, q, q_de, dq_task, dist):
        h, g = objective_terms(params, q, q_de, dq_task)
        lo, hi = joint_box(self.robot, params, q)
        grads = dist.grad  # (R, 14)
        finite = jnp.isfinite(dist.d)
        d0 = jnp.where(finite, dist.d, 1e3)

        def mm(a, b):
            return tf32_round(a) @ tf32_round(b) if self.emulate_tf32 else a @ b

        def gauss_newton(dq, _):
            d_lin = d0 + mm(grads, dq)
            _, dp, d2p = self._bounded_penalty(params, d_lin)
            dp, d2p = jnp.where(finite, dp, 0.0), jnp.where(finite, d2p, 0.0)
            grad = h * dq + g + mm(grads.T, dp)
            hess = jnp.diag(h) + mm(grads.T * d2p, grads)
            step = jnp.linalg.solve(hess, grad)
            return jnp.clip(dq - params.penalty_lr * step, lo, hi), None

        dq0 = jnp.clip(jnp.zeros_like(g), lo, hi)
        dq, _ = jax.lax.scan(gauss_newton, dq0, None, length=self.penalty_iters)
        converged = jnp.all(jnp.isfinite(dq))
        dq = jnp.where(converged, dq, 0.0)  # never NaN: hold, reported as not converged
        on = finite & (d0 < jnp.where(self.method == "dawn_ik", params.dawn_eps, jnp.inf))
        info = StepInfo(
            status=jnp.where(converged, solver.SOLVED, solver.MAX_ITER).astype(jnp.int32),
            iterations=jnp.int32(self.penalty_iters),
            kkt_residual=jnp.zeros((), h.dtype),
            max_violation=jnp.maximum(jnp.max(jnp.maximum(lo - dq, dq - hi)), 0.0),
            active=on,
            slack=jnp.where(on, d0 + grads @ dq, jnp.inf),
            d=dist.d,
            dq_task=dq_task,
        )
        return dq, info


def make_controller(
    robot: DualArm, distance, method: str = "log_barrier_qp", **options
) -> Controller:
    """A `Controller` of the named method (see METHODS) with static `options`."""
    return Controller(robot=robot, distance=distance, method=method, **options)
