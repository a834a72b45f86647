"""Runs the pipeline's stages in order and writes one report."""

from __future__ import annotations

import time
from pathlib import Path

import jax
from rich.console import Console

import gms_jax
from gms_jax import xla_cache
from gms_jax.config import PipelineConfig
from gms_jax.pipeline import (
    compare_stage,
    distance_stage,
    export_stage,
    filter_stage,
    geometry_stage,
    sweep_stage,
)
from gms_jax.pipeline.stage import StageResult, write_report
from gms_jax.provenance import git_revision

STAGES = {
    "geometry": geometry_stage.run,
    "filter": filter_stage.run,
    "distance": distance_stage.run,
    "compare": compare_stage.run,
    "sweep": sweep_stage.run,
    "export": export_stage.run,
}


def run_pipeline(cfg: PipelineConfig, out_dir: Path) -> list[StageResult]:
    """Runs every stage, writes `report.md` + `summary.json` in out_dir, returns the results."""
    out_dir.mkdir(parents=True, exist_ok=True)
    console = Console()
    if cfg.robot.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    cache = xla_cache.directory()
    if cache:
        console.print(f"XLA compilation cache: {cache} "
                      "(GMS_JAX_XLA_CACHE=off compiles afresh)", soft_wrap=True)  # fmt: skip
    results = []
    for i, (name, stage) in enumerate(STAGES.items(), 1):
        t0 = time.perf_counter()
        with console.status(f"[{i}/{len(STAGES)}] {name} ..."):
            res = stage(cfg, out_dir)
        res.wall_s = time.perf_counter() - t0
        results.append(res)
        mark = "[green]ok[/green]" if res.ok else "[red]FAILED[/red]"
        console.print(f"[{i}/{len(STAGES)}] {res.name}: {mark} ({res.wall_s:.1f} s)")
        for claim, ok in res.checks.items():
            if not ok:
                console.print(f"    [red]x[/red] {claim}")
    header = {
        "gms_jax": gms_jax.__version__,
        "git": git_revision(),
        "jax": jax.__version__,
        "device": jax.devices()[0].device_kind,
        "profile": cfg.profile,
        "xla_cache": str(cache) if cache else None,  # the stages' times depend on its state
    }
    report = write_report(out_dir, results, header)
    console.print(f"report: {report}")
    return results
