"""Rollout metrics from exact geometry, accumulated step by step inside the scan.

Definitions (all from the fine vendor capsules and the true obstacle spheres, as the paper used
FCL, never from the controller's perceived cloud):
- min_d_env: minimum over time, arms and obstacles of the signed capsule-sphere distance [m].
- min_d_self: minimum over time of the signed arm-arm capsule distance [m].
- collision_steps: control steps with min(d_env, d_self) < 0; first_collision_s: time of the
  first one (+inf if none); first_contact: what touched first (`contact_name`: 10 * arm + link
  for an arm's link and an obstacle, SELF_CONTACT for arm against arm, -1 if none).
- under_lambda_s / under_mu_s: time with d_env < lambda / d_self < mu [s].
- mean_pos_error: mean over control steps of the sum over both arms of |p_tcp - p_target| [m]
  (the paper's "position error").
- max_accel: maximum over steps and arms of the TCP Cartesian acceleration [m/s^2], by the
  second central difference of TCP positions sampled at the control rate:
  a_k = |p_{k+1} - 2 p_k + p_{k-1}| / control_dt^2.
- status_counts: (4,) solver statuses (solved, infeasible, max-iter, invalid input);
  mean_iterations / max_iterations of the solver.
- diverged: a NaN or inf appeared in q; such rollouts must be excluded (and counted) by callers.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gms_jax.geometry import capsule_pair_distances, sphere_capsule_distance
from gms_jax.robot import Capsules


@struct.dataclass
class RolloutMetrics:
    """Accumulators and, after `finalize`, the metrics of one rollout (module docstring)."""

    min_d_env: jax.Array
    min_d_self: jax.Array
    collision_steps: jax.Array
    first_collision_s: jax.Array
    under_lambda_s: jax.Array
    under_mu_s: jax.Array
    sum_pos_error: jax.Array
    max_accel: jax.Array
    status_counts: jax.Array
    sum_iterations: jax.Array
    max_iterations: jax.Array
    diverged: jax.Array
    steps: jax.Array
    first_contact: jax.Array

    @property
    def mean_pos_error(self) -> jax.Array:
        return self.sum_pos_error / jnp.maximum(self.steps, 1)

    @property
    def mean_iterations(self) -> jax.Array:
        return self.sum_iterations / jnp.maximum(self.steps, 1)


def init_metrics(dtype) -> RolloutMetrics:
    inf = jnp.asarray(jnp.inf, dtype)
    zero = jnp.zeros((), dtype)
    return RolloutMetrics(
        min_d_env=inf, min_d_self=inf, collision_steps=jnp.int32(0), first_collision_s=inf,
        under_lambda_s=zero, under_mu_s=zero, sum_pos_error=zero, max_accel=zero,
        status_counts=jnp.zeros(4, jnp.int32), sum_iterations=jnp.int32(0),
        max_iterations=jnp.int32(0), diverged=jnp.bool_(False), steps=jnp.int32(0),
        first_contact=jnp.int32(-1),
    )  # fmt: skip


SELF_CONTACT = 20
ARM_NAMES = ("left", "right")


def contact_name(code: int) -> str:
    """'left link 2', 'right hand', 'arm-arm' or 'none' for a `first_contact` code."""
    code = int(code)
    if code < 0:
        return "none"
    if code == SELF_CONTACT:
        return "arm-arm"
    arm, link = divmod(code, 10)
    return f"{ARM_NAMES[arm]} {'hand' if link == 8 else f'link {link}'}"


def _env_capsule_distances(caps: Capsules, centres, radii, valid) -> jax.Array:
    """(2, K) signed distance [m] from each capsule to the nearest valid sphere (+inf: none)."""
    per_sphere = jax.vmap(sphere_capsule_distance, in_axes=(0, 0, None, None, None))
    per_caps = jax.vmap(per_sphere, in_axes=(None, None, 0, 0, 0))
    per_arm = jax.vmap(per_caps, in_axes=(None, None, 0, 0, 0))
    d = per_arm(centres, radii, caps.a, caps.b, caps.radius)  # (2, K, S)
    return jnp.where(valid[None, None], d, jnp.inf).min(axis=2)


def true_env_distance(caps: Capsules, centres, radii, valid) -> jax.Array:
    """(2,) per-arm minimum signed distance [m] from capsules (2, K) to spheres (S,); +inf if
    no sphere is valid."""
    return _env_capsule_distances(caps, centres, radii, valid).min(axis=1)


def true_self_distance(caps: Capsules) -> jax.Array:
    """() minimum signed distance [m] between the two arms' capsules."""
    return capsule_pair_distances(caps).min()


def exact_distances(caps: Capsules, capsule_frame, centres, radii, valid):
    """(d_env (2,), d_self (), nearest part): the two metrics' distances and the
    `first_contact` code of the part nearer to contact (module docstring)."""
    env = _env_capsule_distances(caps, centres, radii, valid)  # (2, K)
    d_env, d_self = env.min(axis=1), capsule_pair_distances(caps).min()
    flat = jnp.argmin(env.reshape(-1))
    arm, cap = flat // env.shape[1], flat % env.shape[1]
    link = jnp.asarray(capsule_frame, jnp.int32)[cap]
    part = jnp.where(d_self < jnp.min(d_env), SELF_CONTACT, 10 * arm + link)
    return d_env, d_self, part.astype(jnp.int32)


