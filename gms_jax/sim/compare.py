"""Table I (paper, Table I; FACTS 7): every method on the `paper` scenario and on N randomised
scenarios, from the same run, with 95 % intervals; figures and rerun recordings. Each method's
results are kept under `methods/` as it finishes, and the randomised rollouts of the method
under way chunk by chunk (`CompareConfig.chunk`); a rerun into the same directory resumes.
Beside the paper's metric (`mean_pos_error`, every step) the `paper` table gives the same mean
over the steps at t >= `CompareConfig.settle_s` (`mean_pos_error_settled`): the run starts at
the home pose, about 0.3 m from the ellipses, and that approach weighs heavily in the mean.

"Forced contact" (randomised scenarios): a scenario whose TCP targets alone put a hand into an
obstacle (a target within the obstacle radius + FORCED_MARGIN of its centre at some time) or the
two hands into each other (targets closer than FORCED_MARGIN). Tracking such a target is
impossible without contact for any controller that tracks it; the paper's QP must be
collision-free in every other rollout, and the table reports the two groups separately.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import logging
import re
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from gms_jax.config import CHUNK_CPU, CompareConfig
from gms_jax.control import Controller, QPParams
from gms_jax.geometry import ExactCapsuleDistance
from gms_jax.provenance import atomic_write_bytes, atomic_write_text
from gms_jax.sim.evaluate import (
    evaluate,
    mean_ci,
    obstacle_tracks,
    rate_ci,
    step_wall_time_us,
    target_tracks,
    trace,
)
from gms_jax.sim.metrics import contact_name
from gms_jax.sim.rollout import RolloutConfig
from gms_jax.sim.scenario import (
    Scenario,
    obstacles_at,
    paper_scenario,
    randomized_scenario,
    targets_at,
)
from gms_jax.sim.scene import Scene, make_scene
from gms_jax.viz import distance_figure, trajectory_figure

log = logging.getLogger(__name__)

FORCED_MARGIN = 0.05  # [m] hand capsule radius (0.04) + 1 cm
PAPER_METHOD = "log_barrier_qp"
PAPER_FORM = "log_barrier_qp[paper]"  # the paper's QP as written: `paper` rows, one each


def distance_models(cfg: CompareConfig, robot) -> dict[str, object]:
    """The `DistanceModel`s of the comparison by suffix ('' exact, '@learned')."""
    models: dict[str, object] = {}
    if cfg.distance in ("exact", "both"):
        models[""] = ExactCapsuleDistance(robot)
    if cfg.distance in ("learned", "both"):
        from gms_jax.distance import LearnedDistance

        models["@learned"] = LearnedDistance.from_checkpoints(
            robot, Path(str(cfg.env_checkpoint)), Path(str(cfg.self_checkpoint))
        )
    return models


def controllers(cfg: CompareConfig, robot, models: dict[str, object]) -> dict[str, Controller]:
    """The compared controllers by table name: every method with the configured rows for each
    distance model, and (cfg.paper_form) the paper's QP in its literal form. A model with fewer
    arm-arm rows (a single-output self network: one) gets as many as it has; `opposed_rows`
    applies to the exact model (the networks give no other-side rows)."""
    out = {}
    for suffix, model in models.items():
        self_rows = min(cfg.self_rows, getattr(model, "max_self_rows", cfg.self_rows))
        opposed = cfg.opposed_rows and isinstance(model, ExactCapsuleDistance)
        for m in cfg.methods:
            out[m + suffix] = Controller(robot=robot, distance=model, method=m,
                                         barrier=cfg.barrier, env_rows=cfg.env_rows,
                                         self_rows=self_rows, opposed_rows=opposed)  # fmt: skip
        if cfg.paper_form:
            out[PAPER_FORM + suffix] = Controller(robot=robot, distance=model, method=PAPER_METHOD)
    return out


def forced_contact(scenarios, times: jax.Array) -> np.ndarray:
    """(B,) bool: the scenario's targets force contact by construction (module docstring)."""

    def one(s):
        targets = jax.vmap(lambda t: targets_at(s, t)[0])(times)
        centres, radii, valid = jax.vmap(lambda t: obstacles_at(s, t))(times)
        gap = jnp.linalg.norm(targets[:, :, None] - centres[:, None], axis=-1) - radii[:, None]
        gap = jnp.where(valid[:, None], gap, jnp.inf)
        arms = jnp.linalg.norm(targets[:, 0] - targets[:, 1], axis=-1)
        return (jnp.min(gap) < FORCED_MARGIN) | (jnp.min(arms) < FORCED_MARGIN)

    return np.asarray(jax.jit(jax.vmap(one))(scenarios))


