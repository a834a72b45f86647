"""rerun recordings of recorded rollouts. rerun-sdk is imported here only, inside the function,
so the package runs where it is absent (GPU machines)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gms_jax.robot import DualArm, capsules_world

ARM_RGB = ((255, 140, 0), (31, 119, 180))


def record_rollout(
    path: Path, robot: DualArm, record, obstacle_radius: np.ndarray, name: str, dt: float
) -> Path:
    """Writes an .rrd of one rollout: capsules, obstacles, masked cloud, targets, distances.

    Args:
        record: a `StepRecord` stacked over time (numpy).
        obstacle_radius: (4,) sphere radii [m].
    """
    import jax
    import jax.numpy as jnp
    import rerun as rr

    rec = rr.RecordingStream(application_id="gms_jax", recording_id=name)
    caps = jax.jit(jax.vmap(lambda q: capsules_world(robot, q)))(jnp.asarray(record.q))
    for k in range(record.q.shape[0]):
        rec.set_time("t", duration=float(k * dt))
        for arm in range(2):
            rec.log(
                f"robot/arm{arm}",
                rr.Capsules3D(
                    translations=np.asarray(caps.a[k, arm]),
                    lengths=np.linalg.norm(np.asarray(caps.b[k, arm] - caps.a[k, arm]), axis=-1),
                    radii=np.asarray(caps.radius[k, arm]),
                    quaternions=_segment_quats(
                        np.asarray(caps.a[k, arm]), np.asarray(caps.b[k, arm])
                    ),
                    colors=ARM_RGB[arm],
                ),
            )
        valid = record.obstacle_valid[k]
        rec.log(
            "world/obstacles",
            rr.Ellipsoids3D(
                centers=record.obstacles[k][valid],
                half_sizes=np.repeat(obstacle_radius[valid, None], 3, 1),
                colors=(220, 40, 40),
            ),
        )
        rec.log("world/cloud", rr.Points3D(record.points[k][record.mask[k]], radii=0.003))
        rec.log("world/targets", rr.Points3D(record.target[k], radii=0.01, colors=(0, 200, 0)))
        rec.log("distance/d_env_left", rr.Scalars(float(record.d_env[k, 0])))
        rec.log("distance/d_env_right", rr.Scalars(float(record.d_env[k, 1])))
        rec.log("distance/d_self", rr.Scalars(float(record.d_self[k])))
    rec.save(str(path))
    return path


def _segment_quats(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K, 4) xyzw quaternions turning +z onto each segment a -> b."""
    d = b - a
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    z = np.where(n > 1e-9, d / np.maximum(n, 1e-12), [0.0, 0.0, 1.0])
    axis = np.cross([0.0, 0.0, 1.0], z)
    w = 1.0 + z[:, 2]
    q = np.concatenate([axis, w[:, None]], axis=-1)
    flip = w < 1e-9  # z == -z_hat: any perpendicular axis
    q[flip] = [1.0, 0.0, 0.0, 0.0]
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def record_loop(path: Path, robot, res, scenario, dt: float) -> Path | None:
    """An .rrd of a real-time loop run (`sim.realtime_loop.LoopResult`), at most 40 frames per
    second; None where rerun-sdk is absent."""
    try:
        import rerun  # noqa: F401
    except ImportError:
        return None
    from types import SimpleNamespace

    from gms_jax.viz.recording import record_rollout

    n = max(len(p) for p in res.points)
    points = np.zeros((res.steps, max(n, 1), 3))
    mask = np.zeros((res.steps, max(n, 1)), bool)
    for k, p in enumerate(res.points):
        points[k, : len(p)], mask[k, : len(p)] = p, True
    import jax
    import jax.numpy as jnp

    from gms_jax.robot import capsules_world
    from gms_jax.sim.metrics import true_env_distance, true_self_distance

    radii, valid = jnp.asarray(scenario.obstacle_radius), jnp.asarray(scenario.obstacle_valid)

    def dist(q, c):
        caps = capsules_world(robot, q)
        return true_env_distance(caps, c, radii, valid), true_self_distance(caps)

    d_env, d_self = jax.jit(jax.vmap(dist))(jnp.asarray(res.q, robot.dtype),
                                            jnp.asarray(res.obstacles, robot.dtype))  # fmt: skip
    step = max(1, round(0.025 / dt))  # record at most 40 frames per second
    sl = slice(None, None, step)
    valid_k = np.broadcast_to(np.asarray(valid), res.obstacles[sl].shape[:2])
    rec = SimpleNamespace(q=res.q[sl], obstacles=res.obstacles[sl], obstacle_valid=valid_k,
                          points=points[sl], mask=mask[sl], target=res.targets[sl],
                          d_env=np.asarray(d_env)[sl], d_self=np.asarray(d_self)[sl])  # fmt: skip
    return record_rollout(path, robot, rec, np.asarray(radii), path.stem, dt * step)
