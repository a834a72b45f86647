"""Exact distance labels per second (the training-data engine of the distance networks).

    python experiments/bench_geometry.py            # CPU figures -> results/bench_geometry.json
    python experiments/bench_geometry.py --out $OUT/bench_geometry.json   # e.g. on a GPU

Prints one JSON object: the results file with this platform's section replaced. Definitions:
- env_labels_per_s: configurations x points per second, each label holding the exact minimum
  signed distance from *both* arms (12 capsules each) to the point, float32, with every
  configuration having its own points (as training data do); the rate per arm is twice that.
- self_labels_per_s: configurations per second, each label the exact minimum over the 144
  capsule pairs between the arms.
- d_env_grad_per_s / d_self_grad_per_s: the same with the closest pair and gradient w.r.t. q
  (what a controller needs), env with a masked cloud.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from gms_jax import robot as R
from gms_jax.bench import merge_results, platform_info, time_fn
from gms_jax.geometry import oracle as O

SIZES = {  # (configurations, points per configuration), self-batch
    "cpu": {"env": [(64, 512), (128, 1024)], "self": [4096, 16384]},
    "gpu": {"env": [(1024, 4096), (4096, 4096), (8192, 8192)], "self": [65536, 262144, 1048576]},
}


def env_rate(robot, b, n, key, reps):
    kq, kp = jax.random.split(key)
    q = jax.random.uniform(kq, (b, 14), minval=robot.q_min, maxval=robot.q_max)
    points = jax.random.uniform(
        kp, (b, n, 3), minval=jnp.array([-0.6, -1.2, -0.1]), maxval=jnp.array([0.9, 0.6, 1.1])
    )
    labels = jax.jit(jax.vmap(O.env_labels, in_axes=(None, 0, 0)))
    t = time_fn(labels, robot, q, points, reps=reps)
    mask = jnp.ones(n, bool)
    grad = jax.jit(jax.vmap(lambda q, p: O.d_env(robot, q, p, mask).d, in_axes=(0, 0)))
    tg = time_fn(grad, q, points, reps=reps)
    return {
        "configs": b,
        "points": n,
        "labels_time_s": t["median_s"],
        "compile_s": t["compile_s"],
        "env_labels_per_s": b * n / t["median_s"],
        "d_env_grad_per_s": b * n / tg["median_s"],
    }


def self_rate(robot, b, key, reps):
    q = jax.random.uniform(key, (b, 14), minval=robot.q_min, maxval=robot.q_max)
    labels = jax.jit(jax.vmap(lambda q: O.self_distance_matrix(robot, q).min()))
    t = time_fn(labels, q, reps=reps)
    grad = jax.jit(jax.vmap(lambda q: O.d_self(robot, q).grad_q))
    tg = time_fn(grad, q, reps=reps)
    return {
        "configs": b,
        "labels_time_s": t["median_s"],
        "compile_s": t["compile_s"],
        "self_labels_per_s": b / t["median_s"],
        "d_self_grad_per_s": b / tg["median_s"],
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("results/bench_geometry.json"))
    parser.add_argument("--reps", type=int, default=10)
    args = parser.parse_args()
    info = platform_info()
    section = "gpu" if info["platform"] == "gpu" else "cpu"
    robot = R.load_dual_arm(dtype=jnp.float32)
    key = jax.random.PRNGKey(0)
    env = [env_rate(robot, b, n, key, args.reps) for b, n in SIZES[section]["env"]]
    slf = [self_rate(robot, b, key, args.reps) for b in SIZES[section]["self"]]
    best_env = max(env, key=lambda r: r["env_labels_per_s"])
    best_self = max(slf, key=lambda r: r["self_labels_per_s"])
    result = {
        **info,
        "dtype": "float32",
        "env_labels_per_s": best_env["env_labels_per_s"],
        "self_labels_per_s": best_self["self_labels_per_s"],
        "d_env_grad_per_s": best_env["d_env_grad_per_s"],
        "d_self_grad_per_s": best_self["d_self_grad_per_s"],
        "env_sizes": env,
        "self_sizes": slf,
        "goal_env_labels_per_s_gpu": 1e8,
    }
    doc = merge_results(args.out, section, result)
    print(json.dumps(doc, indent=2))
    return np.isfinite(result["env_labels_per_s"])


if __name__ == "__main__":
    main()
