"""Pipeline stage: the safety filter on the paper's start configuration with an obstacle placed
inside lambda, stepped kinematically (q <- q + dq): the distance must rise back above lambda."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from gms_jax import constants as C
from gms_jax import robot as R
from gms_jax.config import PipelineConfig
from gms_jax.control import solver
from gms_jax.control.controllers import Controller, Observation
from gms_jax.control.params import QPParams
from gms_jax.geometry import ExactCapsuleDistance
from gms_jax.pipeline.geometry_stage import fibonacci_sphere
from gms_jax.pipeline.stage import StageResult

VARIANTS = {  # label: (method, barrier form)
    "log_barrier_qp (paper row)": ("log_barrier_qp", "paper"),
    "log_barrier_qp (log row)": ("log_barrier_qp", "log"),
    "cbf_qp": ("cbf_qp", "paper"),
    "dawn_ik": ("dawn_ik", "paper"),
    "unfiltered": ("unfiltered", "paper"),
}


def kinematic_steps(ctrl: Controller, params: QPParams, obs: Observation, n_steps: int):
    """n_steps of q <- q + dq with a fixed target and cloud; returns per-step StepInfo."""

    def body(carry, _):
        q, state = carry
        dq, (state, info) = ctrl.step(params, state, obs.replace(q=q))
        return (q + dq, state), info

    (q, _), infos = jax.lax.scan(body, (obs.q, ctrl.init()), None, length=n_steps)
    return q, infos


def run(cfg: PipelineConfig, out_dir: Path) -> StageResult:
    f = cfg.filter
    robot = R.load_dual_arm(cfg.robot.mjcf_path, dtype=jnp.dtype(cfg.robot.dtype))
    model = ExactCapsuleDistance(robot)
    params = QPParams.create(dtype=robot.dtype)
    q0 = jnp.asarray(C.Q_HOME, robot.dtype)
    p, r = R.tcp_pose(robot, q0)
    centre = np.asarray(p[0]) + np.array([0.0, 0.0, -f.obstacle_below_tcp])
    points = jnp.asarray(fibonacci_sphere(f.n_points, centre, C.OBSTACLE_RADIUS), robot.dtype)
    obs = Observation(
        q=q0, q_de=q0, target_pos=p, target_rot=r, points=points, mask=jnp.ones(f.n_points, bool)
    )
    lam = float(params.lambda_env)
    traces, rows, first_above, statuses = {}, [], {}, {}
    unknown = set(f.variants) - set(VARIANTS)
    if unknown:
        raise ValueError(
            f"filter.variants: unknown {sorted(unknown)}; choose from {list(VARIANTS)}"
        )
    for label in f.variants:
        method, barrier = VARIANTS[label]
        ctrl = Controller(robot=robot, distance=model, method=method, barrier=barrier)
        _, infos = jax.jit(kinematic_steps, static_argnums=3)(ctrl, params, obs, f.n_steps)
        d = np.asarray(infos.d[:, 0], np.float64)  # left-arm env distance at each step's q_c
        traces[label] = d
        above = np.nonzero(d >= lam)[0]
        first_above[label] = int(above[0]) if above.size else None
        statuses[label] = np.bincount(np.asarray(infos.status), minlength=4).tolist()
        rows.append(
            (
                label,
                f"d: {d[0]:.3f} -> {d[-1]:.3f} m (min {d.min():.3f}), first step "
                f">= lambda: {first_above[label]}, statuses [ok, infeasible, max-iter, "
                f"invalid] = {statuses[label]}",
            )
        )
    fig, ax = plt.subplots(figsize=(7, 4))
    for label, d in traces.items():
        ax.plot(d, marker=".", label=label)
    ax.axhspan(0, lam, color="tab:red", alpha=0.08, label="below lambda")
    ax.axhline(lam, color="k", ls="--", lw=1)
    ax.set(
        xlabel="control step",
        ylabel="d_env left [m]",
        ylim=(0, None),
        title=f"Obstacle {f.obstacle_below_tcp:.2f} m under the left TCP, target = start pose",
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    figure = out_dir / "filter_recovery.png"
    fig.savefig(figure, dpi=110)
    plt.close(fig)
    paper = "log_barrier_qp (paper row)"
    checks = {}
    if paper in traces:
        first = first_above[paper]
        checks[f"paper's QP lifts d_env above lambda within {f.recover_within} steps"] = (
            first is not None and first <= f.recover_within
        )
    checks |= {
        "start is inside lambda (the scenario tests something)": bool(
            min(d[0] for d in traces.values()) < lam
        ),
        "no hold on bad input in any variant": all(
            s[solver.INVALID_INPUT] == 0 for s in statuses.values()
        ),
    }
    if "unfiltered" in traces:
        checks["unfiltered stays inside lambda (the filter is what moves the arm)"] = bool(
            traces["unfiltered"].max() < lam
        )
    metrics = {
        "lambda_m": lam,
        "first_step_above_lambda": first_above,
        "statuses": statuses,
        "d_env_left_m": {k: v.round(5).tolist() for k, v in traces.items()},
    }
    return StageResult("safety filter recovery", metrics, rows, [figure], checks)
