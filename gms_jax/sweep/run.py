"""Execution of a sweep: one jitted function vmapped over (parameter set x scenario seed),
chunked, sharded over every local device, and written chunk by chunk so nothing is lost.

Rollout r of a sweep with S seeds is parameter set r // S on seed r % S. Rollouts run in chunks
of `chunk_size` (the spec's, or derived: the compiled chunk's measured memory footprint must fit
half the device's memory); a chunk's inputs are sharded along the rollout axis over
`jax.devices()` (a chunk is padded to a multiple of the device count; padding rows are
dropped). Every finished chunk is written atomically as `chunks/chunk_NNNNN.csv`; a rerun of the
same sweep (same spec digest) skips the chunks on disk, so an interrupted sweep resumes with no
rollout lost or counted twice. When all chunks are there, `results.csv` (one row per rollout)
and `aggregate.csv` (one row per parameter set, means with 95 % intervals) are written.

Shards: `run_sweep(..., shard=(i, n))` computes only the chunks c with c % n == i, so n
processes (e.g. Slurm jobs through hydra's submitit launcher) share one sweep directory; the
first to start writes the manifest (created exclusively: the others adopt its chunk size), and
whichever finds every chunk on disk assembles the tables.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from gms_jax.control import Controller, QPParams
from gms_jax.geometry import ExactCapsuleDistance
from gms_jax.provenance import atomic_write_text, git_revision
from gms_jax.sim.evaluate import mean_ci, rate_ci
from gms_jax.sim.metrics import summary
from gms_jax.sim.rollout import RolloutConfig, rollout, vmap_rollouts
from gms_jax.sim.scenario import paper_scenario, randomized_scenario
from gms_jax.sim.scene import Scene, SimConfig, make_scene
from gms_jax.sweep.spec import SweepSpec

METRICS = (
    "collision_free", "min_d_env", "min_d_self", "under_lambda_s", "under_mu_s",
    "mean_pos_error", "max_accel", "infeasible", "mean_iterations", "diverged",
)  # fmt: skip
CHUNK_CAP = {"cpu": 1024, "gpu": 16384}
MANIFEST = "manifest.json"


@dataclass(frozen=True)
class SweepPlan:
    """Everything compiled once for a spec: scene, controller, parameter sets, sizes."""

    spec: SweepSpec
    scene: Scene
    controller: Controller
    base: QPParams
    sets: dict[str, np.ndarray]
    n_steps: int

    @property
    def n_sets(self) -> int:
        return len(next(iter(self.sets.values())))

    @property
    def n_rollouts(self) -> int:
        return self.n_sets * self.spec.seeds


def plan(spec: SweepSpec) -> SweepPlan:
    scene = make_scene(SimConfig(mode=spec.mode, control_dt=spec.control_dt))
    robot = scene.robot
    ctrl = Controller(robot=robot, distance=ExactCapsuleDistance(robot), method=spec.method,
                      barrier=spec.barrier, env_rows=spec.env_rows,
                      self_rows=spec.self_rows)  # fmt: skip
    base = QPParams.create(dtype=robot.dtype, **spec.fixed)
    n_steps = round(spec.duration_s / spec.control_dt)
    return SweepPlan(spec, scene, ctrl, base, spec.parameter_sets(), n_steps)


def rollout_inputs(p: SweepPlan, rows: np.ndarray):
    """(QPParams, seed keys) batched over the given rollout indices."""
    set_idx, seed_idx = rows // p.spec.seeds, rows % p.spec.seeds
    n = rows.size

    def leaf(name, x):
        full = jnp.broadcast_to(x, (n, *x.shape))
        if name in p.sets:
            vals = jnp.asarray(p.sets[name][set_idx], x.dtype)
            full = jnp.broadcast_to(vals.reshape((n,) + (1,) * x.ndim), full.shape)
        return full

    fields = dataclasses.fields(p.base)
    params = dataclasses.replace(p.base, **{f.name: leaf(f.name, getattr(p.base, f.name))
                                            for f in fields})  # fmt: skip
    seeds = jnp.asarray(p.spec.seed0 + seed_idx, jnp.uint32)
    return params, seeds


_RUNNERS: dict[str, Any] = {}  # program digest -> jitted runner (reused within a process)
_COMPILED: dict[tuple, Any] = {}  # (program digest, chunk, devices) -> executable from sizing


def make_runner(p: SweepPlan):
    """jit(vmap(one rollout -> metrics)) over (params, seeds); inputs sharded by the caller.
    One per `SweepSpec.program_digest` and process, so a resumed sweep, or another sweep of
    the same program (e.g. the held-out rerun of `analysis.analyze`), does not recompile."""
    digest = p.spec.program_digest()
    if digest not in _RUNNERS:
        _RUNNERS[digest] = _build_runner(p)
    return _RUNNERS[digest]


def _build_runner(p: SweepPlan):
    spec, scene, robot = p.spec, p.scene, p.scene.robot
    rcfg = RolloutConfig(points_per_obstacle=spec.points_per_obstacle, ik_iters=spec.ik_iters,
                         noise_std=spec.noise_std, dropout=spec.dropout)  # fmt: skip
    paper = paper_scenario(robot, duration_s=spec.duration_s)

    def one(params, seed):
        key = jax.random.PRNGKey(seed)
        if spec.scenario == "paper":
            scn = paper
        else:
            scn = randomized_scenario(jax.random.fold_in(key, 1), robot, duration_s=spec.duration_s)
        m = summary(rollout(scene, p.controller, params, scn, key, p.n_steps, rcfg)[1])
        return {k: m[k] for k in METRICS}

    return jax.jit(vmap_rollouts(one, scene))


def _shard(tree, n_dev: int):
    mesh = Mesh(np.asarray(jax.devices()[:n_dev]), ("rollouts",))
    spec = NamedSharding(mesh, PartitionSpec("rollouts"))
    return jax.device_put(tree, spec)


def derive_chunk_size(p: SweepPlan, runner, n_dev: int) -> tuple[int, dict]:
    """Largest chunk (a multiple of n_dev, at most the platform cap and the sweep) whose
    compiled footprint (XLA's memory analysis) fits half the device memory."""
    platform = jax.devices()[0].platform
    cap = CHUNK_CAP.get(platform, CHUNK_CAP["gpu"])
    chunk = min(cap, p.n_rollouts)
    chunk = max(n_dev, -(-chunk // n_dev) * n_dev)
    stats = jax.devices()[0].memory_stats() or {}
    limit = stats.get("bytes_limit")
    info: dict = {"device_memory_bytes": limit}
    while True:
        key = (p.spec.program_digest(), chunk, n_dev)
        if key not in _COMPILED:  # reused by run_sweep and by later sweeps of the program
            args = _shard(rollout_inputs(p, np.zeros(chunk, np.int64)), n_dev)
            _COMPILED[key] = runner.lower(*args).compile()
        compiled = _COMPILED[key]
        mem = compiled.memory_analysis()
        total = None
        if mem is not None:
            total = int(mem.temp_size_in_bytes + mem.argument_size_in_bytes
                        + mem.output_size_in_bytes)  # fmt: skip
        info.update(chunk_size=chunk, footprint_bytes=total,
                    per_rollout_bytes=None if total is None else total / chunk)  # fmt: skip
        if limit is None or total is None or total <= limit / 2 or chunk <= n_dev:
            return chunk, info
        chunk = max(n_dev, (chunk // 2) // n_dev * n_dev)


def _write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def _read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """'i/n' (0 <= i < n) -> (i, n); None -> None."""
    if text is None:
        return None
    try:
        i, n = (int(x) for x in str(text).split("/"))
    except ValueError:
        raise ValueError(f"shard must look like 'i/n' (e.g. 0/4), got {text!r}") from None
    if not 0 <= i < n:
        raise ValueError(f"shard {text!r}: need 0 <= i < n")
    return i, n


def _read_manifest(mpath: Path, digest: str) -> dict:
    manifest = json.loads(mpath.read_text())
    if manifest["digest"] != digest:
        raise ValueError(f"{mpath.parent} holds another sweep (spec digest "
                         f"{manifest['digest'][:12]}... != {digest[:12]}...)")  # fmt: skip
    return manifest


def _create_manifest(mpath: Path, manifest: dict, digest: str) -> dict:
    """Writes the manifest unless another process (a shard) did first; returns the one on disk."""
    tmp = mpath.with_name(f".{mpath.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(manifest, indent=2, default=str))
    try:
        os.link(tmp, mpath)  # atomic, and fails if the manifest exists
    except FileExistsError:
        return _read_manifest(mpath, digest)
    finally:
        tmp.unlink()
    return manifest


def run_sweep(spec: SweepSpec, out_dir: Path, progress: bool = True,
              max_chunks: int | None = None, devices: int | None = None,
              shard: tuple[int, int] | None = None) -> dict:  # fmt: skip
    """Runs (or resumes) a sweep into out_dir (module docstring).

    Args:
        max_chunks: stop after computing this many new chunks (an "interruption", for tests and
            time-boxed jobs); the sweep resumes on the next call.
        devices: use the first `devices` local devices (default: all).
        shard: (i, n): compute only the chunks c with c % n == i (module docstring).
    Returns:
        {"complete": bool, "computed": new chunks, "skipped": chunks found on disk, ...}.
    """
    out_dir = Path(out_dir)
    (out_dir / "chunks").mkdir(parents=True, exist_ok=True)
    n_dev = devices or jax.device_count()
    p = plan(spec)
    digest = spec.digest()
    mpath = out_dir / MANIFEST
    if mpath.exists():
        manifest = _read_manifest(mpath, digest)
        chunk = int(manifest["chunk_size"])
        runner = make_runner(p)
    else:
        runner = make_runner(p)
        if spec.chunk_size is not None:
            chunk, mem = -(-spec.chunk_size // n_dev) * n_dev, {"chunk_size": spec.chunk_size}
        else:
            chunk, mem = derive_chunk_size(p, runner, n_dev)
        manifest = {
            "spec": spec.to_dict(), "digest": digest, "git_revision": git_revision(),
            "n_sets": p.n_sets, "seeds": spec.seeds, "n_rollouts": p.n_rollouts,
            "chunk_size": chunk, "n_chunks": -(-p.n_rollouts // chunk), "devices": n_dev,
            "memory": mem, "device": jax.devices()[0].device_kind,
        }  # fmt: skip
        manifest = _create_manifest(mpath, manifest, digest)
        chunk = int(manifest["chunk_size"])
    n_chunks = -(-p.n_rollouts // chunk)
    names = list(p.sets)
    header = ["rollout", "set", "seed", *names, *METRICS]
    mine = [c for c in range(n_chunks) if shard is None or c % shard[1] == shard[0]]
    todo = [c for c in mine if not (out_dir / "chunks" / f"chunk_{c:05d}.csv").exists()]
    skipped = len(mine) - len(todo)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        total = p.n_rollouts if shard is None else len(mine) * chunk
        desc = "sweep" if shard is None else f"sweep shard {shard[0]}/{shard[1]}"
        bar = tqdm(total=total, initial=skipped * chunk, unit="rollout", desc=desc)
    computed, t0 = 0, time.perf_counter()
    for c in todo:
        if max_chunks is not None and computed >= max_chunks:
            break
        rows = np.arange(c * chunk, min((c + 1) * chunk, p.n_rollouts))
        padded = np.concatenate([rows, np.full(chunk - rows.size, rows[-1])])
        params, seeds = _shard(rollout_inputs(p, padded), n_dev)
        fn = _COMPILED.get((spec.program_digest(), chunk, n_dev), runner)
        out = {k: np.asarray(v)[: rows.size] for k, v in fn(params, seeds).items()}
        table = []
        for i, r in enumerate(rows):
            s = int(r // spec.seeds)
            table.append([int(r), s, int(spec.seed0 + r % spec.seeds),
                          *[repr(float(p.sets[n][s])) for n in names],
                          *[repr(float(out[k][i])) for k in METRICS]])  # fmt: skip
        _write_csv(out_dir / "chunks" / f"chunk_{c:05d}.csv", header, table)
        computed += 1
        if bar is not None:
            bar.update(rows.size)
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    complete = all((out_dir / "chunks" / f"chunk_{c:05d}.csv").exists() for c in range(n_chunks))
    result = {"complete": complete, "computed": computed, "skipped": skipped,
              "n_chunks": n_chunks, "chunk_size": chunk, "wall_s": wall,
              "n_rollouts": p.n_rollouts, "out_dir": str(out_dir)}  # fmt: skip
    if complete:
        result.update(assemble(out_dir, n_chunks, names))
    return result


def assemble(out_dir: Path, n_chunks: int, names: list[str]) -> dict:
    """results.csv (every rollout, in order) and aggregate.csv (per parameter set)."""
    header, rows = None, []
    for c in range(n_chunks):
        h, r = _read_csv(out_dir / "chunks" / f"chunk_{c:05d}.csv")
        header = header or h
        rows += r
    assert header is not None
    _write_csv(out_dir / "results.csv", header, rows)
    data = {k: np.asarray([row[i] for row in rows], float) for i, k in enumerate(header)}
    agg_header = ["set", *names, "rollouts", "diverged", "collision_free", "collision_free_lo",
                  "collision_free_hi", "mean_pos_error", "mean_pos_error_lo",
                  "mean_pos_error_hi", "max_accel", "max_accel_lo", "max_accel_hi",
                  "min_d_env", "min_d_self", "under_lambda_s", "under_mu_s"]  # fmt: skip
    agg = []
    for s in np.unique(data["set"]).astype(int):
        sel = (data["set"] == s) & (data["diverged"] == 0)
        div = int(((data["set"] == s) & (data["diverged"] != 0)).sum())
        agg.append([s, *[float(data[n][data["set"] == s][0]) for n in names], int(sel.sum()), div,
                    *rate_ci(data["collision_free"][sel] > 0.5),
                    *mean_ci(data["mean_pos_error"][sel]), *mean_ci(data["max_accel"][sel]),
                    float(np.min(data["min_d_env"][sel], initial=np.inf)),
                    float(np.min(data["min_d_self"][sel], initial=np.inf)),
                    float(np.mean(data["under_lambda_s"][sel])),
                    float(np.mean(data["under_mu_s"][sel]))])  # fmt: skip
    _write_csv(out_dir / "aggregate.csv", agg_header, [[repr(v) if isinstance(v, float) else v
                                                         for v in row] for row in agg])  # fmt: skip
    return {"results": str(out_dir / "results.csv"), "aggregate": str(out_dir / "aggregate.csv")}
