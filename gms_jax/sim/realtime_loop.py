"""The exported controller driving C MuJoCo in wall-clock time (one robot, the real rate).

Per control period: read q from the simulated robot, hand the controller the camera cloud and
the targets of the scenario at that time, apply dq through the FR3's joint-position interface
(the reference ramps from q to q + dq over the physics substeps with the velocity fed forward,
as `rollout.physics_step`), step C MuJoCo, then sleep to the next tick. The controller is the
numpy `gms_jax.realtime.Controller`; its deadline is the period, and a late step is a hold.

Everything that is not the controller or the physics (scenario, camera clouds, the metrics) is
computed before or after the timed loop, with JAX. The camera sees the obstacles only (points
on the robot would be removed by the filter; the bench measures that cost).
"""

from __future__ import annotations

import gc
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from gms_jax import constants as C
from gms_jax.perception.cloud import sample_obstacle_cloud
from gms_jax.provenance import atomic_write_text, cpu_name, git_revision
from gms_jax.sim.metrics import trajectory_metrics
from gms_jax.sim.scenario import Scenario, obstacles_at, targets_at
from gms_jax.sim.scene import SimConfig, make_scene

# QPParams fields written per control period: rescaled when the loop runs at another rate.
PER_PERIOD = ("dq_min", "dq_max", "task_clip")


@dataclass
class LoopResult:
    """Outcome of one real-time run.

    Attributes:
        rate_hz: control rate; steps: control steps run; wall_s: loop wall time [s].
        deadline_misses: steps whose controller missed its deadline (hold returned).
        late_ticks: periods whose work (controller + physics) overran the period.
        latency_us: (steps,) controller step latency [us].
        status: (steps,) controller statuses; metrics: rollout metrics (exact geometry).
        q, targets, obstacles: per step, for recordings.
    """

    rate_hz: float
    steps: int
    wall_s: float
    deadline_misses: int
    late_ticks: int
    latency_us: np.ndarray
    status: np.ndarray
    metrics: dict
    q: np.ndarray = field(repr=False)
    targets: np.ndarray = field(repr=False)
    obstacles: np.ndarray = field(repr=False)
    points: list = field(repr=False)


def per_period_params(bundle_params: dict, bundle_dt: float, dt: float) -> dict:
    """The bundle's per-period bounds rescaled from its period to dt (same rad/s)."""
    return {k: np.asarray(bundle_params[k]) * (dt / bundle_dt) for k in PER_PERIOD}


def camera_clouds(scenario: Scenario, times: np.ndarray, n_per_obstacle: int, seed: int,
                  noise_std: float = 0.0) -> list[np.ndarray]:  # fmt: skip
    """Per time, the valid obstacle points (n_i, 3) the cameras see [m]."""

    def one(key, t):
        centres, radii, valid = obstacles_at(scenario, t)
        return sample_obstacle_cloud(key, centres, radii, valid, n_per_obstacle=n_per_obstacle,
                                     noise_std=noise_std)  # fmt: skip

    keys = jax.random.split(jax.random.PRNGKey(seed), len(times))
    pts, mask = jax.jit(jax.vmap(one))(keys, jnp.asarray(times))
    pts, mask = np.asarray(pts, np.float64), np.asarray(mask)
    return [p[m] for p, m in zip(pts, mask, strict=True)]