def _row(name, m, forced=None):
    ok = ~m["diverged"]
    keep = ok if forced is None else ok & ~forced
    free = rate_ci(m["collision_free"][keep])
    err = mean_ci(m["mean_pos_error"][keep])
    acc = mean_ci(m["max_accel"][keep])
    return {
        "method": name,
        "rollouts": int(keep.sum()),
        "diverged": int((~ok).sum()),
        "collision_free": free,
        "mean_pos_error": err,
        "max_accel": acc,
        "min_d_env": float(np.min(m["min_d_env"][keep])) if keep.any() else np.nan,
        "min_d_self": float(np.min(m["min_d_self"][keep])) if keep.any() else np.nan,
        "under_lambda_s": mean_ci(m["under_lambda_s"][keep])[0],
        "infeasible_steps": mean_ci(m["infeasible"][keep])[0],
    }


def _paper_row(method: str, m, wall: dict) -> dict:
    return {
        "method": method,
        "collision_free": bool(m["collision_free"]),
        **{k: float(m[k]) for k in ("min_d_env", "min_d_self", "mean_pos_error", "max_accel",
                                    "under_lambda_s", "under_mu_s")},
        "step_p50_us": wall["p50_us"],
        "step_p99_us": wall["p99_us"],
    }  # fmt: skip


def _fmt_opt(x: float | None) -> str:
    return "-" if x is None else f"{x:.4f}"


def settled_error(tcp, targets, times, settle_s: float) -> float | None:
    """Mean over the steps at t >= settle_s of the summed TCP position error [m]: the
    `mean_pos_error` of `gms_jax.sim.metrics` (tcp, targets (T, 2, 3) at `times` (T,)) with the
    approach left out (None if no step is that late)."""
    err = np.linalg.norm(np.asarray(tcp) - np.asarray(targets), axis=-1).sum(axis=-1)
    late = err[np.asarray(times) >= settle_s]
    return float(late.mean()) if late.size else None


def _record(path: Path, robot, rec, paper, method: str, cfg: CompareConfig) -> None:
    try:
        from gms_jax.viz.recording import record_rollout
    except ImportError:
        return  # rerun-sdk absent (GPU image): figures and tables still written
    record_rollout(path, robot, rec, np.asarray(paper.obstacle_radius), method, cfg.control_dt)


class _MethodCache:
    """Each finished method's results under `root` (one .npz each, written atomically), so a
    rerun into the same directory (e.g. after a time limit) skips the methods already done.
    A directory holding another configuration's results is refused (only `methods` and
    `rerun` may differ)."""

    def __init__(self, root: Path, cfg: CompareConfig):
        self.root = root
        conf = {k: v for k, v in dataclasses.asdict(cfg).items()
                if k not in ("methods", "rerun", "chunk", "settle_s", "params_file")}  # fmt: skip
        # the parameters as they apply (the file's values, not its name)
        conf["params"] = {k: np.asarray(v).tolist() for k, v in cfg.params_kwargs().items()}
        for option in ("opposed_rows", "params"):  # off / {}: directories written before the
            if not conf.get(option):  # option resume
                conf.pop(option, None)
        digest = hashlib.sha256(json.dumps(conf, sort_keys=True, default=str).encode()).hexdigest()
        root.mkdir(parents=True, exist_ok=True)
        stamp = root / "config.json"
        if stamp.exists():
            old = json.loads(stamp.read_text())
            if old["digest"] != digest:
                changed = sorted(k for k in conf if old["config"].get(k) != conf[k])
                raise ValueError(f"{root} holds results of another comparison (differs in "
                                 f"{changed}); use another output directory")  # fmt: skip
        else:
            atomic_write_text(stamp, json.dumps({"digest": digest, "config": conf}, indent=2,
                                                default=str))  # fmt: skip

    def _path(self, method: str, suffix: str = ".npz") -> Path:
        return self.root / (re.sub(r"[^A-Za-z0-9_.-]", "_", method) + suffix)

    def load(self, method: str) -> dict | None:
        path = self._path(method)
        if not path.exists():
            return None
        with np.load(path) as z:
            return {"paper": json.loads(str(z["paper"])), "d_env": z["d_env"],
                    "d_self": z["d_self"], "tcp": z["tcp"], "random": _unprefixed(z)}  # fmt: skip

    def load_partial(self, method: str) -> dict[str, np.ndarray] | None:
        """The randomised rollouts finished so far of a method under way (None: none)."""
        path = self._path(method, PARTIAL)
        if not path.exists():
            return None
        with np.load(path) as z:
            return _unprefixed(z)

    def save_partial(self, method: str, random: dict) -> None:
        buf = io.BytesIO()
        np.savez(buf, **_prefixed(random))
        atomic_write_bytes(self._path(method, PARTIAL), buf.getvalue())

    def save(self, method: str, res: dict) -> None:
        buf = io.BytesIO()
        np.savez(
            buf,
            paper=json.dumps(res["paper"]),
            d_env=res["d_env"],
            d_self=res["d_self"],
            tcp=res["tcp"],
            **_prefixed(res["random"]),
        )
        atomic_write_bytes(self._path(method), buf.getvalue())
        self._path(method, PARTIAL).unlink(missing_ok=True)


