"""Sweep throughput: one batched sweep against the same parameter sets run one jitted call each.

    python experiments/bench_sweep.py --out $OUT/bench_sweep.json      # on a GPU (625 x 16)
    python experiments/bench_sweep.py --sets 4 --seeds 2 --duration 1  # CPU smoke

Prints one JSON object (merged into results/bench_sweep.json under the platform's key):
`sweep_wall_s` for sets x seeds rollouts of the `paper` scenario length (grid over lambda, mu,
alpha, beta; exact distances; kinematic mode; perception noise 2 mm so the seeds differ),
compile excluded and reported apart; `rollouts_per_s`; and `ratio_vs_loop`: the time of the same
work as one jitted call per parameter set (vmapped over its seeds only, the compile paid once),
measured on `--loop-sets` sets and scaled to all of them, over the sweep's time.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from gms_jax.bench import merge_results, platform_info
from gms_jax.sweep import SweepSpec, plan, run_sweep
from gms_jax.sweep.run import _shard, make_runner, rollout_inputs


def grid_axes(sets: int):
    per = max(1, round(sets**0.25))
    return [
        {"name": "lambda_env", "low": 0.03, "high": 0.15, "num": per},
        {"name": "mu_self", "low": 0.03, "high": 0.15, "num": per},
        {"name": "alpha", "low": 0.5, "high": 20.0, "num": per, "log": True},
        {"name": "beta", "low": 0.1, "high": 10.0, "num": per, "log": True},
    ]


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("results/bench_sweep.json"))
    parser.add_argument("--sets", type=int, default=625)
    parser.add_argument("--seeds", type=int, default=16)
    parser.add_argument("--duration", type=float, default=18.0)
    parser.add_argument("--loop-sets", type=int, default=8)
    args = parser.parse_args()
    spec = SweepSpec(axes=grid_axes(args.sets), seeds=args.seeds, duration_s=args.duration,
                     noise_std=0.002, scenario="paper")  # fmt: skip
    p = plan(spec)
    out = {**platform_info(), "sets": p.n_sets, "seeds": spec.seeds, "rollouts": p.n_rollouts,
           "control_steps": p.n_steps, "method": spec.method, "mode": spec.mode}  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        first = run_sweep(spec, Path(tmp) / "warm", progress=False, max_chunks=1)
        out["first_chunk_with_compile_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        result = run_sweep(spec, Path(tmp) / "timed", progress=True)  # compiled: same digest
        wall = time.perf_counter() - t0
    out.update(sweep_wall_s=wall, chunk_size=result["chunk_size"], n_chunks=result["n_chunks"],
               rollouts_per_s=p.n_rollouts / wall,
               first_chunk_rollouts=first["chunk_size"])  # fmt: skip
    # Baseline: one jitted call per parameter set (its seeds vmapped), compiled once.
    runner = make_runner(plan(SweepSpec(**{**spec.to_dict(), "chunk_size": spec.seeds})))
    n = min(args.loop_sets, p.n_sets)
    calls = []
    for s in range(n + 1):  # the first call compiles
        rows = np.arange(s * spec.seeds, (s + 1) * spec.seeds)
        params, seeds = _shard(rollout_inputs(p, rows), 1)
        t0 = time.perf_counter()
        jax.block_until_ready(runner(params, seeds))
        calls.append(time.perf_counter() - t0)
    per_set = float(np.median(calls[1:]))
    out.update(loop_per_set_s=per_set, loop_estimated_s=per_set * p.n_sets,
               ratio_vs_loop=per_set * p.n_sets / wall,
               goals={"sweep_wall_s_10000": 300, "ratio_vs_loop": 50})  # fmt: skip
    section = "gpu" if out["platform"] == "gpu" else "cpu"
    print(json.dumps(merge_results(args.out, section, out), indent=2))


if __name__ == "__main__":
    main()
