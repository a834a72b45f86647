"""One rollout: a `lax.scan` over control steps of a controller in the MJX scene.

Each control step at t_k = k control_dt: the scenario gives TCP targets and obstacle spheres;
perception turns the spheres into the masked cloud the controller sees; damped-least-squares IK
of the targets, warm-started at the last command, gives q_de (as the paper); the controller
returns dq; the command q_c + dq goes to the position servos for `n_substeps` MJX steps (physics
mode, as `SimConfig.tracking` describes) or becomes the next q (kinematic mode). Metrics
accumulate in the carry from exact geometry (`metrics`). Batching over scenarios and parameters
is `vmap` by the caller, through `vmap_rollouts` for a physics scene (it keeps the CPU from
deadlocking on large batches).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import struct

from gms_jax import constants as C
from gms_jax.checks import require
from gms_jax.control.controllers import Controller, ControllerState, Observation, StepInfo
from gms_jax.control.params import QPParams
from gms_jax.perception import observe
from gms_jax.robot import capsules_world, ik_dls, tcp_pose
from gms_jax.sim.metrics import (
    RolloutMetrics,
    exact_distances,
    init_metrics,
    update_metrics,
)
from gms_jax.sim.scenario import Scenario, obstacles_at, targets_at
from gms_jax.sim.scene import Scene, mjx


@dataclass(frozen=True)
class RolloutConfig:
    """Static rollout options.

    Attributes:
        points_per_obstacle: cloud points sampled per obstacle sphere.
        noise_std: Gaussian noise on cloud points [m]; dropout: fraction of points dropped.
        ik_iters: IK iterations per control step (warm-started).
        record: also return per-step records (for figures and recordings; memory grows with
            steps x batch).
    """

    points_per_obstacle: int = 32
    noise_std: float = 0.0
    dropout: float = 0.0
    ik_iters: int = 5
    record: bool = False

    def __post_init__(self):
        require("rollout", ">= 1", points_per_obstacle=self.points_per_obstacle,
                ik_iters=self.ik_iters)  # fmt: skip
        require("rollout", ">= 0", noise_std=self.noise_std)
        if not 0 <= self.dropout < 1:
            raise ValueError(f"rollout.dropout must be in [0, 1), got {self.dropout!r}")


DEFAULT_ROLLOUT = RolloutConfig()


@struct.dataclass
class StepRecord:
    """Per-step record (stacked over time when `record=True`)."""

    t: jax.Array
    q: jax.Array
    tcp: jax.Array
    target: jax.Array
    obstacles: jax.Array
    obstacle_valid: jax.Array
    d_env: jax.Array
    d_self: jax.Array
    points: jax.Array
    mask: jax.Array
    info: StepInfo


@struct.dataclass
class RolloutCarry:
    """What the scan carries between control steps."""

    q: jax.Array
    data: object
    q_cmd: jax.Array
    ctrl: ControllerState
    tcp_prev: jax.Array
    tcp_prev2: jax.Array
    metrics: RolloutMetrics
    key: jax.Array


def initial_data(scene: Scene, q0: jax.Array):
    """MJX data at rest at q0 (14,), fingers open, servos commanding q0."""
    m = scene.mjx_model
    data = mjx.make_data(m)
    qpos = data.qpos.at[jnp.asarray(scene.robot.qpos_adr)].set(q0.astype(data.qpos.dtype))
    fingers = jnp.asarray([i for i in range(scene.mj_model.nq) if i not in scene.robot.qpos_adr])
    qpos = qpos.at[fingers].set(C.FINGER_OPEN)
    ctrl = data.ctrl.at[jnp.asarray(scene.ctrl_arm)].set(q0.astype(data.ctrl.dtype))
    ctrl = ctrl.at[jnp.asarray(scene.ctrl_fingers)].set(C.FINGER_OPEN)
    return data.replace(qpos=qpos, ctrl=ctrl)


def physics_step(scene: Scene, data, q_from, q_cmd):
    """Drives the arm servos from q_from to q_cmd (14,) over one control period.

    `interpolated` tracking ramps the reference q_from -> q_cmd across the substeps with the
    velocity (q_cmd - q_from) / control_dt fed forward; `step` holds ctrl = q_cmd.
    Returns (data, q) after the period.
    """
    n = scene.cfg.n_substeps
    arm = jnp.asarray(scene.ctrl_arm)
    dtype = data.ctrl.dtype
    q_from, q_cmd = q_from.astype(dtype), q_cmd.astype(dtype)
    offset = jnp.asarray(scene.feedforward, dtype) * (q_cmd - q_from) / scene.cfg.control_dt

    def substep(j, d):
        if scene.cfg.tracking == "interpolated":
            # Zero-order hold of the reference at the substep's start: in steady state the
            # servo then reaches q_cmd exactly at the period's end (no lead, no drift).
            ref = q_from + (q_cmd - q_from) * (j / n) + offset
        else:
            ref = q_cmd
        return mjx.step(scene.mjx_model, d.replace(ctrl=d.ctrl.at[arm].set(ref)))

    data = jax.lax.fori_loop(0, n, substep, data)
    return data, data.qpos[jnp.asarray(scene.robot.qpos_adr)]


def init_carry(
    scene: Scene, controller: Controller, scenario: Scenario, key: jax.Array
) -> RolloutCarry:
    """The rollout state before the first control step (at rest at scenario.q0)."""
    robot = scene.robot
    dtype = robot.dtype
    q0 = scenario.q0.astype(dtype)
    tcp0, _ = tcp_pose(robot, q0)
    physics = scene.cfg.mode == "physics"
    return RolloutCarry(
        q=q0, data=initial_data(scene, q0) if physics else None, q_cmd=q0,
        ctrl=controller.init(dtype), tcp_prev=tcp0, tcp_prev2=tcp0,
        metrics=init_metrics(dtype), key=key,
    )  # fmt: skip


def make_step(
    scene: Scene,
    controller: Controller,
    params: QPParams,
    scenario: Scenario,
    cfg: RolloutConfig = DEFAULT_ROLLOUT,
):
    """The scan body: step(carry, k) -> (carry, StepRecord | None) for control step k."""
    robot = scene.robot
    dt = scene.cfg.control_dt
    physics = scene.cfg.mode == "physics"
    dtype = robot.dtype

    def step(c: RolloutCarry, k):
        t = k.astype(dtype) * dt
        key, k_obs = jax.random.split(c.key)
        target_pos, target_rot = targets_at(scenario, t)
        centres, radii, valid = obstacles_at(scenario, t)
        points, mask = observe(
            k_obs, robot, c.q, centres, radii, valid, n_per_obstacle=cfg.points_per_obstacle,
            noise_std=cfg.noise_std, dropout=cfg.dropout,
        )  # fmt: skip
        q_de = ik_dls(robot, c.q_cmd, target_pos, target_rot, iters=cfg.ik_iters).q
        obs = Observation(q=c.q, q_de=q_de, target_pos=target_pos, target_rot=target_rot,
                          points=points, mask=mask)  # fmt: skip
        dq, (ctrl, info) = controller.step(params, c.ctrl, obs)
        q_cmd = c.q + dq
        if physics:
            data, q_next = physics_step(scene, c.data, c.q, q_cmd)
            q_next = q_next.astype(dtype)
        else:
            data, q_next = None, q_cmd
        # Exact metrics at the state the controller acted on (q_k, t_k).
        caps = capsules_world(robot, c.q)
        d_env, d_self, part = exact_distances(caps, robot.arms.capsule_frame, centres, radii,
                                              valid)  # fmt: skip
        tcp, _ = tcp_pose(robot, c.q)
        accel = jnp.max(jnp.linalg.norm(tcp - 2 * c.tcp_prev + c.tcp_prev2, axis=-1)) / dt**2
        metrics = update_metrics(
            c.metrics, t=t, dt=dt, d_env=d_env, d_self=d_self, lam=params.lambda_env,
            mu=params.mu_self, pos_error=jnp.sum(jnp.linalg.norm(tcp - target_pos, axis=-1)),
            accel=accel, accel_valid=k >= 2, status=info.status, iterations=info.iterations,
            q=q_next, part=part,
        )  # fmt: skip
        record = None
        if cfg.record:
            record = StepRecord(t=t, q=c.q, tcp=tcp, target=target_pos, obstacles=centres,
                                obstacle_valid=valid, d_env=d_env, d_self=d_self, points=points,
                                mask=mask, info=info)  # fmt: skip
        new = RolloutCarry(q=q_next, data=data, q_cmd=q_cmd, ctrl=ctrl, tcp_prev=tcp,
                     tcp_prev2=c.tcp_prev, metrics=metrics, key=key)  # fmt: skip
        return new, record

    return step


def rollout(
    scene: Scene,
    controller: Controller,
    params: QPParams,
    scenario: Scenario,
    key: jax.Array,
    n_steps: int,
    cfg: RolloutConfig = DEFAULT_ROLLOUT,
) -> tuple[StepRecord | None, RolloutMetrics]:
    """Runs one rollout of `n_steps` control steps (static).

    Returns:
        (per-step `StepRecord` stacked over time if cfg.record else None, `RolloutMetrics`).
    """
    step = make_step(scene, controller, params, scenario, cfg)
    carry = init_carry(scene, controller, scenario, key)
    carry, records = jax.lax.scan(step, carry, jnp.arange(n_steps))
    return records, carry.metrics


# jaxlib 0.10's LAPACK kernels (jaxlib/cpu/lapack_kernels.cc) split a batched call whose
# cost reaches 200,000 (a Cholesky: batch x n^3 / 3) into tasks on XLA's intra-op thread pool
# and block the pool worker that called them until the tasks are done. MJX's constraint
# solver and its implicit integrator each factor a matrix and neither waits for the other, so
# two such calls can run at once, one on each worker of a 2-core machine's pool, each waiting
# for tasks only a free worker would run: the step never returns (seen at 512-1,024 rollouts;
# a native stack shows both workers in ParallelBatchMap under lapack_spotrf_ffi). Below the
# cost nothing is split: 64 rollouts of the dual arm (nv = 18) cost 64 x 1,944 = 124,416.
CPU_PHYSICS_BLOCK = 64


def vmap_rollouts(fn: Callable, scene: Scene, block: int | None = None) -> Callable:
    """`jax.vmap(fn)` over the leading axis of every argument, except for a physics scene on
    the CPU: there `lax.map` over blocks of `block` rollouts (default CPU_PHYSICS_BLOCK),
    each block vmapped, so no batched LAPACK call inside MJX is large enough to be split
    across the thread pool (see CPU_PHYSICS_BLOCK). Same function and results, one compile;
    `block` forces the blocked form on any backend (tests)."""
    if block is None:
        if scene.cfg.mode != "physics" or jax.default_backend() != "cpu":
            return jax.vmap(fn)
        block = CPU_PHYSICS_BLOCK
    if block < 1:
        raise ValueError(f"block must be >= 1, got {block}")

    def blocked(*args):
        return jax.lax.map(lambda a: fn(*a), args, batch_size=block)

    return blocked


def n_steps_for(scenario: Scenario, scene: Scene) -> int:
    """Control steps covering a (concrete, unbatched or uniform) scenario duration."""
    duration = float(jnp.max(scenario.duration_s))
    return round(duration / scene.cfg.control_dt)
