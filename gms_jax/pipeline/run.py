"""Runs the pipeline's stages in order and writes one report."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import jax
from rich.console import Console

import gms_jax
from gms_jax import constants as C
from gms_jax.config import PipelineConfig
from gms_jax.pipeline import compare_stage, filter_stage, geometry_stage
from gms_jax.pipeline.stage import StageResult, write_report

STAGES = {"geometry": geometry_stage.run, "filter": filter_stage.run, "compare": compare_stage.run}


def git_revision() -> str:
    """Short git revision of the project (with `-dirty` for local changes), or `unknown`."""
    try:
        rev = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=C.PROJECT_ROOT,
                             capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return rev or "unknown"


def run_pipeline(cfg: PipelineConfig, out_dir: Path) -> list[StageResult]:
    """Runs every stage, writes `report.md` + `summary.json` in out_dir, returns the results."""
    out_dir.mkdir(parents=True, exist_ok=True)
    console = Console()
    if cfg.robot.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    results = []
    for i, (name, stage) in enumerate(STAGES.items(), 1):
        t0 = time.perf_counter()
        with console.status(f"[{i}/{len(STAGES)}] {name} ..."):
            res = stage(cfg, out_dir)
        results.append(res)
        mark = "[green]ok[/green]" if res.ok else "[red]FAILED[/red]"
        console.print(f"[{i}/{len(STAGES)}] {res.name}: {mark} ({time.perf_counter() - t0:.1f} s)")
        for claim, ok in res.checks.items():
            if not ok:
                console.print(f"    [red]x[/red] {claim}")
    header = {
        "gms_jax": gms_jax.__version__,
        "git": git_revision(),
        "jax": jax.__version__,
        "device": jax.devices()[0].device_kind,
        "profile": cfg.profile,
    }
    report = write_report(out_dir, results, header)
    console.print(f"report: {report}")
    return results
