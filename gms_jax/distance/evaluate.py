"""Accuracy of a distance network on a held-out set, as safety needs it.

Metrics (all in metres unless a rate): on the quantity the QP uses (for `env` the arm-to-point
distance, the minimum of the per-link outputs; for `self` the arm-arm minimum):
- mae, rmse, p99_abs_error, max_abs_error: over the whole set;
- band_mae: over samples whose true distance is below `band` (0.2 m);
- grad_cosine_band: mean cosine similarity between the network's gradient w.r.t. q and the
  exact gradient, over (up to `max_grad_samples`) band samples with a nonzero exact gradient;
  beside it, on the same samples, its median (`grad_cosine_band_median`) and its mean over
  the samples outside the robot (0 <= d < band, `grad_cosine_band_outside`: inside a capsule
  the exact gradient turns over across the axis, and the QP never sees such points), its
  mean inside (`grad_cosine_band_inside`, d < 0) and, for `env`, per link nearest the point
  (`grad_cosine_band_by_link`, 9 values, null where a link has no sample): where the smooth
  network cannot follow the exact distance's kinks (the capsule axes, the ties between
  overlapping capsules of a link), and (`env`) its mean near such a tie,
  `grad_cosine_band_crease`: samples whose nearest link has two capsules whose distances
  differ by less than CREASE (5 cm), with `grad_cosine_band_crease_share`, their part of the
  total deficit sum(1 - cosine); `grad_cosine_band_by_distance`: per true-distance bin of
  COSINE_BINS (deep inside, just inside, below lambda, lambda to band: the QP's rows act in
  the last two) the samples, mean cosine and share of the deficit; `grad_cosine_band_switch`:
  the mean over the samples where the network's smallest output is not the exact nearest one
  (env: another link; a pair-head self network: another capsule pair), the gradient then
  following the wrong part, with `grad_switch_rate` (their share of the samples) and
  `grad_cosine_band_switch_share` (of the deficit); for a pair-head self network, why it
  switches: `switch_gap_median`, the median over those samples of how much farther (exact)
  the pair it picks is than the nearest, beside `near_tie_rate`, the share of the gradient
  samples whose two nearest pairs are within TIE (2 mm) of each other, and
  `nearest_pair_head_mae`, the error of the nearest pair's own head; and (any self network)
  `grad_cosine_band_by_axis`, as `..._by_distance` per bin of AXIS_BINS of the nearest pair's
  axis distance (its exact distance plus the two radii): where the two capsules' axes cross,
  the exact gradient turns over (the axis distance is |offset| along their common normal);
- false_safe_rate: P(predicted d >= lambda | true d < lambda - 0.01 m): of the truly unsafe
  samples, the fraction the network calls safe (with `false_safe_count` and the denominator);
- link_mae (env): the per-link outputs' MAE.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import cast

import jax
import jax.numpy as jnp
import numpy as np

from gms_jax import constants as C
from gms_jax.distance.data import link_labels, local_arm, self_distance
from gms_jax.distance.nets import DistanceMLP, min_distance
from gms_jax.geometry.oracle import arm_point_distances, self_distance_matrix
from gms_jax.provenance import atomic_write_text
from gms_jax.robot.model import DualArm

BAND = 0.2
LAMBDA = 0.1
UNSAFE_MARGIN = 0.01
TIE = 0.002  # [m] two capsule pairs this close count as a tie (near_tie_rate)
CREASE = 0.05  # [m] a two-capsule link's capsules within this of each other: near its crease
COSINE_BINS = (-np.inf, -0.02, 0.0, LAMBDA, BAND)  # [m] edges of grad_cosine_band_by_distance
AXIS_BINS = (0.0, 0.02, 0.05, np.inf)  # [m] edges of grad_cosine_band_by_axis


def _summary(pred, true, lam, band) -> dict:
    err = np.abs(pred - true)
    in_band = true < band
    unsafe = true < lam - UNSAFE_MARGIN
    false_safe = unsafe & (pred >= lam)
    return {
        "samples": int(true.size),
        "band_samples": int(in_band.sum()),
        "mae": float(err.mean()),
        "band_mae": float(err[in_band].mean()) if in_band.any() else float("nan"),
        "rmse": float(np.sqrt((err**2).mean())),
        "p99_abs_error": float(np.percentile(err, 99)),
        "max_abs_error": float(err.max()),
        "bias": float((pred - true).mean()),
        "false_safe_count": int(false_safe.sum()),
        "unsafe_samples": int(unsafe.sum()),
        "false_safe_rate": float(false_safe.sum() / max(unsafe.sum(), 1)),
    }


def _cosines(a, b, true, link=None, n_links: int = 9, crease=None, switch=None,
             axis=None) -> dict:  # fmt: skip
    """grad_cosine_band and its breakdown (module docstring) of gradients a, b (S, n) at
    samples of true distance `true` (S,), nearest link `link` (S,), `crease` (S,) bool (near
    a tie of the nearest link's two capsules), `switch` (S,) bool (the network's smallest
    output is not the exact nearest) and `axis` (S,), the nearest pair's axis distance, if
    given."""
    num = np.sum(a * b, -1)
    den = np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1)
    ok = den > 1e-12
    cos = num[ok] / den[ok]
    outside = true[ok] >= 0.0

    def mean(x):
        return float(np.mean(x)) if x.size else float("nan")

    deficit = 1.0 - cos
    total = max(float(np.sum(deficit)), 1e-30)

    def share(m):
        return float(np.sum(deficit[m]) / total)

    out = {"grad_cosine_band": mean(cos),
           "grad_cosine_band_median": float(np.median(cos)) if cos.size else float("nan"),
           "grad_cosine_band_outside": mean(cos[outside]),
           "grad_cosine_band_inside": mean(cos[~outside])}  # fmt: skip
    if link is not None:
        by_link = [cos[link[ok] == i] for i in range(n_links)]
        out["grad_cosine_band_by_link"] = [mean(c) if c.size else None for c in by_link]
    if crease is not None:
        near = crease[ok]
        out["grad_cosine_band_crease"] = mean(cos[near])
        out["grad_cosine_band_crease_share"] = share(near)
    if switch is not None:
        other = switch[ok]
        out["grad_cosine_band_switch"] = mean(cos[other])
        out["grad_switch_rate"] = float(np.mean(other)) if other.size else float("nan")
        out["grad_cosine_band_switch_share"] = share(other)

    def bins(x, edges):
        return [{"lo": float(lo), "hi": float(hi), "samples": int(m.sum()),
                 "cosine": mean(cos[m]), "deficit_share": share(m)}
                for lo, hi in itertools.pairwise(edges)
                for m in [(x >= lo) & (x < hi)]]  # fmt: skip

    out["grad_cosine_band_by_distance"] = bins(true[ok], COSINE_BINS)
    if axis is not None:
        out["grad_cosine_band_by_axis"] = bins(axis[ok], AXIS_BINS)
    return out


def evaluate_env(
    net: DistanceMLP, params, robot: DualArm, test: dict, lam=LAMBDA, band=BAND,
    max_grad_samples: int = 4096, chunk: int = 64,
) -> tuple[dict, dict]:  # fmt: skip
    """Metrics (module docstring) and the arrays behind them (true, pred) for figures."""
    arm = local_arm(robot)
    q, points, labels = test["q"], test["points"], test["labels"]
    apply = jax.jit(lambda p, qs, pts: net.apply(p, qs[:, None, :], pts))
    pred_links = np.concatenate(
        [np.asarray(apply(params, q[i : i + chunk], points[i : i + chunk]))
         for i in range(0, len(q), chunk)]
    )  # fmt: skip
    true = labels.min(-1).ravel()
    pred = pred_links.min(-1).ravel()
    out = _summary(pred, true, lam, band)
    out["link_mae"] = float(np.abs(pred_links - labels).mean())
    # Gradient agreement in the band, on a fixed subsample of (configuration, point) pairs.
    flat = np.flatnonzero(true < band)
    rng = np.random.default_rng(0)
    pick = rng.choice(flat, size=min(max_grad_samples, flat.size), replace=False)
    ci, pi = np.unravel_index(pick, labels.shape[:2])
    qs, ps = jnp.asarray(q[ci]), jnp.asarray(points[ci, pi])

    def grads(qi, p):
        g_net = jax.grad(lambda x: jnp.min(net.apply(params, x, p)))(qi)
        g_true = jax.grad(lambda x: jnp.min(link_labels(arm, x, p[None])))(qi)
        return g_net, g_true

    g_net, g_true = jax.jit(jax.vmap(grads))(qs.astype(arm.q_min.dtype), ps.astype(arm.q_min.dtype))
    nearest = labels[ci, pi].argmin(-1)
    caps = np.asarray(jax.jit(jax.vmap(lambda qi, p: arm_point_distances(arm, qi, p[None])[:, 0]))(
        qs.astype(arm.q_min.dtype), ps.astype(arm.q_min.dtype)))  # (S, 12)  # fmt: skip
    first, second = (np.asarray(i) for i in C.LINK_CAPSULES)
    rows = np.arange(pick.size)
    gap = np.abs(caps[rows, first[nearest]] - caps[rows, second[nearest]])
    crease = (first[nearest] != second[nearest]) & (gap < CREASE)
    switch = pred_links[ci, pi].argmin(-1) != nearest
    out |= _cosines(np.asarray(g_net), np.asarray(g_true), true[pick], nearest, labels.shape[-1],
                    crease, switch)  # fmt: skip
    out["grad_samples"] = int(pick.size)
    return out, {"true": true, "pred": pred}


def _switches(heads: np.ndarray, pairs: np.ndarray) -> tuple[np.ndarray, dict]:
    """Per sample, whether the smallest of the pair heads (S, n) is not the exact nearest of
    the pair distances (S, n), and why it switches (module docstring)."""
    rows, chosen, nearest = np.arange(heads.shape[0]), heads.argmin(-1), pairs.argmin(-1)
    switch = chosen != nearest
    gap = pairs[rows, chosen] - pairs[rows, nearest]
    two = np.sort(pairs, axis=-1)[:, :2]
    return switch, {
        "switch_gap_median": float(np.median(gap[switch])) if switch.any() else 0.0,
        "near_tie_rate": float(np.mean(two[:, 1] - two[:, 0] < TIE)),
        "nearest_pair_head_mae": float(
            np.mean(np.abs(heads[rows, nearest] - pairs[rows, nearest]))
        ),
    }


def evaluate_self(
    net: DistanceMLP, params, robot: DualArm, test: dict, lam=LAMBDA, band=BAND,
    max_grad_samples: int = 4096,
) -> tuple[dict, dict]:  # fmt: skip
    """Metrics (module docstring) of a self network, and (true, pred) for figures."""
    q, true = test["q"], test["d"]

    def d_self(p, x) -> jax.Array:
        return min_distance(cast(jax.Array, net.apply(p, x)))

    pred = np.asarray(jax.jit(d_self)(params, q))
    out = _summary(pred, true, lam, band)
    flat = np.flatnonzero(true < band)
    pick = np.random.default_rng(0).choice(flat, size=min(max_grad_samples, flat.size),
                                           replace=False)  # fmt: skip
    qs = jnp.asarray(q[pick]).astype(robot.dtype)

    def d_and_heads(x):
        heads = cast(jax.Array, net.apply(params, x))
        return min_distance(heads), heads

    g_net, heads = jax.vmap(jax.grad(d_and_heads, has_aux=True))(qs)
    g_true = jax.vmap(jax.grad(lambda x: self_distance(robot, x)))(qs)
    pairs = np.asarray(jax.vmap(lambda x: self_distance_matrix(robot, x).reshape(-1))(qs))
    radius = np.asarray(robot.arms.capsule_radius, np.float64)  # (2, 12)
    radii = (radius[0][:, None] + radius[1][None, :]).reshape(-1)
    nearest = pairs.argmin(-1)
    axis = pairs[np.arange(pick.size), nearest] + radii[nearest]
    switch: np.ndarray | None = None
    why: dict[str, float] = {}
    if net.cfg.n_outputs > 1:  # pair heads: one output per capsule pair, as the labels' order
        switch, why = _switches(np.asarray(heads).reshape(pick.size, -1), pairs)
    out |= _cosines(np.asarray(g_net), np.asarray(g_true), true[pick], switch=switch,
                    axis=axis) | why  # fmt: skip
    out["grad_samples"] = int(pick.size)
    return out, {"true": true, "pred": pred}


def error_figure(path: Path, true: np.ndarray, pred: np.ndarray, title: str, band=BAND) -> Path:
    """Error vs true distance: binned mean / 99th percentile of |error| and the bias."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    edges = np.linspace(min(true.min(), -0.05), min(true.max(), 1.2), 41)
    mid = (edges[1:] + edges[:-1]) / 2
    which = np.digitize(true, edges) - 1
    err = pred - true
    stats = np.full((3, mid.size), np.nan)
    for i in range(mid.size):
        e = err[which == i]
        if e.size:
            stats[:, i] = np.abs(e).mean(), np.percentile(np.abs(e), 99), e.mean()
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 4))
    a0.plot(mid, 1e3 * stats[0], label="mean |error|")
    a0.plot(mid, 1e3 * stats[1], label="99th pct |error|")
    a0.plot(mid, 1e3 * stats[2], label="mean error (bias)")
    a0.axvspan(edges[0], band, color="0.9", label=f"band d < {band} m")
    a0.set(xlabel="true distance [m]", ylabel="error [mm]", title=title)
    a0.legend()
    sub = np.random.default_rng(0).choice(true.size, min(20000, true.size), replace=False)
    a1.scatter(true[sub], pred[sub], s=1, alpha=0.3)
    a1.plot([edges[0], edges[-1]], [edges[0], edges[-1]], "k--", lw=0.8)
    a1.set(xlabel="true distance [m]", ylabel="predicted [m]", title="prediction vs truth")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_evaluation(out_dir: Path, kind: str, metrics: dict, figure: Path | None, extra=None):
    """eval.json and eval.md next to the checkpoint."""
    out_dir = Path(out_dir)
    record = {"kind": kind, **(extra or {}), "metrics": metrics}
    atomic_write_text(out_dir / "eval.json", json.dumps(record, indent=2, default=float))
    rows = [
        ("MAE", f"{1e3 * metrics['mae']:.2f} mm"),
        (f"MAE, d < {BAND} m", f"{1e3 * metrics['band_mae']:.2f} mm"),
        ("RMSE", f"{1e3 * metrics['rmse']:.2f} mm"),
        ("99th percentile |error|", f"{1e3 * metrics['p99_abs_error']:.2f} mm"),
        ("max |error|", f"{1e3 * metrics['max_abs_error']:.2f} mm"),
        ("gradient cosine in band", f"{metrics['grad_cosine_band']:.4f}"),
        ("gradient cosine in band: median / outside the robot / inside",
         f"{metrics.get('grad_cosine_band_median', float('nan')):.4f} / "
         f"{metrics.get('grad_cosine_band_outside', float('nan')):.4f} / "
         f"{metrics.get('grad_cosine_band_inside', float('nan')):.4f}"),
        ("false-safe rate", f"{100 * metrics['false_safe_rate']:.3f} % "
         f"({metrics['false_safe_count']} of {metrics['unsafe_samples']})"),
    ]  # fmt: skip
    if "grad_cosine_band_by_link" in metrics:
        by_link = " / ".join("-" if c is None else f"{c:.3f}"
                             for c in metrics["grad_cosine_band_by_link"])  # fmt: skip
        rows.append(("gradient cosine in band by nearest link (link0 .. hand)", by_link))
    if "grad_cosine_band_crease" in metrics:
        rows.append((f"gradient cosine in band near a two-capsule link's crease (< {CREASE} m)",
                     f"{metrics['grad_cosine_band_crease']:.4f} (share of the deficit "
                     f"{100 * metrics['grad_cosine_band_crease_share']:.0f} %)"))  # fmt: skip
    if "grad_cosine_band_switch" in metrics:
        switch = (
            f"{metrics['grad_cosine_band_switch']:.4f} "
            f"({100 * metrics['grad_switch_rate']:.1f} % of samples, "
            f"{100 * metrics['grad_cosine_band_switch_share']:.0f} % of the deficit)"
        )
        rows.append(("gradient cosine in band where the network's nearest part is another",
                     switch))  # fmt: skip
    if "switch_gap_median" in metrics:
        rows.append(("why the pair switches: the picked pair's exact excess (median) / near "
                     f"ties (< {TIE} m) / the nearest pair's head MAE",
                     f"{metrics['switch_gap_median']:.4f} m / "
                     f"{100 * metrics['near_tie_rate']:.1f} % / "
                     f"{metrics['nearest_pair_head_mae']:.4f} m"))  # fmt: skip
    for key, what in (("by_distance", "true d"), ("by_axis", "the nearest pair's axis distance")):
        for b in metrics.get(f"grad_cosine_band_{key}", []):
            rows.append((f"gradient cosine, {what} in [{b['lo']:g}, {b['hi']:g}) m",
                         f"{b['cosine']:.4f} ({b['samples']} samples, "
                         f"{100 * b['deficit_share']:.0f} % of the deficit)"))  # fmt: skip
    lines = [f"# {kind} network evaluation", "", "| metric | value |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in rows]
    for k, v in (extra or {}).items():
        lines.append(f"| {k} | {v} |")
    if figure is not None:
        lines += ["", f"![error vs distance]({Path(figure).name})"]
    atomic_write_text(out_dir / "eval.md", "\n".join(lines) + "\n")
    return record


def evaluate_checkpoint(
    path: Path, robot: DualArm, size: int, seed: int, testset_dir: Path | None = None,
    extra: dict | None = None,
) -> dict:  # fmt: skip
    """Evaluates a checkpoint on its kind's held-out set; writes eval.json, eval.md and
    error_vs_distance.png next to it; returns the record."""
    from gms_jax.distance.checkpoint import load_checkpoint
    from gms_jax.distance.data import held_out_set
    from gms_jax.robot import geometry_hash

    robot = robot.astype(jnp.float32)
    ckpt = load_checkpoint(path, geometry_hash=geometry_hash(robot))
    kind = ckpt.cfg.kind
    test, digest = held_out_set(kind, robot, seed, size, testset_dir)
    fn = evaluate_env if kind == "env" else evaluate_self
    metrics, arrays = fn(ckpt.net, ckpt.params, robot, test)
    fig = error_figure(Path(path) / "error_vs_distance.png", arrays["true"], arrays["pred"],
                       f"{kind} network, held-out set")  # fmt: skip
    info = {"test_set": {"seed": seed, "size": size, "sha256": digest},
            "checkpoint_step": ckpt.manifest["step"], "device": jax.devices()[0].device_kind,
            **(extra or {})}  # fmt: skip
    return write_evaluation(path, kind, metrics, fig, info)
