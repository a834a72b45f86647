"""What a pipeline stage returns, and the report written from the stages."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class StageResult:
    """One stage's outcome.

    Attributes:
        name: human-readable stage name.
        metrics: JSON-serialisable figures.
        rows: (label, value) lines for the Markdown report.
        figures: PNG paths written by the stage.
        checks: named pass/fail claims; the pipeline fails if any is False.
        wall_s: the stage's wall time [s], compiles included (set by `run_pipeline`).
    """

    name: str
    metrics: dict
    rows: list[tuple[str, str]]
    figures: list[Path] = field(default_factory=list)
    checks: dict[str, bool] = field(default_factory=dict)
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return all(self.checks.values())


def _relative(path: Path, root: Path) -> str:
    try:
        return str(path.relative_to(root))
    except ValueError:
        return str(path)


def write_report(out_dir: Path, results: list[StageResult], header: dict) -> Path:
    """Writes `report.md` and `summary.json` under out_dir; returns the report path."""
    lines = ["# gms_jax pipeline report", ""]
    lines += [f"- {k}: `{v}`" for k, v in header.items()]
    for res in results:
        lines += ["", f"## {res.name}", "", f"wall time {res.wall_s:.1f} s (compiles included)", ""]
        lines += ["| quantity | value |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in res.rows]
        lines += [""] + [f"- [{'x' if ok else ' '}] {claim}" for claim, ok in res.checks.items()]
        lines += [""] + [f"![{p.stem}]({_relative(p, out_dir)})" for p in res.figures]
    report = out_dir / "report.md"
    report.write_text("\n".join(lines) + "\n")
    summary = {
        "header": header,
        "stages": {
            r.name: {"ok": r.ok, "wall_s": r.wall_s, "checks": r.checks, "metrics": r.metrics}
            for r in results
        },
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    return report
