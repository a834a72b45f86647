"""Replay one randomised scenario of a Table I run, to see why it failed.

Table I names its colliding scenarios by index (`compare._which`); `replay(cfg, index)` rebuilds
scenario `index` of the same configuration (the same keys: `compare.setup`), runs every method
and distance model of `cfg` on it with per-step records (`evaluate.trace`), and adds what the
table cannot show: the distance from each arm to the nearest point of the cloud the controller
perceived (`d_cloud`, exact capsules against the masked points) beside the exact distance to
the obstacles' surfaces (`d_env`). With noise-free surface points d_cloud >= d_env, and their
difference at contact is the perception gap: a contact with a large gap is the sparse cloud's,
one with d_cloud ~ d_env the controller's.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from gms_jax.config import CompareConfig
from gms_jax.geometry import ExactCapsuleDistance
from gms_jax.sim.compare import controllers, distance_models, forced_contact, setup
from gms_jax.sim.evaluate import trace
from gms_jax.sim.metrics import contact_name


@dataclass(frozen=True)
class Replay:
    """One method on the replayed scenario.

    Attributes:
        t: (T,) time [s].
        d_env: (T, 2) exact distance of each arm to the obstacles [m].
        d_cloud: (T, 2) exact distance of each arm to the nearest perceived point [m]
            (+inf where the masked cloud is empty).
        d_self: (T,) exact arm-arm distance [m].
        rows: (T, R) the controller's own row distances (env left, env right, self) [m].
        env_rows: env rows per arm in `rows`.
        metrics: the rollout's metrics (`metrics.summary`, as in Table I).
    """

    t: np.ndarray
    d_env: np.ndarray
    d_cloud: np.ndarray
    d_self: np.ndarray
    rows: np.ndarray
    env_rows: int
    metrics: dict

    def contact(self) -> dict:
        """First contact: time, what touched, depth, and the perception gap there."""
        m = self.metrics
        out = {"collision_free": bool(m["collision_free"]), "first_contact":
               contact_name(int(m["first_contact"])), "min_d_env": float(m["min_d_env"]),
               "min_d_self": float(m["min_d_self"])}  # fmt: skip
        if not m["collision_free"]:
            k = int(np.argmax(np.minimum(self.d_env.min(1), self.d_self) < 0))
            arm = int(np.argmin(self.d_env[k]))
            gap = self.d_cloud[k, arm] - self.d_env[k, arm]
            out |= {"first_collision_s": float(self.t[k]), "arm": ("left", "right")[arm],
                    "d_env_at_contact": float(self.d_env[k, arm]),
                    "d_cloud_at_contact": float(self.d_cloud[k, arm]),
                    "perception_gap_at_contact": float(gap)}  # fmt: skip
        return out


def replay(cfg: CompareConfig, index: int) -> tuple[dict[str, Replay], bool]:
    """Scenario `index` of cfg's randomised set, every method of cfg on it (the paper-form row
    included when cfg.paper_form), and whether contact is forced there (`forced_contact`)."""
    if not 0 <= index < cfg.n_random:
        raise ValueError(f"index must be in [0, n_random = {cfg.n_random}), got {index} "
                         "(n_random fixes the keys: use the run's own)")  # fmt: skip
    su = setup(cfg)
    robot = su.scene.robot
    scenario = jax.tree.map(lambda x: x[index], su.randomized)
    times = np.arange(su.n_steps) * cfg.control_dt
    forced = bool(np.asarray(forced_contact(su.randomized, jnp.asarray(times, robot.dtype)))[index])
    cloud = jax.jit(jax.vmap(ExactCapsuleDistance(robot).d_env))
    out = {}
    for name, ctrl in controllers(cfg, robot, distance_models(cfg, robot)).items():
        rec, m = trace(su.scene, ctrl, su.params, scenario, su.keys[index], su.n_steps,
                       su.rollout)  # fmt: skip
        d_cloud, _ = cloud(rec.q, rec.points, rec.mask)
        out[name] = Replay(t=times, d_env=np.asarray(rec.d_env), d_cloud=np.asarray(d_cloud),
                           d_self=np.asarray(rec.d_self), rows=np.asarray(rec.info.d),
                           env_rows=ctrl.env_rows * (2 if ctrl.opposed_rows else 1),
                           metrics=m)  # fmt: skip
    return out, forced