def run_loop(controller, scenario: Scenario, *, rate_hz: float, duration_s: float,
             physics_dt: float | None = None, n_per_obstacle: int = 128, seed: int = 0,
             realtime: bool = True, progress=None) -> LoopResult:  # fmt: skip
    """Runs the scenario with `controller` (a `gms_jax.realtime.Controller`) in wall-clock time.

    Args:
        rate_hz: control rate; the controller's per-period bounds must already be for it.
        duration_s: scenario time to run [s].
        physics_dt: MuJoCo timestep (default: the period, at most 5 ms).
        realtime: sleep to each tick (False runs as fast as possible, for tests).
        progress: optional callable(k, n) for a progress bar.
    """
    dt = 1.0 / rate_hz
    physics_dt = physics_dt or dt / max(1, round(dt / 0.005))
    scene = make_scene(SimConfig(control_dt=dt, physics_dt=physics_dt))
    m = scene.mj_model
    d = mujoco.MjData(m)
    n_steps = round(duration_s / dt)
    times = np.arange(n_steps) * dt
    tp, tr = jax.jit(jax.vmap(lambda t: targets_at(scenario, t)))(jnp.asarray(times))
    targets = np.concatenate([np.asarray(tr), np.asarray(tp)[..., None]], -1)  # (T, 2, 3, 4)
    poses = np.zeros((n_steps, 2, 4, 4))
    poses[..., :3, :] = targets
    poses[..., 3, 3] = 1.0
    centres = jax.jit(jax.vmap(lambda t: obstacles_at(scenario, t)[0]))(jnp.asarray(times))
    centres = np.asarray(centres)
    clouds = camera_clouds(scenario, times, n_per_obstacle, seed)
    qadr = np.asarray(scene.robot.qpos_adr)
    q0 = np.asarray(scenario.q0, np.float64)
    d.qpos[qadr] = q0
    fingers = [i for i in range(m.nq) if i not in set(qadr)]
    d.qpos[fingers] = C.FINGER_OPEN
    d.ctrl[scene.ctrl_arm] = q0
    d.ctrl[scene.ctrl_fingers] = C.FINGER_OPEN
    mocap = scene.mocap
    n_sub = scene.cfg.n_substeps
    ff = scene.feedforward / dt
    controller.reset()
    qs = np.zeros((n_steps, 14))
    latency = np.zeros(n_steps)
    status = np.zeros(n_steps, np.int32)
    iterations = np.zeros(n_steps, np.int32)
    late = 0
    mujoco.mj_forward(m, d)
    # What exists now (JAX, MuJoCo, the scenario) is never collected: the collector then
    # scans only what the loop allocates, so a full collection cannot stall a step.
    gc.collect()
    gc.freeze()
    t0 = time.perf_counter()
    for k in range(n_steps):
        tick = t0 + k * dt
        n_obs = min(len(mocap), centres.shape[1])
        d.mocap_pos[mocap[:n_obs]] = centres[k, :n_obs]
        q = d.qpos[qadr].copy()
        dq, info = controller.step(q, clouds[k], poses[k], stamp=time.monotonic())
        qs[k], latency[k], status[k], iterations[k] = (
            q,
            info.latency_s,
            info.status,
            info.iterations,
        )
        offset = ff * dq
        for j in range(n_sub):
            d.ctrl[scene.ctrl_arm] = q + dq * (j / n_sub) + offset
            mujoco.mj_step(m, d)
        if time.perf_counter() > tick + dt:
            late += 1
        elif realtime:
            while (wait := tick + dt - time.perf_counter()) > 0:
                time.sleep(wait if wait > 2e-4 else 0)
        if progress is not None:
            progress(k, n_steps)
    wall = time.perf_counter() - t0
    gc.unfreeze()
    from gms_jax.realtime import DEADLINE_MISSED

    p = controller.p
    metrics = trajectory_metrics(
        scene.robot, qs, np.asarray(tp), centres, np.asarray(scenario.obstacle_radius),
        np.asarray(scenario.obstacle_valid), dt, float(p["lambda_env"]), float(p["mu_self"]),
        status, iterations,
    )  # fmt: skip
    return LoopResult(
        rate_hz=rate_hz, steps=n_steps, wall_s=wall,
        deadline_misses=int(np.sum(status == DEADLINE_MISSED)), late_ticks=late,
        latency_us=latency * 1e6, status=status, metrics=metrics, q=qs, targets=np.asarray(tp),
        obstacles=centres, points=clouds,
    )  # fmt: skip


