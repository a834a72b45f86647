"""Pipeline stage: Table I at CPU size (`gms_jax.sim.compare`), artefacts under `compare/`."""

from __future__ import annotations

from pathlib import Path

from gms_jax.config import PipelineConfig
from gms_jax.pipeline.stage import StageResult
from gms_jax.sim.compare import PAPER_METHOD, run_compare


def _settled(row: dict, settle_s: float) -> str:
    x = row["mean_pos_error_settled"]
    return f"{x:.3f} m at t >= {settle_s:g} s" if x is not None else f"none after {settle_s:g} s"


def run(cfg: PipelineConfig, out_dir: Path) -> StageResult:
    result = run_compare(cfg.compare, out_dir / "compare")
    rows = [
        (
            r["method"],
            f"collision-free: {'yes' if r['collision_free'] else 'NO'}, min d_env "
            f"{r['min_d_env']:.3f} m, min d_self {r['min_d_self']:.3f} m, mean pos error "
            f"{r['mean_pos_error']:.3f} m ({_settled(r, cfg.compare.settle_s)}), max accel "
            f"{r['max_accel']:.1f} m/s^2",
        )
        for r in result["paper"]
    ]
    rows.append(("full tables", "[compare/table.md](compare/table.md)"))
    paper = {r["method"]: r for r in result["paper"]}
    checks = {}
    if PAPER_METHOD in paper:
        checks["paper's QP is collision-free on the paper scenario"] = paper[PAPER_METHOD][
            "collision_free"
        ]
    if "unfiltered" in paper:
        checks["unfiltered tracking collides there (the scenario needs the filter)"] = not paper[
            "unfiltered"
        ]["collision_free"]
    figures = [out_dir / "compare" / "paper_distances.png"]
    metrics = {"paper": result["paper"], "forced_contact": result["forced_contact"]}
    return StageResult("Table I comparison (paper scenario)", metrics, rows, figures, checks)
