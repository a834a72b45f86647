"""Analyses a finished sweep: Pareto front, heatmaps, the best set on held-out seeds, report.

    python experiments/analyze_sweep.py outputs/sweep/<run> [--held-out 16]
        [--accel-weight 0.01] [--under-weight 0.05]

Writes pareto.png, heatmaps.png, best_params.json (a QPParams file) and report.md into the
sweep directory (objectives and the best-set rule: `gms_jax/sweep/analysis.py`).
"""

import argparse
from pathlib import Path

from gms_jax.checks import positive_int
from gms_jax.sweep.analysis import analyze, check_sweep_dir


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("sweep", type=Path)
    parser.add_argument("--held-out", type=positive_int, default=16)
    parser.add_argument("--accel-weight", type=float, default=0.01)
    parser.add_argument("--under-weight", type=float, default=0.05)
    args = parser.parse_args()
    try:
        check_sweep_dir(args.sweep, "manifest.json", "aggregate.csv")
    except FileNotFoundError as e:
        parser.error(str(e))
    report = analyze(args.sweep, args.held_out, args.accel_weight, args.under_weight,
                     progress=True)  # fmt: skip
    print(report.read_text())


if __name__ == "__main__":
    main()
