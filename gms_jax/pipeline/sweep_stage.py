"""Pipeline stage: a CPU-sized parameter sweep (`gms_jax.sweep`) and its report, under `sweep/`."""

from __future__ import annotations

import csv
from pathlib import Path

from gms_jax.config import PipelineConfig
from gms_jax.pipeline.stage import StageResult
from gms_jax.sweep import SweepSpec, run_sweep
from gms_jax.sweep.analysis import analyze, load_aggregate


def run(cfg: PipelineConfig, out_dir: Path) -> StageResult:
    spec = SweepSpec(**cfg.sweep.spec)
    path = out_dir / "sweep"
    result = run_sweep(spec, path, progress=False)
    report = analyze(path, held_out=cfg.sweep.held_out)
    with open(path / "results.csv", newline="") as f:
        n_rows = sum(1 for _ in csv.reader(f)) - 1
    agg = load_aggregate(path / "aggregate.csv")
    held = load_aggregate(path / "held_out" / "aggregate.csv")
    axes = [a.name for a in spec.axes]
    rows = [
        ("sweep", f"{result['n_rollouts']} rollouts ({len(agg['set'])} sets x {spec.seeds} "
                  f"seeds, {spec.scenario}, {spec.duration_s} s) in {result['wall_s']:.2f} s "
                  "after compilation"),
        ("best set", ", ".join(f"{k} = {held[k][0]:.4g}" for k in axes)
         + f"; held-out mean pos error {held['mean_pos_error'][0]:.3f} m, collision-free "
           f"{100 * held['collision_free'][0]:.0f} %"),
        ("report", "[sweep/report.md](sweep/report.md)"),
    ]  # fmt: skip
    checks = {
        "every rollout of the sweep has a results row": n_rows == result["n_rollouts"],
        "no rollout diverged": bool((agg["diverged"] == 0).all()),
    }
    figures = [p for p in (path / "pareto.png", path / "heatmaps.png") if p.exists()]
    metrics = {"n_rollouts": result["n_rollouts"], "wall_s": result["wall_s"],
               "report": str(report)}  # fmt: skip
    return StageResult("Parameter sweep (CPU-sized)", metrics, rows, figures, checks)
