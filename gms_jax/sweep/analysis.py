"""Analysis of a finished sweep: Pareto front, heatmaps, the best parameter set re-evaluated on
held-out seeds, `report.md` and `best_params.json` (a `QPParams` file).

Objectives (per parameter set, from aggregate.csv; all minimised):
  risk:  1 - collision-free rate, time under lambda + time under mu [s], -min(d_env, d_self) [m]
  cost:  mean TCP position error [m], max TCP acceleration [m/s^2]
The Pareto front is the non-dominated set over all five. `best` minimises
  mean_pos_error + accel_weight x max_accel + under_weight x (under_lambda_s + under_mu_s)
among the sets that were collision-free in every rollout (all sets if none was); it is then
rerun on `held_out` fresh seeds, beside the paper's setting (lambda = mu = 0.1, alpha = 5,
beta = 1, or the swept set nearest to it) on the same seeds, and their 95 % intervals there are
reported. On an accelerator the rerun takes the sweep's chunk size (padded), so it runs the
sweep's executable (or its persistent-cache entry) instead of compiling one of its own: there a
chunk's rollouts run in parallel, and a padded chunk costs seconds where a compile costs a
minute (H100, results/bench_sweep.json: a chunk of 10,000 rollouts in 6 s, the first with its
compile in 58 s). On a CPU the cost grows with the rollouts, so the rerun sizes its own chunk.
"""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np

from gms_jax.control import QPParams
from gms_jax.provenance import atomic_write_text

PAPER_SETTING = {"lambda_env": 0.1, "mu_self": 0.1, "alpha": 5.0, "beta": 1.0}


def check_sweep_dir(out_dir: Path, *names: str) -> None:
    """Raises FileNotFoundError, naming what is missing, unless out_dir holds every file of
    `names` (e.g. aggregate.csv, which a sweep writes once every chunk is done)."""
    for name in names:
        if not (Path(out_dir) / name).is_file():
            raise FileNotFoundError(f"{out_dir}: no {name} (not a finished sweep directory; "
                                    "experiments/sweep.py writes one)")  # fmt: skip