def run_rates(bundle: Path, rates, duration_s: float, candidates, points_per_obstacle: int,
              seed: int, out_dir: Path, rerun: bool, progress: bool,
              process: dict | None = None) -> dict:  # fmt: skip
    """Runs the paper scenario with the bundle at each rate (per-period bounds rescaled);
    writes realtime.json, realtime.md, latency.png (and .rrd files) to out_dir; returns the
    summary (per rate: misses, late ticks, latency percentiles, statuses, metrics; `process`,
    the caller's `gms_jax.realtime.process` setup, recorded beside them)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from tqdm import tqdm

    from gms_jax.realtime import Controller, native
    from gms_jax.robot import load_dual_arm
    from gms_jax.sim.scenario import paper_scenario

    robot = load_dual_arm()
    scenario = paper_scenario(robot, duration_s=duration_s)
    summary = {"bundle": str(bundle), "git_revision": git_revision(), "cpu": cpu_name(),
               "duration_s": duration_s, "candidates": candidates,
               "kernels": native.available(), "simd": native.simd(),
               **({} if process is None else {"process": process}), "rates": {}}  # fmt: skip
    out_dir.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for rate in rates:
        base = Controller.from_bundle(bundle)
        dt = 1.0 / rate
        params = per_period_params(base.p, base.control_period_s, dt)
        rt = Controller(base.bundle, candidates=candidates, deadline_s=dt, params=params)
        bar = tqdm(total=round(duration_s * rate), desc=f"{rate:g} Hz", disable=not progress)
        res = run_loop(rt, scenario, rate_hz=rate, duration_s=duration_s,
                       n_per_obstacle=points_per_obstacle, seed=seed,
                       progress=lambda k, n, bar=bar: bar.update(1))  # fmt: skip
        bar.close()
        lat = res.latency_us
        m = {k: float(v) for k, v in res.metrics.items()}
        summary["rates"][str(rate)] = {
            "period_us": 1e6 * dt, "steps": res.steps, "wall_s": res.wall_s,
            "deadline_misses": res.deadline_misses, "late_ticks": res.late_ticks,
            "latency_p50_us": float(np.percentile(lat, 50)),
            "latency_p99_us": float(np.percentile(lat, 99)), "latency_max_us": float(lat.max()),
            "status_counts": np.bincount(res.status, minlength=7).tolist(), "metrics": m,
        }  # fmt: skip
        ax.hist(lat, bins=60, alpha=0.6, label=f"{rate:g} Hz (period {1e6 * dt:.0f} us)")
        if rerun:
            from gms_jax.viz.recording import record_loop

            record_loop(out_dir / f"realtime_{rate:g}hz.rrd", robot, res, scenario, dt)
    ax.set_xlabel("controller step latency [us]")
    ax.set_ylabel("steps")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_dir / "latency.png", dpi=110)
    plt.close(fig)
    atomic_write_text(out_dir / "realtime.json", json.dumps(summary, indent=2))
    atomic_write_text(out_dir / "realtime.md", realtime_table(summary))
    return summary


def realtime_table(summary: dict) -> str:
    """Markdown table of `run_rates`' summary."""
    lines = ["# Real-time loop (C MuJoCo, wall clock, paper scenario)", "",
             "| rate | steps | deadline misses | late ticks | latency p50 / p99 / max [us] | "
             "collision-free | min d_env [m] | min d_self [m] | mean pos error [m] | "
             "max accel [m/s^2] |", "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for rate, r in summary["rates"].items():
        m = r["metrics"]
        lines.append(
            f"| {float(rate):g} Hz | {r['steps']} | {r['deadline_misses']} | {r['late_ticks']} | "
            f"{r['latency_p50_us']:.0f} / {r['latency_p99_us']:.0f} / {r['latency_max_us']:.0f} | "
            f"{'yes' if m['collision_free'] else 'NO'} | {m['min_d_env']:.4f} | "
            f"{m['min_d_self']:.4f} | {m['mean_pos_error']:.4f} | {m['max_accel']:.2f} |"
        )
    return "\n".join(lines) + "\n"
