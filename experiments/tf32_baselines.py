"""What a GPU's TF32 matmul does to the penalty baselines, emulated on any device.

    python experiments/tf32_baselines.py [--n 64] [--device-default]
                                      # -> results/tf32_baselines.json

Table I's dawn_ik and collision_ik (exact distances, kinematic mode, Table I's rows) on the `paper`
scenario and the first n of Table I's randomised scenarios (seed 0), once as they are and once
with the inputs of their Gauss-Newton products rounded to TF32 (`Controller(emulate_tf32=True)`,
`gms_jax.numerics.tf32_round`): on an NVIDIA GPU XLA's default float32 matmul rounds its inputs
so, and Table I's earlier GPU run (results/compare_gpu_1000_bodies/, before gms_jax set full
precision) had these baselines at 17.6 % and 79.1 % collision-free. `--device-default` adds a
third variant, the whole rollout under `jax.default_matmul_precision("default")` as that run had
it: on a GPU its own TF32, the check of the emulation (on a CPU the same as `float32`). Prints one
JSON object: per method and variant the collision-free rate, mean position error, max accel and
min d_env.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
from pathlib import Path

import jax
import numpy as np

from gms_jax.bench import platform_info
from gms_jax.config import CompareConfig
from gms_jax.provenance import atomic_write_text
from gms_jax.sim.compare import controllers, distance_models, setup
from gms_jax.sim.evaluate import evaluate

METHODS = ("dawn_ik", "collision_ik")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=64, help="randomised scenarios")
    parser.add_argument(
        "--device-default",
        action="store_true",
        help="also run under the device's default matmul precision",
    )
    parser.add_argument("--out", type=Path, default=Path("results/tf32_baselines.json"))
    args = parser.parse_args()
    cfg = CompareConfig(methods=list(METHODS), n_random=args.n, paper_form=False, rerun=False)
    su = setup(cfg)
    robot = su.scene.robot
    paper = jax.tree.map(lambda x: x[None], su.paper)
    paper_key = jax.random.PRNGKey(cfg.seed)[None]
    entries = controllers(cfg, robot, distance_models(cfg, robot))
    result = platform_info() | {"n_random": args.n, "methods": {}}
    # (name, emulate_tf32, matmul precision of the whole rollout; None: gms_jax's "highest")
    variants = [("float32", False, None), ("tf32_gauss_newton", True, None)]
    if args.device_default:
        variants.append(("device_default_precision", False, "default"))
    for m in METHODS:
        for variant, tf32, precision in variants:
            ctrl = dataclasses.replace(entries[m], emulate_tf32=tf32)
            rows = {}
            runs = (("paper", paper, paper_key), ("randomized", su.randomized, su.keys))
            for name, scn, k in runs:
                with (jax.default_matmul_precision(precision) if precision
                      else contextlib.nullcontext()):  # fmt: skip
                    r = evaluate(su.scene, ctrl, su.params, scn, k, su.n_steps, su.rollout)
                rows[name] = {
                    "collision_free": float(np.mean(r["collision_free"])),
                    "mean_pos_error": float(np.mean(r["mean_pos_error"])),
                    "max_accel": float(np.mean(r["max_accel"])),
                    "min_d_env": float(np.min(r["min_d_env"])),
                }
            result["methods"].setdefault(m, {})[variant] = rows
            print(m, variant, json.dumps(rows), flush=True)
    atomic_write_text(args.out, json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
