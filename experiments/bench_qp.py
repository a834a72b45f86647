"""The safety-filter QP: our structured solver against SciPy SLSQP and jaxopt BoxOSQP.

    python experiments/bench_qp.py                     # CPU -> results/bench_qp.json ("cpu")
    python experiments/bench_qp.py --out $OUT/bench_qp.json   # on a GPU -> section "gpu"

Problems are the paper's QP (Eq. 4-5, barrier rows in the paper's form) assembled from the real
robot at random states with an obstacle sphere near a hand: the exact distances are computed
first, so every timing is "one solve, distances given". Prints one JSON object.

CPU (float64, as SciPy): `cpu_single_p50_us` / `cpu_single_p99_us`, one jitted
`solve_box_qp` call per problem (JAX's per-call dispatch included, ~25-30 us of it on a 2-core
VM); `cpu_sequential_compute_us`, the in-graph cost of one solve (problems solved one after
another inside one jitted `lax.map`, as a fused controller step pays it);
`slsqp_single_p50_us`, SciPy SLSQP on the
same problems to convergence (`slsqp_maxiter2_p50_us`: maxiter 2, as the paper ran it);
`jaxopt_single_p50_us`, jaxopt BoxOSQP (maxiter 200) jitted; `ratio_vs_slsqp` =
slsqp p50 / ours p50. GPU (float32): `gpu_qps_per_s` at batch 1,024 / 16,384 / 131,072 and
`gpu_ratio_vs_jaxopt_boxosqp` at 16,384 (BoxOSQP time / ours), for `solve_box_qp` vmapped and
(`_pallas`) for `pallas_qp.solve_box_qp_batch`, the same method with its Newton loop in one
Pallas kernel, with its agreement with the vmapped solve (x, status, iterations). Both:
`max_abs_dx_jaxopt_vs_ours`, BoxOSQP's largest |dx| from ours, and `_solved` over the problems
ours solves (on the infeasible ones BoxOSQP stops at maxiter, ours gives the least-violating step).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from gms_jax import robot as R
from gms_jax.bench import merge_results, platform_info, time_fn
from gms_jax.control import solver
from gms_jax.control.pallas_qp import solve_box_qp_batch
from gms_jax.control.params import QPParams
from gms_jax.control.problem import (
    QPProblem,
    assemble,
    barrier_rows,
    evaluate_distances,
    task_increment,
)
from gms_jax.control.slsqp import slsqp_qp
from gms_jax.geometry import ExactCapsuleDistance

N_CLOUD = 32


def make_problems(robot, n: int, seed: int = 0) -> QPProblem:
    """n assembled QPs: random q inside the limits, q_de and TCP targets near q, a sphere of
    cloud points 10-25 cm from one hand (so barrier rows are active in a fair share)."""
    params = QPParams.create(dtype=robot.dtype)
    model = ExactCapsuleDistance(robot)
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    q = jax.random.uniform(k[0], (n, 14), robot.dtype, robot.q_min, robot.q_max)
    q_de = q + 0.05 * jax.random.normal(k[1], (n, 14), robot.dtype)
    direction = jax.random.normal(k[2], (n, 3), robot.dtype)
    direction /= jnp.linalg.norm(direction, axis=1, keepdims=True)
    reach = jax.random.uniform(k[3], (n, 1), robot.dtype, 0.10, 0.25)
    unit = jax.random.normal(jax.random.PRNGKey(seed + 1), (N_CLOUD, 3), robot.dtype)
    sphere = 0.03 * unit / jnp.linalg.norm(unit, axis=1, keepdims=True)

    def one(q, q_de, direction, reach, arm):
        p, _ = R.tcp_pose(robot, q)
        points = p[arm] + direction * reach + sphere
        dist = evaluate_distances(model, q, points, jnp.ones(N_CLOUD, bool))
        dq_task = task_increment(robot, params, q, *R.tcp_pose(robot, q_de))
        return assemble(robot, params, q, q_de, dq_task, barrier_rows(params, dist))

    return jax.jit(jax.vmap(one))(q, q_de, direction, reach, jnp.arange(n) % 2)


def _solve(p: QPProblem) -> solver.QPSolution:
    return solver.solve_box_qp(p.h, p.g, p.A, p.b, p.lo, p.hi, p.row_mask)


def _boxosqp_solver():
    from jaxopt import BoxOSQP

    osqp = BoxOSQP(maxiter=200, tol=1e-4, jit=True)

    def solve(p: QPProblem):
        n = p.h.shape[0]
        A = jnp.concatenate([p.A, jnp.eye(n, dtype=p.h.dtype)])
        lower = jnp.concatenate([jnp.where(p.row_mask, p.b, -jnp.inf), p.lo])
        upper = jnp.concatenate([jnp.full_like(p.b, jnp.inf), p.hi])
        out = osqp.run(params_obj=(jnp.diag(p.h), p.g), params_eq=A, params_ineq=(lower, upper))
        return out.params.primal[0], out.state.iter_num

    return solve


def _take(problems: QPProblem, i: int) -> QPProblem:
    return jax.tree.map(lambda x: x[i], problems)


def _latencies_us(fn, problems: QPProblem, n_calls: int) -> np.ndarray:
    n = problems.h.shape[0]
    singles = [_take(problems, i) for i in range(n)]
    jax.block_until_ready(fn(singles[0]))  # compile
    out = np.empty(n_calls)
    for k in range(n_calls):
        p = singles[k % n]
        t0 = time.perf_counter()
        jax.block_until_ready(fn(p))
        out[k] = (time.perf_counter() - t0) * 1e6
    return out


def _dx_vs_boxosqp(x_osqp, sols: solver.QPSolution) -> dict:
    """BoxOSQP's largest |dx| from ours: over all problems, and over those ours solves (on the
    infeasible ones BoxOSQP stops at its maxiter and ours returns the least-violating step, so
    the two need not agree there)."""
    dx = np.abs(np.asarray(x_osqp - sols.x)).max(axis=-1)
    solved = np.asarray(sols.status) == solver.SOLVED
    at_solved = float(dx[solved].max()) if solved.any() else None
    return {"max_abs_dx_jaxopt_vs_ours": float(dx.max()),
            "max_abs_dx_jaxopt_vs_ours_solved": at_solved}  # fmt: skip


def cpu_section(n_problems: int, n_calls: int) -> dict:
    jax.config.update("jax_enable_x64", True)
    robot = R.load_dual_arm(dtype=jnp.float64)
    problems = make_problems(robot, n_problems)
    ours = jax.jit(_solve)
    lat = _latencies_us(ours, problems, n_calls)
    sols = jax.vmap(_solve)(problems)
    # In-graph cost of one solve (no per-call dispatch): problems solved one after another
    # inside one jitted lax.map, as a fused controller step pays it.
    sequential = jax.jit(lambda ps: jax.lax.map(_solve, ps).x)
    t_seq = time_fn(sequential, problems, reps=10)["median_s"]
    compute_us = t_seq / n_problems * 1e6
    boxosqp = jax.jit(_boxosqp_solver())
    lat_osqp = _latencies_us(boxosqp, problems, min(n_calls, 500))
    osqp_x, osqp_iters = jax.vmap(_boxosqp_solver())(problems)
    slsqp, slsqp2, err = [], [], []
    for i in range(n_problems):
        p = _take(problems, i)
        t0 = time.perf_counter()
        x = slsqp_qp(p, maxiter=100, ftol=1e-10)
        slsqp.append((time.perf_counter() - t0) * 1e6)
        t0 = time.perf_counter()
        slsqp_qp(p, maxiter=2)
        slsqp2.append((time.perf_counter() - t0) * 1e6)
        if int(sols.status[i]) == solver.SOLVED:
            err.append(np.abs(np.asarray(sols.x[i]) - x).max())
    status = np.bincount(np.asarray(sols.status), minlength=4)
    p50 = float(np.percentile(lat, 50))
    return {
        **platform_info(),
        "dtype": "float64",
        "problems": n_problems,
        "calls": n_calls,
        "status_counts_ok_infeasible_maxiter_invalid": status.tolist(),
        "active_rows_mean": float(np.mean(np.asarray(sols.y > 0).sum(axis=1))),
        "max_newton_iterations": int(np.asarray(sols.iterations).max()),
        "cpu_single_p50_us": p50,
        "cpu_single_p99_us": float(np.percentile(lat, 99)),
        "cpu_single_max_us": float(lat.max()),
        "cpu_sequential_compute_us": compute_us,
        "slsqp_single_p50_us": float(np.percentile(slsqp, 50)),
        "slsqp_maxiter2_p50_us": float(np.percentile(slsqp2, 50)),
        "jaxopt_single_p50_us": float(np.percentile(lat_osqp, 50)),
        "jaxopt_max_iterations": int(np.asarray(osqp_iters).max()),
        "ratio_vs_slsqp": float(np.percentile(slsqp, 50)) / p50,
        "ratio_vs_slsqp_maxiter2": float(np.percentile(slsqp2, 50)) / p50,
        "ratio_vs_slsqp_compute": float(np.percentile(slsqp, 50)) / compute_us,
        "ratio_vs_jaxopt_single": float(np.percentile(lat_osqp, 50)) / p50,
        "max_abs_dx_vs_slsqp_solved": float(np.max(err)) if err else None,
        **_dx_vs_boxosqp(osqp_x, sols),
        "goals": {"ratio_vs_slsqp": 100, "cpu_single_p99_us": 50},
    }


def _solve_pallas(p: QPProblem) -> solver.QPSolution:
    return solve_box_qp_batch(p.h, p.g, p.A, p.b, p.lo, p.hi, p.row_mask)


def gpu_section(batches: list[int], reps: int) -> dict:
    robot = R.load_dual_arm(dtype=jnp.float32)
    pool = make_problems(robot, 16384)
    ours = jax.jit(jax.vmap(_solve))
    pallas = jax.jit(_solve_pallas)
    out = {**platform_info(), "dtype": "float32"}
    qps, qps_pallas = {}, {}
    for b in batches:
        problems = jax.tree.map(lambda x, b=b: jnp.resize(x, (b, *x.shape[1:])), pool)
        t = time_fn(ours, problems, reps=reps)
        qps[str(b)] = b / t["median_s"]
        out[f"batch_{b}_s"] = t["median_s"]
        t = time_fn(pallas, problems, reps=reps)
        qps_pallas[str(b)] = b / t["median_s"]
        out[f"pallas_batch_{b}_s"] = t["median_s"]
        out[f"pallas_compile_{b}_s"] = t["compile_s"]
    out["gpu_qps_per_s"] = qps
    out["gpu_qps_per_s_pallas"] = qps_pallas
    sols = ours(pool)
    sols_p = pallas(pool)
    out |= {
        "pallas_max_abs_dx_vs_vmap": float(np.abs(np.asarray(sols_p.x - sols.x)).max()),
        "pallas_same_status": float(np.mean(np.asarray(sols_p.status == sols.status))),
        "pallas_same_iterations": float(np.mean(np.asarray(sols_p.iterations == sols.iterations))),
    }
    boxosqp = jax.jit(jax.vmap(_boxosqp_solver()))
    t_ours = time_fn(ours, pool, reps=reps)["median_s"]
    t_osqp = time_fn(boxosqp, pool, reps=max(3, reps // 3))["median_s"]
    x_osqp, iters = boxosqp(pool)
    out |= {
        "boxosqp_16384_s": t_osqp,
        "ours_16384_s": t_ours,
        "gpu_ratio_vs_jaxopt_boxosqp": t_osqp / t_ours,
        "gpu_ratio_vs_jaxopt_boxosqp_pallas": t_osqp / out["pallas_batch_16384_s"],
        "boxosqp_max_iterations": int(np.asarray(iters).max()),
        "max_newton_iterations": int(np.asarray(sols.iterations).max()),
        "status_counts_ok_infeasible_maxiter_invalid": np.bincount(
            np.asarray(sols.status), minlength=4
        ).tolist(),
        **_dx_vs_boxosqp(x_osqp, sols),
        "goals": {"gpu_qps_per_s_131072": 1e8, "gpu_ratio_vs_jaxopt_boxosqp": 50},
    }
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("results/bench_qp.json"))
    parser.add_argument("--problems", type=int, default=200)
    parser.add_argument("--calls", type=int, default=3000)
    parser.add_argument("--reps", type=int, default=20)
    args = parser.parse_args()
    if jax.default_backend() == "gpu":
        section, result = "gpu", gpu_section([1024, 16384, 131072], args.reps)
    else:
        section, result = "cpu", cpu_section(args.problems, args.calls)
    print(json.dumps(merge_results(args.out, section, result), indent=2))


if __name__ == "__main__":
    main()