PARTIAL = ".partial.npz"  # a method's finished chunks, until the method is done


def _prefixed(random: dict) -> dict:
    return {f"random/{k}": v for k, v in random.items()}


def _unprefixed(z) -> dict[str, np.ndarray]:
    return {k[len("random/") :]: z[k] for k in z.files if k.startswith("random/")}


def _collided(m) -> np.ndarray:
    """(B,) bool: the rollouts that collided (diverged ones are counted apart)."""
    return ~m["diverged"] & ~m["collision_free"].astype(bool)


def _which(m, forced, most: int = 12) -> str:
    """'142, 758*' : the indices of the colliding rollouts (* where contact is forced), the
    first `most`, so that a failure can be replayed (`randomized_scenario` of key i)."""
    idx, forced = np.flatnonzero(_collided(m)), np.asarray(forced)
    parts = [f"{i}{'*' if forced[i] else ''}" for i in idx[:most]]
    if idx.size > most:
        parts.append(f"+{idx.size - most} more")
    return ", ".join(parts) if parts else "none"


def _contacts(m, keep) -> str:
    """'left link 2 x1, arm-arm x3' over the colliding rollouts (of `keep`, if given)."""
    if "first_contact" not in m:
        return "(not recorded)"
    sel = _collided(m)
    if keep is not None:
        sel &= keep
    codes, counts = np.unique(m["first_contact"][sel], return_counts=True)
    order = np.argsort(-counts, kind="stable")
    parts = [f"{contact_name(codes[i])} x{counts[i]}" for i in order]
    return ", ".join(parts) if parts else "none"


def _params_note(cfg: CompareConfig) -> str:
    """The table's words for the QP parameters that differ from `QPParams.create`'s."""
    parts = [f"those of `{cfg.params_file}`"] if cfg.params_file else []
    parts += [str(dict(cfg.params))] if cfg.params else []
    return ", with " + ", then ".join(parts) if parts else ""


def _fmt(ci, digits=3, pct=False):
    if pct:
        return f"{100 * ci[0]:.1f} % [{100 * ci[1]:.1f}, {100 * ci[2]:.1f}]"
    return f"{ci[0]:.{digits}f} [{ci[1]:.{digits}f}, {ci[2]:.{digits}f}]"


@dataclasses.dataclass(frozen=True)
class Setup:
    """What every method of a comparison runs on: the scene, the paper's QP parameters, the
    rollout options and length, the `paper` scenario and the n_random randomised ones (a
    batch, with their PRNG keys)."""

    scene: Scene
    params: QPParams
    rollout: RolloutConfig
    n_steps: int
    paper: Scenario
    keys: jax.Array
    randomized: Scenario


def setup(cfg: CompareConfig) -> Setup:
    """The comparison's scene, parameters and scenarios (`Setup`) for cfg."""
    scene = make_scene(cfg.sim_config())
    robot = scene.robot
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.n_random)
    kw = cfg.randomized_kwargs()
    randomized = jax.jit(
        jax.vmap(lambda k: randomized_scenario(k, robot, duration_s=cfg.duration_s, **kw))
    )(keys)
    return Setup(
        scene=scene, params=QPParams.create(dtype=robot.dtype, **cfg.params_kwargs()),
        rollout=RolloutConfig(points_per_obstacle=cfg.points_per_obstacle,
                              ik_iters=cfg.ik_iters),
        n_steps=round(cfg.duration_s / cfg.control_dt),
        paper=paper_scenario(robot, duration_s=cfg.duration_s), keys=keys, randomized=randomized,
    )  # fmt: skip


