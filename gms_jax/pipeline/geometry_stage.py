"""Pipeline stage: load the robot, check kinematics against C MuJoCo, evaluate exact distances
on the paper's start configuration and on a random batch."""

from __future__ import annotations

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from gms_jax import constants as C
from gms_jax import robot as R
from gms_jax.config import PipelineConfig
from gms_jax.geometry import oracle as O
from gms_jax.pipeline.stage import StageResult
from gms_jax.viz import histogram_figure, scene_figure


def fibonacci_sphere(n: int, centre: np.ndarray, radius: float) -> np.ndarray:
    """(n, 3) near-uniform points on a sphere surface [m]."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5**0.5) * i
    rho = np.sqrt(1 - z**2)
    return centre + radius * np.stack([rho * np.cos(phi), rho * np.sin(phi), z], -1)


def _timed(fn, *args):
    jax.block_until_ready(fn(*args))  # compile
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def _mujoco_parity(m, robot, qs) -> float:
    """Max |p_jax - p_mujoco| [m] over link origins and TCPs of a batch of configurations."""
    frames = jax.jit(jax.vmap(R.fk, in_axes=(None, 0)))(robot, jnp.asarray(qs, robot.dtype))
    tcp = jax.jit(jax.vmap(R.tcp_pose, in_axes=(None, 0)))(robot, jnp.asarray(qs, robot.dtype))[0]
    bodies = [[m.body(C.prefixed(a, b)).id for b in C.LINK_BODIES] for a in C.ARMS]
    sites = [m.site(C.prefixed(a, C.TCP_SITE)).id for a in C.ARMS]
    d, worst = mujoco.MjData(m), 0.0
    for i, q in enumerate(qs):
        d.qpos[list(robot.qpos_adr)] = q
        mujoco.mj_kinematics(m, d)
        worst = max(worst, np.abs(np.asarray(frames.pos[i]) - d.xpos[bodies]).max())
        worst = max(worst, np.abs(np.asarray(tcp[i]) - d.site_xpos[sites]).max())
    return float(worst)


def run(cfg: PipelineConfig, out_dir: Path) -> StageResult:
    """Runs the stage and writes its figures under `out_dir`."""
    g = cfg.geometry
    right_base = None if cfg.robot.right_base is None else np.asarray(cfg.robot.right_base)
    m = R.load_mj_model(cfg.robot.mjcf_path, right_base)
    robot = R.dual_arm_from_mj(m, dtype=jnp.dtype(cfg.robot.dtype))
    rng = np.random.default_rng(cfg.seed)
    lo, hi = np.asarray(robot.q_min, np.float64), np.asarray(robot.q_max, np.float64)
    qs = rng.uniform(lo, hi, size=(g.n_random, C.N_JOINTS))

    # Start configuration, obstacles at the MJCF's home keyframe.
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    mujoco.mj_forward(m, d)
    spheres = [d.mocap_pos[m.body_mocapid[m.body(b).id]] for b in C.OBSTACLE_BODIES]
    cloud = np.concatenate(
        [fibonacci_sphere(g.sphere_points, c, C.OBSTACLE_RADIUS) for c in spheres]
    )
    q0 = jnp.asarray(C.Q_HOME, robot.dtype)
    env0 = jax.jit(O.d_env)(robot, q0, jnp.asarray(cloud, robot.dtype), None)
    self0 = jax.jit(O.d_self)(robot, q0)
    tcp0, _ = R.tcp_pose(robot, q0)

    # Random batch.
    qb = jnp.asarray(qs, robot.dtype)
    points = jnp.asarray(
        rng.uniform([-0.6, -1.2, 0.0], [0.9, 0.6, 1.0], (g.n_points, 3)), robot.dtype
    )
    env_b, t_env = _timed(
        jax.jit(jax.vmap(O.d_env, in_axes=(None, 0, None, None))), robot, qb, points, None
    )
    self_b, t_self = _timed(jax.jit(jax.vmap(O.d_self, in_axes=(None, 0))), robot, qb)
    parity = _mujoco_parity(m, robot, qs[: min(64, g.n_random)])
    limit_violations = int(np.count_nonzero(np.asarray(R.joint_limit_violation(robot, q0))))

    caps0 = R.capsules_world(robot, q0)
    name = lambda k: C.CAPSULES[int(k)]  # noqa: E731
    pairs = [
        (np.asarray(env0.p_robot[a]), np.asarray(env0.p_obstacle[a]), f"d_env {C.ARMS[a]}")
        for a in range(2)
    ]
    pairs.append((np.asarray(self0.p_left), np.asarray(self0.p_right), "d_self"))
    figures = [
        scene_figure(
            out_dir / "geometry_start.png",
            caps0,
            cloud,
            pairs,
            "Start configuration: capsules, obstacle points, closest pairs",
        ),
        histogram_figure(
            out_dir / "geometry_distances.png",
            {
                "d_self": np.asarray(self_b.d),
                "d_env left": np.asarray(env_b.d[:, 0]),
                "d_env right": np.asarray(env_b.d[:, 1]),
            },
            "signed distance [m]",
            f"Exact distances over {g.n_random} random configurations",
            vlines={"contact": 0.0, "lambda = 0.1": 0.1},
        ),
    ]
    tcp0_m = np.asarray(tcp0, np.float64).round(4)
    env0_m = np.asarray(env0.d, np.float64).round(5).tolist()
    env_caps = [name(k) for k in env0.capsule]
    self_pair = [name(self0.capsule[0]), name(self0.capsule[1])]
    collision_rate = float(np.mean(np.asarray(self_b.d) < 0))
    median_self = float(np.median(np.asarray(self_b.d)))
    metrics = {
        "dtype": cfg.robot.dtype,
        "fk_parity_vs_mujoco_m": parity,
        "start_tcp_m": tcp0_m.tolist(),
        "start_d_self_m": float(self0.d),
        "start_d_self_pair": self_pair,
        "start_d_env_m": env0_m,
        "start_d_env_capsule": env_caps,
        "start_joint_limit_violations": limit_violations,
        "random_d_self_collision_rate": collision_rate,
        "random_d_self_median_m": median_self,
        "random_batch": g.n_random,
        "random_cloud_points": g.n_points,
        "batch_d_env_s": t_env,
        "batch_d_self_s": t_self,
        "d_env_labels_per_s": g.n_random * g.n_points / t_env,
    }
    rows = [
        ("C MuJoCo parity (max link/TCP error)", f"{parity:.2e} m ({cfg.robot.dtype})"),
        ("start TCP left / right", "{} / {} m".format(*(tcp.tolist() for tcp in tcp0_m))),
        ("start d_self", "{:.4f} m (left {} - right {})".format(float(self0.d), *self_pair)),
        ("start d_env left / right", "{:.4f} / {:.4f} m ({} / {})".format(*env0_m, *env_caps)),
        ("joint-limit violations at start", str(limit_violations)),
        (
            f"random batch ({g.n_random} q)",
            f"d_self < 0 in {100 * collision_rate:.1f} %, median {median_self:.3f} m",
        ),
        ("batched d_env + grad", f"{g.n_random} q x {g.n_points} points in {t_env * 1e3:.1f} ms"),
        ("batched d_self + grad", f"{g.n_random} q in {t_self * 1e3:.1f} ms"),
    ]
    checks = {
        "kinematics match C MuJoCo": parity < (1e-5 if cfg.robot.dtype == "float32" else 1e-9),
        "start configuration is collision-free": bool(float(self0.d) > 0 and min(env0_m) > 0),
        "start configuration within joint limits": limit_violations == 0,
    }
    return StageResult("robot and exact geometry", metrics, rows, figures, checks)
