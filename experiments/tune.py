"""Gradient-based tuning of (alpha, beta, lambda, mu) through the rollout and the QP, compared
with a grid sweep's best set on the same held-out scenarios.

    python experiments/tune.py [--steps 20] [--scenarios 4] [--grid outputs/sweep/<run>]

Writes outputs/tune/<time>/tune.json (objective and parameters per step), history.png and,
with --grid, comparison.md: the tuned set and the grid's best set (its best_params.json), each
rerun on --held-out fresh randomised scenarios with 95 % intervals (`gms_jax.sweep.run_sweep`).
Kinematic mode (see `gms_jax/sweep/tune.py`).
"""

import argparse
import json
import time
from pathlib import Path

from gms_jax import xla_cache
from gms_jax.checks import positive_int
from gms_jax.sweep import Axis, SweepSpec, run_sweep
from gms_jax.sweep.analysis import check_sweep_dir, load_aggregate
from gms_jax.sweep.tune import TuneConfig, tune


def held_out(values: dict, cfg: TuneConfig, n: int, out: Path) -> dict:
    spec = SweepSpec(axes=tuple(Axis(name=k, values=(v,)) for k, v in values.items()),
                     scenario="randomized", seeds=n, seed0=cfg.seed0 + 2_000_000,
                     duration_s=cfg.duration_s, method=cfg.method, barrier=cfg.barrier,
                     env_rows=cfg.env_rows, self_rows=cfg.self_rows,
                     points_per_obstacle=cfg.points_per_obstacle,
                     ik_iters=cfg.ik_iters)  # fmt: skip
    res = run_sweep(spec, out, progress=False)
    a = load_aggregate(Path(res["aggregate"]))
    return {k: float(a[k][0]) for k in a}


def main():
    xla_cache.enable()
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--scenarios", type=int, default=4)
    parser.add_argument("--duration", type=float, default=3.0)
    parser.add_argument("--lr", type=float, default=0.1)
    parser.add_argument("--grid", type=Path, default=None, help="a finished sweep directory")
    parser.add_argument("--held-out", type=positive_int, default=8)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    if args.grid is not None:  # (read after tuning: checked before it)
        try:
            check_sweep_dir(args.grid, "best_params.json")
        except FileNotFoundError as e:
            parser.error(str(e))
    out = args.out or Path("outputs/tune") / time.strftime("%Y-%m-%d_%H-%M-%S")
    out.mkdir(parents=True, exist_ok=True)
    cfg = TuneConfig(steps=args.steps, scenarios=args.scenarios, duration_s=args.duration,
                     lr=args.lr)  # fmt: skip
    result = tune(cfg)
    (out / "tune.json").write_text(json.dumps(result, indent=2))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = result["history"]
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(10, 4))
    a0.plot([x["step"] for x in h], [x["objective"] for x in h])
    a0.set(xlabel="Adam step", ylabel="objective", title="smooth rollout objective")
    for k in cfg.leaves:
        a1.plot([x["step"] for x in h], [x[k] for x in h], label=k)
    a1.set(xlabel="Adam step", yscale="log", title="parameters")
    a1.legend()
    fig.tight_layout()
    fig.savefig(out / "history.png", dpi=110)
    summary = {"tuned": result["tuned"], "objective": [h[0]["objective"], h[-1]["objective"]]}
    if args.grid is not None:
        grid = json.loads((args.grid / "best_params.json").read_text())
        grid_best = {k: float(grid[k]) for k in cfg.leaves}
        rows = {
            "tuned (gradient)": held_out(result["tuned"], cfg, args.held_out, out / "held_tuned"),
            "grid best": held_out(grid_best, cfg, args.held_out, out / "held_grid"),
        }
        lines = [
            "| set | " + " | ".join(cfg.leaves) + " | collision-free | mean pos error [m] |"
            " max accel [m/s^2] |",
            "|---|" + "---|" * (len(cfg.leaves) + 3),
        ]
        for name, r in rows.items():
            lines.append(
                f"| {name} | "
                + " | ".join(f"{r[k]:.4g}" for k in cfg.leaves)
                + f" | {100 * r['collision_free']:.0f} % | {r['mean_pos_error']:.4f} "
                f"[{r['mean_pos_error_lo']:.4f}, {r['mean_pos_error_hi']:.4f}] | "
                f"{r['max_accel']:.2f} |"
            )
        (out / "comparison.md").write_text("\n".join(lines) + "\n")
        summary["held_out"] = rows
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
