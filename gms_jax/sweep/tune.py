"""Gradient-based tuning of QP parameters through the rollout (kinematic mode).

The objective of a parameter set, averaged over training scenarios, is smooth:
  J = mean_t sum_arms |p_tcp - p_target|                       (tracking, the paper's error)
    + w_under * mean_t tau softplus((margin - d_t) / tau)        (soft time under a margin)
    + w_accel * mean_t |a_t|^2                                    (smoothness, m^2/s^4)
with d_t = min(d_env, d_self) from the exact geometry and `margin` a fixed safety reference [m]
(not a tuned threshold, so lowering lambda cannot cheat it). The tuned leaves are optimised in
log space (they stay positive) with Adam; the gradient flows through the scan, the IK, the
perception masks' values and the QP's implicit derivative. Physics mode is not offered: MJX
gradients through contact-free servo steps were not validated here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import optax

from gms_jax import constants as C
from gms_jax.checks import require
from gms_jax.control import Controller, QPParams
from gms_jax.geometry import ExactCapsuleDistance
from gms_jax.sim.rollout import RolloutConfig, rollout
from gms_jax.sim.scenario import randomized_scenario
from gms_jax.sim.scene import SimConfig, make_scene


@dataclass(frozen=True)
class TuneConfig:
    """Options of `tune` (module docstring)."""

    leaves: tuple[str, ...] = ("alpha", "beta", "lambda_env", "mu_self")
    init: dict = field(default_factory=dict)
    steps: int = 20
    lr: float = 0.1
    scenarios: int = 4
    seed0: int = 0
    duration_s: float = 3.0
    margin: float = 0.08
    tau: float = 0.01
    w_under: float = 5.0
    w_accel: float = 1e-3
    method: str = "log_barrier_qp"
    barrier: str = "log"
    env_rows: int = C.ENV_ROWS
    self_rows: int = C.SELF_ROWS
    points_per_obstacle: int = 32
    ik_iters: int = 3

    def __post_init__(self):
        QPParams.values(**self.init)
        for name in self.leaves:
            if name not in QPParams.__dataclass_fields__:
                raise ValueError(f"tune.leaves: {name!r} is not a QPParams field")
        require("tune", ">= 1", steps=self.steps, scenarios=self.scenarios)
        require("tune", "> 0", lr=self.lr)


def make_objective(cfg: TuneConfig):
    scene = make_scene(SimConfig(mode="kinematic"))
    robot = scene.robot
    ctrl = Controller(robot=robot, distance=ExactCapsuleDistance(robot), method=cfg.method,
                      barrier=cfg.barrier, env_rows=cfg.env_rows,
                      self_rows=cfg.self_rows)  # fmt: skip
    base = QPParams.create(dtype=robot.dtype, **cfg.init)
    n_steps = round(cfg.duration_s / scene.cfg.control_dt)
    rcfg = RolloutConfig(points_per_obstacle=cfg.points_per_obstacle, ik_iters=cfg.ik_iters,
                         record=True)  # fmt: skip
    dt = scene.cfg.control_dt

    def one(params, seed):
        key = jax.random.PRNGKey(seed)
        scn = randomized_scenario(jax.random.fold_in(key, 1), robot, duration_s=cfg.duration_s)
        rec, _ = rollout(scene, ctrl, params, scn, key, n_steps, rcfg)
        track = jnp.mean(jnp.sum(jnp.linalg.norm(rec.tcp - rec.target, axis=-1), -1))
        d = jnp.minimum(jnp.min(rec.d_env.reshape(n_steps, -1), -1), rec.d_self)
        under = jnp.mean(cfg.tau * jax.nn.softplus((cfg.margin - d) / cfg.tau))
        acc = (rec.tcp[2:] - 2 * rec.tcp[1:-1] + rec.tcp[:-2]) / dt**2
        accel = jnp.mean(jnp.sum(acc**2, -1))
        return track + cfg.w_under * under + cfg.w_accel * accel, (track, under, accel)

    def objective(log_theta, seeds):
        values = {k: jnp.exp(v) for k, v in log_theta.items()}
        params = base.replace(**{k: jnp.asarray(v, base.alpha.dtype) for k, v in values.items()})
        j, parts = jax.vmap(one, in_axes=(None, 0))(params, seeds)
        return jnp.mean(j), jax.tree.map(jnp.mean, parts)

    return objective, base


def tune(cfg: TuneConfig, progress: bool = True) -> dict:
    """Runs Adam on the objective; returns the history and the tuned values."""
    objective, base = make_objective(cfg)
    theta = {k: jnp.log(jnp.asarray(getattr(base, k), jnp.float32)) for k in cfg.leaves}
    tx = optax.adam(cfg.lr)
    state = tx.init(theta)
    seeds = jnp.arange(cfg.seed0, cfg.seed0 + cfg.scenarios, dtype=jnp.uint32)
    grad_fn = jax.jit(jax.value_and_grad(objective, has_aux=True))
    history = []
    steps = range(cfg.steps)
    if progress:
        from tqdm.auto import tqdm

        steps = tqdm(steps, desc="tune", unit="step")
    for k in steps:
        (j, parts), g = grad_fn(theta, seeds)
        if not np.isfinite(float(j)) or not all(np.isfinite(np.asarray(v)) for v in g.values()):
            raise FloatingPointError(f"non-finite objective or gradient at step {k}")
        history.append({"step": k, "objective": float(j),
                        **{n: float(v) for n, v in zip(("tracking", "under", "accel"), parts,
                                                       strict=True)},
                        **{n: float(jnp.exp(v)) for n, v in theta.items()}})  # fmt: skip
        updates, state = tx.update(g, state, theta)
        theta = optax.apply_updates(theta, updates)
    (j, parts), _ = grad_fn(theta, seeds)
    final = {n: float(jnp.exp(v)) for n, v in theta.items()}
    history.append({"step": cfg.steps, "objective": float(j), **final})
    return {"history": history, "tuned": final, "initial": history[0]}
