"""Batched MJX rollouts of the paper's QP with exact distances: control steps per second.

    python experiments/bench_rollout.py --out $OUT/bench_rollout.json   # on a GPU
    python experiments/bench_rollout.py --batches 16 64 --steps 20      # CPU smoke

Prints one JSON object (also merged into results/bench_rollout.json under the platform's key).
`ctrl_steps_per_s` = batch x steps / wall time of one jitted, vmapped rollout (`paper`
scenario, physics mode, log-barrier QP, exact distances over the perceived cloud), after
compilation, with Table I's constraint rows (`constants.ENV_ROWS` per arm, `SELF_ROWS`).
The split times each part of one control step alone, vmapped over the same batch:
perception (cloud sampling + filters), IK (q_de), distances (d_env + d_self with gradients),
QP (assembly + solve), physics (the MJX substeps). `bound_ctrl_steps_per_s` is
the rate that distances + physics alone allow at the split batch (4,096 on a GPU, else the
largest of --batches). On a CPU the rollouts and the physics part run in blocks of 64
(`gms_jax.sim.rollout.vmap_rollouts`: larger batched MJX calls can deadlock jaxlib 0.10's
LAPACK kernels there).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp

from gms_jax.bench import merge_results, platform_info, time_fn
from gms_jax.constants import ENV_ROWS, SELF_ROWS
from gms_jax.control import Controller, QPParams, evaluate_distances, solve_box_qp
from gms_jax.control.problem import assemble, barrier_rows, task_increment
from gms_jax.geometry import ExactCapsuleDistance
from gms_jax.perception import observe
from gms_jax.robot import ik_dls
from gms_jax.sim.rollout import (
    RolloutConfig,
    initial_data,
    physics_step,
    rollout,
    vmap_rollouts,
)
from gms_jax.sim.scenario import obstacles_at, paper_scenario, targets_at
from gms_jax.sim.scene import SimConfig, make_scene


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("results/bench_rollout.json"))
    parser.add_argument("--batches", type=int, nargs="+", default=[1024, 4096, 16384])
    parser.add_argument("--split-batch", type=int, default=None,
                        help="batch of the time split (default: 4,096 on a GPU, else the "
                             "largest of --batches)")  # fmt: skip
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--env-rows", type=int, default=ENV_ROWS, help="rows per arm (Table I's)")
    parser.add_argument("--self-rows", type=int, default=SELF_ROWS)
    args = parser.parse_args()

    scene = make_scene(SimConfig(mode="physics"))
    robot = scene.robot
    model = ExactCapsuleDistance(robot)
    rows = {"env_rows": args.env_rows, "self_rows": args.self_rows}
    ctrl = Controller(robot=robot, distance=model, **rows)
    params = QPParams.create(dtype=robot.dtype)
    scn = paper_scenario(robot)
    cfg = RolloutConfig()
    out = {**platform_info(), "dtype": str(robot.dtype), "steps": args.steps,
           "n_substeps": scene.cfg.n_substeps, "control_dt": scene.cfg.control_dt,
           "points_per_obstacle": cfg.points_per_obstacle, **rows}  # fmt: skip

    def batched_rollout(keys):
        one = lambda k: rollout(scene, ctrl, params, scn, k, args.steps, cfg)[1]  # noqa: E731
        return vmap_rollouts(one, scene)(keys)

    run = jax.jit(batched_rollout)
    rates = {}
    for b in args.batches:
        keys = jax.random.split(jax.random.PRNGKey(0), b)
        t = time_fn(run, keys, reps=args.reps, warmup=1)
        rates[str(b)] = b * args.steps / t["median_s"]
        out[f"rollout_{b}_s"] = t["median_s"]
        out[f"compile_{b}_s"] = t["compile_s"]
    out["ctrl_steps_per_s"] = rates

    # Split at one batch size: each component alone, vmapped.
    b = args.split_batch or (4096 if out["platform"] == "gpu" else max(args.batches))
    keys = jax.random.split(jax.random.PRNGKey(1), b)
    q = jnp.broadcast_to(scn.q0.astype(robot.dtype), (b, 14))
    t0 = jnp.zeros(b, robot.dtype)

    def perceive(k, q, t):
        centres, radii, valid = obstacles_at(scn, t)
        return observe(k, robot, q, centres, radii, valid, n_per_obstacle=cfg.points_per_obstacle)

    points, mask = jax.jit(jax.vmap(perceive))(keys, q, t0)

    def ik(q, t):
        return ik_dls(robot, q, *targets_at(scn, t), iters=cfg.ik_iters).q

    def dist(q, p, m):
        return evaluate_distances(model, q, p, m, **rows)

    def qp(q, d, t):
        pos, rot = targets_at(scn, t)
        dq_task = task_increment(robot, params, q, pos, rot)
        pr = assemble(robot, params, q, q, dq_task, barrier_rows(params, d))
        return solve_box_qp(pr.h, pr.g, pr.A, pr.b, pr.lo, pr.hi, pr.row_mask).x

    data = jax.vmap(lambda q: initial_data(scene, q))(q)

    def physics(data, q):
        return physics_step(scene, data, q, q + 0.001)[1]

    d = jax.jit(jax.vmap(dist))(q, points, mask)
    split = {
        "perception": time_fn(jax.jit(jax.vmap(perceive)), keys, q, t0, reps=args.reps * 3),
        "ik": time_fn(jax.jit(jax.vmap(ik)), q, t0, reps=args.reps * 3),
        "distances": time_fn(jax.jit(jax.vmap(dist)), q, points, mask, reps=args.reps * 3),
        "qp": time_fn(jax.jit(jax.vmap(qp)), q, d, t0, reps=args.reps * 3),
        "physics": time_fn(jax.jit(vmap_rollouts(physics, scene)), data, q, reps=args.reps * 3),
    }
    out["split_batch"] = b
    out["split_ms"] = {k: v["median_s"] * 1e3 for k, v in split.items()}
    bound = b / (split["distances"]["median_s"] + split["physics"]["median_s"])
    out["bound_ctrl_steps_per_s"] = bound
    if str(b) in rates:
        out["fraction_of_bound"] = rates[str(b)] / bound
    out["goals"] = {"ctrl_steps_per_s_4096": 1e5, "fraction_of_bound": 0.8}
    section = "gpu" if out["platform"] == "gpu" else "cpu"
    print(json.dumps(merge_results(args.out, section, out), indent=2))


if __name__ == "__main__":
    main()
