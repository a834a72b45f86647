"""Matplotlib figures, host side: numpy arrays in, PNG files out."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

ARM_COLOURS = ("tab:orange", "tab:blue")


def _capsule_surfaces(a, b, r, n=14):
    """Mesh grids (x, y, z) of a capsule: a cylinder and two end spheres."""
    axis = b - a
    length = np.linalg.norm(axis)
    w = axis / length if length > 1e-9 else np.array([0.0, 0.0, 1.0])
    u = np.cross(w, [1.0, 0.0, 0.0] if abs(w[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    phi = np.linspace(0, 2 * np.pi, n)
    ring = r * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v)
    out = []
    if length > 1e-9:
        cyl = np.stack([a + ring, b + ring])  # (2, n, 3)
        out.append(tuple(cyl[..., i] for i in range(3)))
    theta = np.linspace(0, np.pi, n // 2)
    sphere = r * np.stack(
        [np.outer(np.cos(phi), np.sin(theta)), np.outer(np.sin(phi), np.sin(theta)),
         np.outer(np.ones_like(phi), np.cos(theta))], -1)  # fmt: skip
    for c in (a, b):
        out.append(tuple((c + sphere)[..., i] for i in range(3)))
    return out


def draw_capsules(ax, a, b, radius, colour, alpha=0.35):
    """Draws capsules a, b: (K, 3), radius: (K,) on a 3-D axis."""
    for ak, bk, rk in zip(a, b, radius, strict=True):
        for x, y, z in _capsule_surfaces(np.asarray(ak), np.asarray(bk), float(rk)):
            ax.plot_surface(x, y, z, color=colour, alpha=alpha, linewidth=0, shade=True)


def scene_figure(path: Path, capsules, points, pairs, title: str) -> Path:
    """Both arms' capsules, a point cloud and closest-point pairs, from two viewpoints.

    Args:
        capsules: `Capsules` with a, b (2, K, 3) and radius (2, K) [m].
        points: (N, 3) cloud [m] (may be empty).
        pairs: list of (p, q, label) segments to draw (closest points).
    """
    fig = plt.figure(figsize=(12, 5.5))
    for i, (elev, azim) in enumerate(((25, -60), (85, -90))):
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        for arm in range(2):
            draw_capsules(
                ax, capsules.a[arm], capsules.b[arm], capsules.radius[arm], ARM_COLOURS[arm]
            )
        if len(points):
            ax.scatter(*np.asarray(points).T, s=4, c="tab:red", depthshade=False)
        for p, q, label in pairs:
            seg = np.stack([p, q])
            ax.plot(*seg.T, "k-", lw=1.5)
            ax.text(*np.asarray(q), label, fontsize=7)
        ax.set(xlim=(-0.5, 0.8), ylim=(-1.0, 0.3), zlim=(0.0, 1.1), xlabel="x [m]", ylabel="y [m]")
        ax.set_box_aspect((1.3, 1.3, 1.1))
        ax.view_init(elev=elev, azim=azim)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def histogram_figure(path: Path, series: dict[str, np.ndarray], xlabel: str, title: str,
                     vlines: dict[str, float] | None = None) -> Path:  # fmt: skip
    """Overlaid histograms of named 1-D arrays, with optional labelled vertical lines."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, values in series.items():
        ax.hist(np.asarray(values), bins=40, alpha=0.6, label=name)
    for name, x in (vlines or {}).items():
        ax.axvline(x, color="k", ls="--", lw=1)
        ax.text(x, ax.get_ylim()[1] * 0.95, f" {name}", fontsize=8, va="top")
    ax.set(xlabel=xlabel, ylabel="count", title=title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def latency_figure(path: Path, panels: dict[str, dict[str, np.ndarray]], goal_us: float,
                   title: str) -> Path:  # fmt: skip
    """Step-latency distributions: one panel per entry of `panels` (title -> {series name ->
    latencies [us]}), each series as its empirical CDF on a log axis, the goal as a dashed
    line."""
    if not panels:
        raise ValueError("latency_figure needs at least one panel")
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), sharey=True,
                             squeeze=False)  # fmt: skip
    axes = axes[0]
    for ax, (name, series) in zip(axes, panels.items(), strict=True):
        for label, lat in series.items():
            x = np.sort(np.asarray(lat))
            ax.step(x, np.arange(1, x.size + 1) / x.size, where="post", label=label)
        ax.axvline(goal_us, color="k", ls="--", lw=1)
        ax.text(goal_us, 0.02, f" goal {goal_us:,.0f} us", fontsize=8)
        ax.set(xscale="log", xlabel="step latency [us]", title=name)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("share of steps")
    axes[0].legend(fontsize=8, loc="lower right")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def distance_figure(path: Path, traces: dict, dt: float,
                    lam: float, mu: float) -> Path:  # fmt: skip
    """Minimum robot-obstacle and arm-arm distance over time per method, the band below the
    threshold shaded (the paper's distance figure). traces[method] has `d_env` (T, 2), `d_self`
    (T,)."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), sharex=True)
    for label, tr in traces.items():
        t = np.arange(len(tr["d_self"])) * dt
        axes[0].plot(t, np.min(tr["d_env"], axis=1), label=label, lw=1.2)
        axes[1].plot(t, tr["d_self"], label=label, lw=1.2)
    for ax, thr, name in ((axes[0], lam, "d_env"), (axes[1], mu, "d_self")):
        ax.axhspan(min(0.0, ax.get_ylim()[0]), thr, color="tab:red", alpha=0.08)
        ax.axhline(thr, color="k", ls="--", lw=1)
        ax.axhline(0.0, color="tab:red", lw=1)
        ax.set(
            xlabel="time [s]",
            ylabel=f"min {name} [m] (exact)",
            title=f"{name}; shaded: < {float(thr):.3g} m",
        )
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def replay_figure(path: Path, replays: dict, lam: float, title: str = "") -> Path:
    """Per method (rows) and arm (columns): the exact distance to the obstacles (solid), to the
    nearest perceived cloud point (dashed) and the controller's nearest env row (dotted) over
    time; below 0 shaded, the first contact marked (`gms_jax.sim.replay`)."""
    n = len(replays)
    fig, axes = plt.subplots(n, 2, figsize=(12, 2.8 * n), sharex=True, squeeze=False)
    for row, (label, r) in enumerate(replays.items()):
        env_rows = r.env_rows
        contact = r.contact()
        for arm in range(2):
            ax = axes[row, arm]
            ax.plot(r.t, r.d_env[:, arm], color=ARM_COLOURS[arm], lw=1.3, label="exact d_env")
            ax.plot(r.t, np.where(np.isfinite(r.d_cloud[:, arm]), r.d_cloud[:, arm], np.nan),
                    "--", color="k", lw=1, label="to the nearest perceived point")  # fmt: skip
            own = r.rows[:, arm * env_rows : (arm + 1) * env_rows].min(axis=1)
            ax.plot(r.t, np.where(np.isfinite(own), own, np.nan), ":", color="tab:green",
                    lw=1.2, label="controller's nearest env row")  # fmt: skip
            ax.axhspan(min(-0.02, ax.get_ylim()[0]), 0.0, color="tab:red", alpha=0.1)
            ax.axhline(lam, color="k", ls="--", lw=0.6)
            if "first_collision_s" in contact:
                ax.axvline(contact["first_collision_s"], color="tab:red", lw=0.8)
            ax.set(ylim=(max(ax.get_ylim()[0], -0.05), 0.4), ylabel="[m]",
                   title=f"{label}: {('left', 'right')[arm]} arm")  # fmt: skip
    axes[0, 0].legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def trajectory_figure(path: Path, traces: dict, targets: np.ndarray,
                      obstacles: np.ndarray, valid: np.ndarray) -> Path:  # fmt: skip
    """Top view (x-y) and side view (x-z) of TCP paths per method (traces[m]: (T, 2, 3)),
    the targets (T, 2, 3) and the obstacle centres (T, 4, 3)."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    for i, (a, b) in enumerate(((0, 1), (0, 2))):
        ax = axes[i]
        for arm in range(2):
            ax.plot(
                targets[:, arm, a],
                targets[:, arm, b],
                "k--",
                lw=1,
                label="target" if arm == 0 else None,
            )
        for label, tcp in traces.items():
            for arm in range(2):
                ax.plot(tcp[:, arm, a], tcp[:, arm, b], lw=1, label=label if arm == 0 else None)
        for s in np.nonzero(valid)[0]:
            ax.plot(obstacles[:, s, a], obstacles[:, s, b], ":", color="tab:red", lw=1.5,
                    label="obstacle" if s == 0 else None)  # fmt: skip
        ax.set(xlabel="xyz"[a] + " [m]", ylabel="xyz"[b] + " [m]", aspect="equal")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
