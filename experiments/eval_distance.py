"""Evaluates a distance checkpoint on its held-out set (also run at the end of training).

    python experiments/eval_distance.py outputs/distance/env/<run> [--size 48] [--seed 1000]

Writes eval.json, eval.md and error_vs_distance.png next to the checkpoint and prints the JSON.
"""

import argparse
import json
from pathlib import Path

from gms_jax import xla_cache
from gms_jax.distance.checkpoint import CheckpointError, read_manifest
from gms_jax.distance.evaluate import evaluate_checkpoint
from gms_jax.robot import load_dual_arm


def main():
    xla_cache.enable()
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument(
        "--size",
        type=int,
        default=None,
        help="held-out configurations (env, default 48) or samples (self, 20000)",
    )
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--testset-dir", type=Path, default=Path("outputs/testsets"))
    args = parser.parse_args()
    try:
        kind = read_manifest(args.checkpoint)["kind"]
    except CheckpointError as e:
        parser.error(str(e))
    size = args.size or {"env": 48, "self": 20000}[kind]
    record = evaluate_checkpoint(args.checkpoint, load_dual_arm(), size, args.seed,
                                 args.testset_dir)  # fmt: skip
    print(json.dumps(record, indent=2, default=float))


if __name__ == "__main__":
    main()
