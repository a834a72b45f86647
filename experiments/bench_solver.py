"""QP solver core vs jaxopt BoxOSQP on the safety filter's problem class (issue 3).

    python experiments/bench_solver.py                 # CPU figures -> results/bench_solver.json
    python experiments/bench_solver.py --pin-cpu 1     # latency with the process on one core
    python experiments/bench_solver.py --out $OUT/bench_solver.json   # e.g. on a GPU

Prints one JSON object: the results file with this platform's section replaced. Problems:
n = 14, m = 3, diagonal Hessian 1e-2..1e2, random (partly sparse) rows, feasible by
construction (the generator of tests/test_solver.py). Definitions:
- single_p50_us / single_p99_us: one jitted `solve_box_qp` call on one problem (a different
  problem each call), wall clock with block_until_ready, after warm-up; dispatch_floor_* is a
  jitted function with the same inputs and outputs doing no work, the floor of this host.
- boxosqp_*: jaxopt.BoxOSQP (rows and box stacked as l <= C x <= u) on the same problems,
  jitted, with the settings in `boxosqp_config`; its accuracy is reported next to its speed.
- batches[*].qps: problems per second of the jitted, vmapped solver at that batch size;
  ratio_vs_boxosqp compares with BoxOSQP vmapped on the same batch (its while loop runs to the
  slowest member, like ours). boxosqp_jaxopt_defaults repeats that with jaxopt's defaults.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

if "--pin-cpu" in sys.argv:  # before jax starts its threads, so that they all inherit it
    os.sched_setaffinity(0, {int(sys.argv[sys.argv.index("--pin-cpu") + 1])})

import json
import time

import jax
import jax.numpy as jnp
import numpy as np
from jaxopt import BoxOSQP

from gms_jax.bench import merge_results, platform_info, time_fn
from gms_jax.bench.qp_problems import random_feasible
from gms_jax.control import solver as S


def boxosqp_solve(h, g, A, b, lo, hi, *, tol, maxiter):
    m, n = A.shape
    C = jnp.concatenate([A, jnp.eye(n, dtype=A.dtype)])
    lo_c = jnp.concatenate([b, lo])
    hi_c = jnp.concatenate([jnp.full(m, jnp.inf, A.dtype), hi])
    sol = BoxOSQP(tol=tol, maxiter=maxiter).run(
        params_obj=(jnp.diag(h), g), params_eq=C, params_ineq=(lo_c, hi_c)
    )
    return sol.params.primal[0], sol.state.iter_num, sol.state.status


def latency_us(fn, problems, calls):
    """p50 / p99 / min of one call each on `calls` different problems (device arrays)."""
    for args in problems[:20]:
        jax.block_until_ready(fn(*args))
    samples = []
    for k in range(calls):
        args = problems[k % len(problems)]
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        samples.append(time.perf_counter() - t0)
    us = np.asarray(samples) * 1e6
    return {
        "p50": float(np.median(us)),
        "p99": float(np.percentile(us, 99)),
        "min": float(us.min()),
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("results/bench_solver.json"))
    parser.add_argument("--dtype", choices=["float64", "float32"], default=None)
    parser.add_argument("--calls", type=int, default=5000)
    parser.add_argument("--batches", type=int, nargs="+", default=[1024, 16384])
    parser.add_argument("--boxosqp-tol", type=float, default=1e-3)  # jaxopt's default
    parser.add_argument("--boxosqp-maxiter", type=int, default=200)  # issue 3's measurement
    parser.add_argument("--pin-cpu", type=int, default=None)
    parser.add_argument("--reps", type=int, default=5)
    args = parser.parse_args()
    info = platform_info()
    platform = "gpu" if info["platform"] == "gpu" else "cpu"
    dtype = args.dtype or ("float64" if platform == "cpu" else "float32")
    section = platform if args.pin_cpu is None else f"{platform}_pinned"
    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    P = [
        a.astype(dtype) for a in random_feasible(np.random.default_rng(0), max(*args.batches, 2000))
    ]
    box_cfg = {"tol": args.boxosqp_tol, "maxiter": args.boxosqp_maxiter}

    ours_one = jax.jit(S.solve_box_qp)
    box_one = jax.jit(lambda *a: boxosqp_solve(*a, **box_cfg))
    floor_one = jax.jit(
        lambda h, g, A, b, lo, hi: S.QPSolution(
            x=g,
            y=b,
            status=jnp.int32(0),
            iterations=jnp.int32(0),
            kkt_residual=h[0],
            max_violation=lo[0],
        )
    )
    problems = [tuple(jnp.asarray(a[i]) for a in P) for i in range(2000)]
    single = latency_us(ours_one, problems, args.calls)
    floor = latency_us(floor_one, problems, args.calls)
    box_single = latency_us(box_one, problems[:300], 300)

    batches = []
    ours_vm = jax.jit(jax.vmap(S.solve_box_qp))
    box_vm = jax.jit(jax.vmap(lambda *a: boxosqp_solve(*a, **box_cfg)))
    for batch in args.batches:
        data = tuple(jnp.asarray(a[:batch]) for a in P)
        t_ours = time_fn(ours_vm, *data, reps=args.reps)
        t_box = time_fn(box_vm, *data, reps=max(2, args.reps // 2), warmup=1)
        sol = ours_vm(*data)
        x_box, it_box, st_box = box_vm(*data)
        batches.append(
            {
                "batch": batch,
                "qps": batch / t_ours["median_s"],
                "boxosqp_qps": batch / t_box["median_s"],
                "ratio_vs_boxosqp": t_box["median_s"] / t_ours["median_s"],
                "max_iterations": int(sol.iterations.max()),
                "solved_frac": float(jnp.mean(sol.status == S.SOLVED)),
                "boxosqp_max_iterations": int(it_box.max()),
                "boxosqp_solved_frac": float(jnp.mean(st_box == BoxOSQP.SOLVED)),
                "boxosqp_max_abs_err_vs_ours": float(jnp.abs(x_box - sol.x).max()),
                "compile_s": t_ours["compile_s"],
            }
        )
    # jaxopt's own defaults (tol 1e-3, maxiter 4000) at the smaller batch: its accuracy-limited
    # configuration above stops at 200 iterations with many problems unsolved.
    batch = min(args.batches)
    data = tuple(jnp.asarray(a[:batch]) for a in P)
    box_default = jax.jit(jax.vmap(lambda *a: boxosqp_solve(*a, tol=1e-3, maxiter=4000)))
    t_def = time_fn(box_default, *data, reps=1, warmup=1)
    x_def, it_def, st_def = box_default(*data)
    x_ours = ours_vm(*data).x
    ours_qps = next(r["qps"] for r in batches if r["batch"] == batch)
    default_cfg = {
        "tol": 1e-3,
        "maxiter": 4000,
        "batch": batch,
        "qps": batch / t_def["median_s"],
        "ratio_vs_ours": t_def["median_s"] * ours_qps / batch,
        "max_iterations": int(it_def.max()),
        "solved_frac": float(jnp.mean(st_def == BoxOSQP.SOLVED)),
        "max_abs_err_vs_ours": float(jnp.abs(x_def - x_ours).max()),
    }
    result = {
        **info,
        "dtype": dtype,
        "cpu_affinity": sorted(os.sched_getaffinity(0)),
        "problem": {"n": 14, "m": 3, "generator": "gms_jax.bench.qp_problems.random_feasible"},
        "single_p50_us": single["p50"],
        "single_p99_us": single["p99"],
        "single_min_us": single["min"],
        "dispatch_floor_p50_us": floor["p50"],
        "dispatch_floor_p99_us": floor["p99"],
        "boxosqp_single_p50_us": box_single["p50"],
        "boxosqp_single_p99_us": box_single["p99"],
        "ratio_vs_boxosqp_single_p50": box_single["p50"] / single["p50"],
        "boxosqp_config": box_cfg,
        "boxosqp_jaxopt_defaults": default_cfg,
        "max_iterations": max(r["max_iterations"] for r in batches),
        "batches": batches,
        "goal_single_p99_us": 50.0,
        "goal_ratio_vs_boxosqp_vmap": 100.0,
    }
    doc = merge_results(args.out, section, result)
    print(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