def load_aggregate(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return {k: np.asarray([float(r[i]) for r in rows[1:]]) for i, k in enumerate(rows[0])}


def objectives(a: dict[str, np.ndarray]) -> np.ndarray:
    """(P, 5) objectives of the module docstring, all to minimise."""
    margin = np.minimum(a["min_d_env"], a["min_d_self"])
    return np.stack([1 - a["collision_free"], a["under_lambda_s"] + a["under_mu_s"], -margin,
                     a["mean_pos_error"], a["max_accel"]], -1)  # fmt: skip


def pareto_mask(obj: np.ndarray) -> np.ndarray:
    """(P,) True for the non-dominated rows of obj (P, K) (minimisation)."""
    le = np.all(obj[:, None, :] <= obj[None, :, :], -1)
    lt = np.any(obj[:, None, :] < obj[None, :, :], -1)
    dominated = np.any(le & lt, axis=0)  # row j dominated by some i
    return ~dominated


def score(a, accel_weight=0.01, under_weight=0.05) -> np.ndarray:
    return (a["mean_pos_error"] + accel_weight * a["max_accel"]
            + under_weight * (a["under_lambda_s"] + a["under_mu_s"]))  # fmt: skip


def _figures(out_dir: Path, a, axes: list[str], front: np.ndarray, best: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = []
    margin = np.minimum(a["min_d_env"], a["min_d_self"])
    fig, ax = plt.subplots(figsize=(7, 5))
    sc = ax.scatter(a["mean_pos_error"], margin, c=a["max_accel"], s=14, cmap="viridis")
    ax.scatter(a["mean_pos_error"][front], margin[front], facecolors="none", edgecolors="r",
               s=40, label="Pareto front")  # fmt: skip
    paper, exact = _nearest(a, axes, PAPER_SETTING)
    if paper is not None:
        label = f"{_paper_label(exact)} (lambda = mu = 0.1, alpha 5, beta 1)"
        ax.scatter(a["mean_pos_error"][paper], margin[paper], marker="*", s=250, c="orange",
                   edgecolors="k", label=label)  # fmt: skip
    ax.scatter(a["mean_pos_error"][best], margin[best], marker="D", s=80, c="red",
               edgecolors="k", label="best (objective)")  # fmt: skip
    fig.colorbar(sc, label="max TCP acceleration [m/s^2]")
    ax.set(xlabel="mean position error [m]", ylabel="minimum distance (env, self) [m]",
           title="safety margin vs tracking")  # fmt: skip
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    figs.append(out_dir / "pareto.png")
    fig.savefig(figs[-1], dpi=110)
    plt.close(fig)
    if len(axes) >= 2:
        x, y = axes[:2]
        xs, ys = np.unique(a[x]), np.unique(a[y])
        if xs.size > 1 and ys.size > 1 and xs.size * ys.size <= 400:
            fig, panels = plt.subplots(1, 2, figsize=(11, 4.5))
            panels_spec = ((panels[0], "mean_pos_error", "mean position error [m]"),
                           (panels[1], "under", "time under thresholds [s]"))  # fmt: skip
            for panel, key, label in panels_spec:
                grid = np.full((ys.size, xs.size), np.nan)
                val = a["under_lambda_s"] + a["under_mu_s"] if key == "under" else a[key]
                for i, vy in enumerate(ys):
                    for j, vx in enumerate(xs):
                        sel = (a[x] == vx) & (a[y] == vy)
                        grid[i, j] = val[sel].mean() if sel.any() else np.nan
                im = panel.imshow(grid, origin="lower", aspect="auto", cmap="magma")
                panel.set_xticks(range(xs.size), [f"{v:.3g}" for v in xs])
                panel.set_yticks(range(ys.size), [f"{v:.3g}" for v in ys])
                panel.set(xlabel=x, ylabel=y, title=f"{label} (mean over other axes)")
                fig.colorbar(im, ax=panel)
            fig.tight_layout()
            figs.append(out_dir / "heatmaps.png")
            fig.savefig(figs[-1], dpi=110)
            plt.close(fig)
    return figs


def _nearest(a, axes, setting) -> tuple[int | None, bool]:
    """(the set closest to `setting` in relative distance over the swept axes it names, whether
    it equals it on those axes); (None, False) if the sweep varies none of them."""
    keys = [k for k in axes if k in setting]
    if not keys:
        return None, False
    d = sum(np.abs(np.log(a[k]) - np.log(setting[k])) for k in keys)
    i = int(np.argmin(d))
    return i, bool(d[i] < 1e-9)


def _paper_label(exact: bool) -> str:
    return "the paper's setting" if exact else "nearest to the paper's setting"


def analyze(out_dir: Path, held_out: int = 16, accel_weight: float = 0.01,
            under_weight: float = 0.05, progress: bool = False,
            reuse_chunk: bool | None = None) -> Path:  # fmt: skip
    """Writes pareto.png, heatmaps.png, best_params.json and report.md; returns the report.

    reuse_chunk: run the held-out rollouts in chunks of the sweep's size (module docstring);
        None: on an accelerator, not on a CPU."""
    import jax

    from gms_jax.sweep.run import MANIFEST, run_sweep
    from gms_jax.sweep.spec import Axis, SweepSpec

    out_dir = Path(out_dir)
    check_sweep_dir(out_dir, MANIFEST, "aggregate.csv")
    manifest = json.loads((out_dir / MANIFEST).read_text())
    spec_d = manifest["spec"]
    axes = [ax["name"] for ax in spec_d["axes"]]
    a = load_aggregate(out_dir / "aggregate.csv")
    front = pareto_mask(objectives(a))
    s = score(a, accel_weight, under_weight)
    safe = a["collision_free"] >= 1.0
    pool = np.flatnonzero(safe) if safe.any() else np.arange(s.size)
    best = int(pool[np.argmin(s[pool])])
    best_values = {k: float(a[k][best]) for k in axes}
    paper, exact = _nearest(a, axes, PAPER_SETTING)
    # Re-evaluate the best set, and the paper's beside it, on held-out seeds (never swept).
    picks = [best] if paper is None or paper == best else [best, paper]
    sets = [Axis(name=k, values=tuple(float(a[k][i]) for i in picks)) for k in axes]
    held_dir = out_dir / "held_out"
    if (held_dir / MANIFEST).exists():  # an earlier rerun: resume it as it was chunked
        chunk = json.loads((held_dir / MANIFEST).read_text())["spec"]["chunk_size"]
    elif reuse_chunk or (reuse_chunk is None and jax.devices()[0].platform != "cpu"):
        chunk = manifest["chunk_size"]
    else:
        chunk = None
    spec = SweepSpec(**{**spec_d, "axes": sets, "design": "points", "seeds": held_out,
                        "seed0": spec_d["seed0"] + 1_000_000, "chunk_size": chunk})  # fmt: skip
    held = run_sweep(spec, held_dir, progress=progress)
    h = load_aggregate(Path(held["aggregate"]))
    params = QPParams.create(**{**spec_d.get("fixed", {}), **best_values})
    best_file = out_dir / "best_params.json"
    atomic_write_text(best_file, json.dumps(
        {f.name: np.asarray(getattr(params, f.name)).tolist() for f in dataclasses.fields(params)},
        indent=2))  # fmt: skip
    figs = _figures(out_dir, a, axes, front, best)
    lines = [
        "# Sweep report", "",
        f"- sets: {manifest['n_sets']} x seeds {manifest['seeds']} = {manifest['n_rollouts']} "
        f"rollouts ({spec_d['scenario']} scenario, {spec_d['method']}, {spec_d['mode']} mode), "
        f"device `{manifest['device']}`, git `{manifest['git_revision']}`",
        f"- Pareto front: {int(front.sum())} of {front.size} sets (objectives in "
        "`gms_jax/sweep/analysis.py`)",
        f"- objective: mean_pos_error + {accel_weight} max_accel + {under_weight} x time under "
        "thresholds, among sets collision-free in every rollout", "",
        "| | " + " | ".join(axes) + " | collision-free | mean pos error [m] | max accel [m/s^2] | "
        "time under thresholds [s] |",
        "|---|" + "---|" * (len(axes) + 4),
    ]  # fmt: skip

    def row(label, src, i, ci=False):
        def fmt(k, digits):
            if ci:
                lo, hi = src[k + "_lo"][i], src[k + "_hi"][i]
                return f"{src[k][i]:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"
            return f"{src[k][i]:.{digits}f}"

        vals = " | ".join(f"{src[k][i]:.4g}" for k in axes)
        under = src["under_lambda_s"][i] + src["under_mu_s"][i]
        return (f"| {label} | {vals} | {100 * src['collision_free'][i]:.1f} % | "
                f"{fmt('mean_pos_error', 4)} | {fmt('max_accel', 2)} | {under:.2f} |")  # fmt: skip

    lines.append(row("best (sweep seeds)", a, best))
    lines.append(row(f"best ({held_out} held-out seeds, 95 % CI)", h, 0, ci=True))
    if paper is not None:
        lines.append(row(f"{_paper_label(exact)} (sweep seeds)", a, paper))
        lines.append(row(f"{_paper_label(exact)} ({held_out} held-out seeds, 95 % CI)", h,
                         picks.index(paper), ci=True))  # fmt: skip
    lines += ["", f"Best set written to `{best_file.name}` (a `QPParams`: "
              "`QPParams.create(**json.load(open(path)))`).", ""]  # fmt: skip
    lines += [f"![{p.stem}]({p.name})" for p in figs]
    report = out_dir / "report.md"
    atomic_write_text(report, "\n".join(lines) + "\n")
    return report