def _evaluate_resumable(cache: _MethodCache, method: str, cfg: CompareConfig, scene, ctrl,
                        params, randomized, keys, n_steps, rcfg) -> dict:  # fmt: skip
    """`evaluate` of one method in chunks, each saved as it finishes (a stopped run resumes
    after the last), with a progress bar on a terminal."""
    from tqdm.auto import tqdm

    chunk = cfg.chunk or (CHUNK_CPU if jax.default_backend() == "cpu" else cfg.n_random)
    done = cache.load_partial(method)
    n_done = 0 if done is None else len(done["diverged"])
    if n_done:
        log.info("%s: %d of %d randomised rollouts loaded from %s", method, n_done,
                 cfg.n_random, cache.root)  # fmt: skip
    with tqdm(total=cfg.n_random, initial=n_done, unit="rollout", desc=method,
              disable=None) as bar:  # fmt: skip

        def saved(m):
            cache.save_partial(method, m)
            bar.update(len(m["diverged"]) - bar.n)

        return evaluate(scene, ctrl, params, randomized, keys, n_steps, rcfg, chunk=chunk,
                        done=done, on_chunk=saved)  # fmt: skip


def run_compare(cfg: CompareConfig, out_dir: Path) -> dict:
    """Runs the comparison and writes its artefacts under out_dir (see module docstring)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    su = setup(cfg)
    scene, params, rcfg, n_steps = su.scene, su.params, su.rollout, su.n_steps
    paper, keys, randomized = su.paper, su.keys, su.randomized
    robot = scene.robot
    models = distance_models(cfg, robot)
    times = np.arange(n_steps) * cfg.control_dt
    targets = target_tracks(paper, times)
    forced = forced_contact(randomized, jnp.asarray(times, robot.dtype))

    paper_rows, random_rows, random_free_rows, traces, tcps = [], [], [], {}, {}
    recordings, randoms = [], {}
    entries = controllers(cfg, robot, models)
    cache = _MethodCache(out_dir / "methods", cfg)
    for i, (method, ctrl) in enumerate(entries.items(), 1):
        res = cache.load(method)
        if res is None:
            t0 = time.perf_counter()
            rec, m = trace(scene, ctrl, params, paper, jax.random.PRNGKey(cfg.seed), n_steps,
                           rcfg)  # fmt: skip
            wall = step_wall_time_us(ctrl, params, rec)
            if cfg.rerun:
                _record(out_dir / f"paper_{method}.rrd", robot, rec, paper, method, cfg)
            t1 = time.perf_counter()
            mr = _evaluate_resumable(cache, method, cfg, scene, ctrl, params, randomized, keys,
                                     n_steps, rcfg)  # fmt: skip
            log.info("[%d/%d] %s: paper scenario %.0f s, %d randomised rollouts %.0f s", i,
                     len(entries), method, t1 - t0, cfg.n_random,
                     time.perf_counter() - t1)  # fmt: skip
            res = {"paper": _paper_row(method, m, wall), "d_env": np.asarray(rec.d_env),
                   "d_self": np.asarray(rec.d_self), "tcp": np.asarray(rec.tcp),
                   "random": {k: np.asarray(v) for k, v in mr.items()}}  # fmt: skip
            cache.save(method, res)
        else:
            log.info("[%d/%d] %s: loaded from %s", i, len(entries), method, cache.root)
        rrd = out_dir / f"paper_{method}.rrd"
        if rrd.exists():
            recordings.append(str(rrd))
        paper_rows.append(res["paper"] | {"mean_pos_error_settled": settled_error(
            res["tcp"], targets, times, cfg.settle_s)})  # fmt: skip
        traces[method] = {"d_env": res["d_env"], "d_self": res["d_self"]}
        tcps[method] = res["tcp"]
        randoms[method] = res["random"]
        random_rows.append(_row(method, res["random"]))
        random_free_rows.append(_row(method, res["random"], forced))

    figures = [
        distance_figure(
            out_dir / "paper_distances.png",
            traces,
            cfg.control_dt,
            float(params.lambda_env),
            float(params.mu_self),
        ),
        trajectory_figure(
            out_dir / "paper_trajectories.png",
            tcps,
            targets,
            obstacle_tracks(paper, times),
            np.asarray(paper.obstacle_valid),
        ),
    ]
    lines = [
        f"# Table I: {cfg.mode} mode"
        + (f" ({cfg.tracking} tracking)" if cfg.mode == "physics" else "")
        + f", control {1 / cfg.control_dt:.0f} Hz, {n_steps} steps, barrier rows `{cfg.barrier}`"
        f" ({cfg.env_rows} per arm, {cfg.self_rows} arm-arm"
        + (
            f"; `@learned`: {entries[cfg.methods[0] + '@learned'].self_rows} arm-arm row(s) from "
            "the self network's outputs"
            if cfg.distance != "exact"
            else ""
        )
        + ")"
        + (
            ", plus each exact env row's capsule's nearest point on its other side (`opposed_rows`)"
            if cfg.opposed_rows
            else ""
        )
        + f", {cfg.points_per_obstacle} cloud "
        "points per obstacle"
        + (
            f"; `{PAPER_FORM}`: the paper's rows as written, one per constraint"
            if cfg.paper_form
            else ""
        ),
        "",
        "## `paper` scenario (exact distances; metrics as in `gms_jax/sim/metrics.py`)",
        "",
        "| method | collision-free | min d_env [m] | min d_self [m] | mean pos error [m] | "
        f"mean pos error, t >= {cfg.settle_s:g} s [m] | max accel [m/s^2] | time < lambda [s] | "
        "step p50 / p99 [us] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in paper_rows:
        lines.append(
            f"| {r['method']} | {'yes' if r['collision_free'] else 'NO'} | {r['min_d_env']:.4f} | "
            f"{r['min_d_self']:.4f} | {r['mean_pos_error']:.4f} | "
            f"{_fmt_opt(r['mean_pos_error_settled'])} | {r['max_accel']:.2f} | "
            f"{r['under_lambda_s']:.2f} | {r['step_p50_us']:.0f} / {r['step_p99_us']:.0f} |"
        )
    for title, rows in (
        (f"{cfg.n_random} randomised scenarios (all)", random_rows),
        (
            f"randomised, without forced contact ({int((~forced).sum())} of {cfg.n_random})",
            random_free_rows,
        ),
    ):
        lines += [
            "",
            f"## {title}; mean [95 % CI]",
            "",
            "| method | rollouts | collision-free | mean pos error [m] | max accel [m/s^2] | "
            "min d_env [m] | min d_self [m] | diverged |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            lines.append(
                f"| {r['method']} | {r['rollouts']} | {_fmt(r['collision_free'], pct=True)} | "
                f"{_fmt(r['mean_pos_error'])} | {_fmt(r['max_accel'], 2)} | {r['min_d_env']:.4f} | "
                f"{r['min_d_self']:.4f} | {r['diverged']} |"
            )
    lines += [
        "",
        "## What touched first in the collisions of randomised rollouts (exact geometry)",
        "",
        "| method | without forced contact | all | which (scenario index; * forced) |",
        "|---|---|---|---|",
    ]
    for method in entries:
        m = randoms[method]
        lines.append(
            f"| {method} | {_contacts(m, ~forced)} | {_contacts(m, None)} | {_which(m, forced)} |"
        )
    lines += [
        "",
        f"Forced contact: a target within obstacle radius + {FORCED_MARGIN} m of an obstacle, "
        f"or the two targets closer than {FORCED_MARGIN} m.",
        "",
        "Randomised scenarios: `gms_jax.sim.randomized_scenario` (seed "
        f"{cfg.seed}) with {cfg.randomized_kwargs() or 'its defaults'}.",
        "",
        "QP parameters: the paper's text setting with the reference code's clamps "
        f"(`QPParams.create`){_params_note(cfg)}.",
        "",
    ]
    lines += [f"![{p.stem}]({p.name})" for p in figures]
    (out_dir / "table.md").write_text("\n".join(lines) + "\n")
    with open(out_dir / "table.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["group", "method", "metric", "mean", "ci_lo", "ci_hi"])
        for r in paper_rows:
            for k, v in r.items():
                if k != "method":
                    w.writerow(["paper", r["method"], k, v, "", ""])
        for group, rows in (("random_all", random_rows), ("random_not_forced", random_free_rows)):
            for r in rows:
                for k in ("collision_free", "mean_pos_error", "max_accel"):
                    w.writerow([group, r["method"], k, *r[k]])
    paper_qp = next((r for r in paper_rows if r["method"] == PAPER_METHOD), None)
    qp_free = next((r for r in random_free_rows if r["method"] == PAPER_METHOD), None)
    result = {
        "paper": paper_rows,
        "random_all": random_rows,
        "random_not_forced": random_free_rows,
        "forced_contact": int(forced.sum()),
        "collided": {m: np.flatnonzero(_collided(randoms[m])).tolist() for m in entries},
        "recordings": recordings,
        "paper_qp_collision_free": None if paper_qp is None else paper_qp["collision_free"],
        "paper_qp_random_not_forced_collision_free_rate": None
        if qp_free is None
        else qp_free["collision_free"][0],
    }
    (out_dir / "summary.json").write_text(json.dumps(result, indent=2, default=float))
    return result