def update_metrics(
    m: RolloutMetrics, *, t, dt, d_env, d_self, lam, mu, pos_error, accel, accel_valid,
    status, iterations, q, part=-1,
) -> RolloutMetrics:  # fmt: skip
    """Folds one control step into the accumulators (`part`: `exact_distances`' code)."""
    d_min = jnp.minimum(jnp.min(d_env), d_self)
    hit = d_min < 0
    first = hit & ~jnp.isfinite(m.first_collision_s)
    return dataclasses.replace(
        m,
        first_contact=jnp.where(first, jnp.int32(part), m.first_contact),
        min_d_env=jnp.minimum(m.min_d_env, jnp.min(d_env)),
        min_d_self=jnp.minimum(m.min_d_self, d_self),
        collision_steps=m.collision_steps + hit.astype(jnp.int32),
        first_collision_s=jnp.where(
            hit & ~jnp.isfinite(m.first_collision_s), t, m.first_collision_s
        ),
        under_lambda_s=m.under_lambda_s + dt * (jnp.min(d_env) < lam),
        under_mu_s=m.under_mu_s + dt * (d_self < mu),
        sum_pos_error=m.sum_pos_error + pos_error,
        max_accel=jnp.where(accel_valid, jnp.maximum(m.max_accel, accel), m.max_accel),
        status_counts=m.status_counts.at[status].add(1),
        sum_iterations=m.sum_iterations + iterations,
        max_iterations=jnp.maximum(m.max_iterations, iterations),
        diverged=m.diverged | ~jnp.all(jnp.isfinite(q)),
        steps=m.steps + 1,
    )


def summary(m: RolloutMetrics) -> dict[str, jax.Array]:
    """The reported metrics as a flat dict of arrays (batched if `m` is)."""
    return {
        "min_d_env": m.min_d_env,
        "min_d_self": m.min_d_self,
        "collision_free": m.collision_steps == 0,
        "collision_steps": m.collision_steps,
        "first_collision_s": m.first_collision_s,
        "first_contact": m.first_contact,
        "under_lambda_s": m.under_lambda_s,
        "under_mu_s": m.under_mu_s,
        "mean_pos_error": m.mean_pos_error,
        "max_accel": m.max_accel,
        "solved": m.status_counts[..., 0],
        "infeasible": m.status_counts[..., 1],
        "max_iter": m.status_counts[..., 2],
        "invalid_input": m.status_counts[..., 3],
        "mean_iterations": m.mean_iterations,
        "max_iterations": m.max_iterations,
        "diverged": m.diverged,
    }


def trajectory_metrics(robot, q, targets, centres, radii, valid, dt, lam, mu, status,
                       iterations) -> dict[str, np.ndarray]:  # fmt: skip
    """The rollout metrics (same definitions, `update_metrics`) of a recorded trajectory, e.g.
    from the real-time loop: q (T, 14) where the controller acted, targets (T, 2, 3),
    obstacles centres (T, S, 3), radii (S,), valid (S,), statuses and iterations (T,) (status
    codes beyond the solver's four count as invalid input)."""
    q, targets, centres = jnp.asarray(q), jnp.asarray(targets), jnp.asarray(centres)
    status, iterations = jnp.asarray(status, jnp.int32), jnp.asarray(iterations, jnp.int32)
    m = _trajectory_metrics(robot, q, targets, centres, jnp.asarray(radii), jnp.asarray(valid),
                            dt, lam, mu, status, iterations)  # fmt: skip
    return {k: np.asarray(v) for k, v in m.items()}


@jax.jit
def _trajectory_metrics(robot, q, targets, centres, radii, valid, dt, lam, mu, status, iterations):
    from gms_jax.robot import capsules_world, tcp_pose

    dtype = q.dtype
    tcp = jax.vmap(lambda x: tcp_pose(robot, x)[0])(q)  # (T, 2, 3)

    def body(c, k):
        m, prev, prev2 = c
        caps = capsules_world(robot, q[k])
        accel = jnp.max(jnp.linalg.norm(tcp[k] - 2 * prev + prev2, axis=-1)) / dt**2
        d_env, d_self, part = exact_distances(caps, robot.arms.capsule_frame, centres[k], radii,
                                              valid)  # fmt: skip
        m = update_metrics(
            m, t=k * dt, dt=dt, d_env=d_env, d_self=d_self, lam=lam, mu=mu, part=part,
            pos_error=jnp.sum(jnp.linalg.norm(tcp[k] - targets[k], axis=-1)), accel=accel,
            accel_valid=k >= 2, status=jnp.minimum(status[k], 3), iterations=iterations[k],
            q=q[k],
        )  # fmt: skip
        return (m, tcp[k], prev), None

    init = (init_metrics(dtype), tcp[0], tcp[0])
    (m, _, _), _ = jax.lax.scan(body, init, jnp.arange(q.shape[0]))
    return summary(m)
