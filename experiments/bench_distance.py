"""The cost of each `DistanceModel`: learned networks against the exact capsule geometry.

    python experiments/bench_distance.py                    # CPU -> results/bench_distance.json
    python experiments/bench_distance.py --out $OUT/bench_distance.json   # on a GPU

Prints one JSON object (merged into the results file under the platform's key). Both models
are timed in the same run on the same inputs, each as the controller calls it: d_env value and
gradient w.r.t. q for both arms over a masked cloud (`env_evals_per_s` = configurations x
points per second; the network runs on every point of each arm, its gradient at the per-link
minimisers), and d_self value and gradient (`self_evals_per_s`, configurations per second),
in chunks of `--self-chunk` configurations (`jax.lax.map`: a pairwise self network holds
144 pair activations per configuration, ~70 KiB in float32, and 2^20 at once would not fit
a card).
Networks (random weights; the speed does not depend on them): the paper's 4 x 256 with the
paper's inputs (`learned`) and the configs' defaults (`learned_default`: `configs/net/env.yaml`
and `self.yaml`, i.e. the forward kinematics inside the networks and the self network's pair
heads), or the checkpoints given. `ratio_exact_over_<model>` > 1 means
the network is faster.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
from omegaconf import OmegaConf

from gms_jax import robot as R
from gms_jax.bench import merge_results, platform_info, time_fn
from gms_jax.config import from_hydra
from gms_jax.constants import PROJECT_ROOT
from gms_jax.distance import LearnedDistance, NetConfig, make_net
from gms_jax.distance.kinematic import KinematicChain
from gms_jax.geometry import ExactCapsuleDistance

SIZES = {  # (configurations, points), self configurations
    "cpu": {"env": [(16, 256), (64, 512)], "self": [4096]},
    "gpu": {"env": [(1024, 256), (4096, 128), (4096, 1024)], "self": [65536, 1048576]},
}


def random_networks(robot, env_cfg: NetConfig, self_cfg: NetConfig) -> LearnedDistance:
    key = jax.random.PRNGKey(0)
    arm = robot.arms
    chain = KinematicChain.from_robot(robot)
    env = make_net(env_cfg, arm.q_min[0], arm.q_max[0], chain)
    slf = make_net(self_cfg, robot.q_min, robot.q_max, chain)
    return LearnedDistance(robot=robot, env_params=env.init(key, jnp.zeros(7), jnp.zeros(3)),
                           self_params=slf.init(key, jnp.zeros(14)), env_net=env,
                           self_net=slf)  # fmt: skip


def config_net(kind: str) -> NetConfig:
    """The architecture of `configs/net/<kind>.yaml`: what `train_distance.py net=<kind>
    train=gpu` trains (the CPU profile narrows the hidden layers)."""
    return from_hydra(NetConfig, OmegaConf.load(PROJECT_ROOT / "configs" / "net" / f"{kind}.yaml"))


def chunked(fn, batch: int, chunk: int):
    """fn vmapped over a batch, in sequential chunks of `chunk` when the batch is larger."""
    if batch <= chunk:
        return jax.vmap(fn)
    if batch % chunk:
        raise ValueError(f"batch {batch} is not a multiple of the chunk {chunk}")
    return lambda q: jax.lax.map(fn, q, batch_size=chunk)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("results/bench_distance.json"))
    parser.add_argument("--env-checkpoint", type=Path, default=None)
    parser.add_argument("--self-checkpoint", type=Path, default=None)
    parser.add_argument("--reps", type=int, default=10)
    parser.add_argument(
        "--self-chunk",
        type=int,
        default=65536,
        help="d_self configurations per vmapped call (larger batches: lax.map)",
    )
    args = parser.parse_args()
    info = platform_info()
    section = "gpu" if info["platform"] == "gpu" else "cpu"
    robot = R.load_dual_arm(dtype=jnp.float32)
    if args.env_checkpoint and args.self_checkpoint:
        learned = {"learned": LearnedDistance.from_checkpoints(robot, args.env_checkpoint,
                                                               args.self_checkpoint)}  # fmt: skip
    else:
        paper = [NetConfig(kind=k, features="sincos") for k in ("env", "self")]
        learned = {"learned": random_networks(robot, *paper),
                   "learned_default": random_networks(robot, config_net("env"),
                                                      config_net("self"))}  # fmt: skip
    models = {**learned, "exact": ExactCapsuleDistance(robot)}
    nets = {name: {"env": m.env_net.cfg.to_dict(), "self": m.self_net.cfg.to_dict()}
            for name, m in learned.items()}  # fmt: skip
    out = {
        **info,
        "dtype": "float32",
        "networks": nets,
        "self_chunk": args.self_chunk,
        "env": [],
        "self": [],
    }
    key = jax.random.PRNGKey(1)
    for b, n in SIZES[section]["env"]:
        kq, kp = jax.random.split(jax.random.fold_in(key, b * n))
        q = jax.random.uniform(kq, (b, 14), minval=robot.q_min, maxval=robot.q_max)
        points = jax.random.uniform(kp, (b, n, 3), minval=jnp.array([-0.6, -1.2, -0.1]),
                                    maxval=jnp.array([0.9, 0.6, 1.1]))  # fmt: skip
        mask = jnp.ones((b, n), bool)
        row = {"configs": b, "points": n}
        for name, model in models.items():
            fn = jax.jit(jax.vmap(model.d_env))
            t = time_fn(fn, q, points, mask, reps=args.reps)
            row[f"{name}_env_evals_per_s"] = b * n / t["median_s"]
            row[f"{name}_time_ms"] = 1e3 * t["median_s"]
        for name in learned:
            row[f"ratio_exact_over_{name}"] = row["exact_time_ms"] / row[f"{name}_time_ms"]
        out["env"].append(row)
    for b in SIZES[section]["self"]:
        q = jax.random.uniform(jax.random.fold_in(key, b), (b, 14), minval=robot.q_min,
                               maxval=robot.q_max)  # fmt: skip
        row = {"configs": b}
        for name, model in models.items():
            t = time_fn(jax.jit(chunked(model.d_self, b, args.self_chunk)), q, reps=args.reps)
            row[f"{name}_self_evals_per_s"] = b / t["median_s"]
            row[f"{name}_time_ms"] = 1e3 * t["median_s"]
        for name in learned:
            row[f"ratio_exact_over_{name}"] = row["exact_time_ms"] / row[f"{name}_time_ms"]
        out["self"].append(row)
    print(json.dumps(merge_results(args.out, section, out), indent=2))


if __name__ == "__main__":
    main()
