"""Writes the bundle the real-time controller runs (`gms_jax.realtime.bundle` has the schema).

`export_bundle` takes what the research code produced (the two distance checkpoints, a
`QPParams` such as a sweep's best_params.json, the controller's static options) and writes a
self-describing directory: weights as safetensors, each network as ONNX, and a manifest with
the robot geometry, the controller and every file's hash. Files are written atomically and the
manifest last, so an interrupted export never leaves a bundle that validates.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from safetensors.numpy import save as st_save

from gms_jax import constants as C
from gms_jax.checks import require
from gms_jax.control import QPParams
from gms_jax.distance.checkpoint import Checkpoint, load_checkpoint
from gms_jax.export.onnx import mlp_to_onnx, onnx_parity
from gms_jax.provenance import (
    atomic_write_bytes,
    atomic_write_text,
    geometry_digest,
    git_revision,
    sha256_file,
)
from gms_jax.realtime.bundle import (
    MANIFEST,
    METHODS,
    ONNX,
    ROBOT_SHAPES,
    SCHEMA,
    UNITS,
    WEIGHTS,
    joint_order,
    manifest_digest,
)
from gms_jax.robot.model import load_mj_model, robot_arrays


@dataclass(frozen=True)
class ExportConfig:
    """The controller a bundle describes (static options of `gms_jax.control.Controller`,
    plus the IK and perception settings of the rollout's control step).

    Attributes:
        method: `log_barrier_qp` or `cbf_qp`.
        barrier: `paper` or `log` row form; mode: `linearized` or `sqp`.
        env_rows: d_env rows per arm (the nearest links).
        self_rows: arm-arm rows: the k smallest outputs of a pair-head self network (the k
            nearest capsule pairs, as `LearnedDistance.self_rows`), capped at the network's
            outputs (1 for a single-output network).
        sqp_iters, solver_iters: as `Controller`.
        control_period_s: the period the per-step QP bounds are written for [s].
        ik_iters, ik_damping, ik_step_clip, ik_rot_weight: `robot.ik.ik_dls` settings.
        r_cap: vicinity radius [m]; robot_margin: robot-point removal margin [m].
        candidates: points per link the real-time controller runs the env network on (picked
            by exact capsule distance); None: every filtered point (the JAX semantics).
        env_gate: the real-time controller runs the env network only for links whose exact
            distance to the filtered cloud is below this [m]; farther links give no row
            (`gms_jax.realtime.controller` shows why no log-barrier row beyond ~0.16 m can bind
            with the paper's parameters). `auto` (default): GATE_BASE (0.2 m) plus the env
            network's largest error on its held-out set (`eval.json` beside the checkpoint),
            so a link the network could place inside the binding range is never skipped; no
            gate when the checkpoint has no evaluation. None: every link.
        self_margin: a pairwise self network runs in the real-time controller only on the
            capsule pairs whose output, if within this [m] of the pair's distance, could give
            an arm-arm row (`gms_jax.realtime.Controller._self_pairs`). `auto` (default): the
            self network's largest error on its held-out set (`eval.json` beside the
            checkpoint); None (also for a self network that is not pairwise, or one without an
            evaluation): every pair.
        net_dtype: the real-time controller's network arithmetic, `float32` (the weights' own
            precision; ~2x faster) or `float64` (the JAX controller's numbers to ~1e-9 rad).
    """

    method: str = "log_barrier_qp"
    barrier: str = "log"
    mode: str = "linearized"
    env_rows: int = C.ENV_ROWS
    self_rows: int = C.SELF_ROWS
    sqp_iters: int = 3
    solver_iters: int = 20
    control_period_s: float = 0.025
    ik_iters: int = 5
    ik_damping: float = 0.05
    ik_step_clip: float = 0.2
    ik_rot_weight: float = 1.0
    r_cap: float = C.R_CAP
    robot_margin: float = 0.01
    candidates: int | None = 8
    env_gate: float | str | None = "auto"
    self_margin: float | str | None = "auto"
    net_dtype: str = "float32"

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"export.method must be one of {METHODS}, got {self.method!r}")
        if self.barrier not in ("paper", "log"):
            raise ValueError(f"export.barrier must be paper or log, got {self.barrier!r}")
        if self.mode not in ("linearized", "sqp"):
            raise ValueError(f"export.mode must be linearized or sqp, got {self.mode!r}")
        if not 1 <= self.env_rows <= C.N_FRAMES:
            raise ValueError(f"export.env_rows must be in [1, {C.N_FRAMES}], got {self.env_rows}")
        if not 1 <= self.self_rows <= C.N_CAPSULES**2:
            raise ValueError(f"export.self_rows must be in [1, {C.N_CAPSULES**2}], got "
                             f"{self.self_rows}")  # fmt: skip
        gate = self.env_gate
        if gate is not None and gate != "auto" and not (isinstance(gate, int | float) and gate > 0):
            raise ValueError(f"export.env_gate must be 'auto', None or > 0 [m], got {gate!r}")
        m = self.self_margin
        if m is not None and m != "auto" and not (isinstance(m, int | float) and m >= 0):
            raise ValueError(f"export.self_margin must be 'auto', None or >= 0 [m], got {m!r}")
        if self.net_dtype not in ("float32", "float64"):
            raise ValueError(f"export.net_dtype must be float32 or float64, got {self.net_dtype!r}")
        if self.candidates is not None and self.candidates < 1:
            raise ValueError(f"export.candidates must be None or >= 1, got {self.candidates}")
        require("export", "> 0", control_period_s=self.control_period_s, r_cap=self.r_cap)
        require("export", ">= 0", robot_margin=self.robot_margin)

    def controller(self, self_outputs: int, env_gate: float | None = None,
                   self_margin: float | None = None) -> dict:  # fmt: skip
        """The manifest's controller section for a self network with `self_outputs` and the
        resolved env gate and self margin (`resolve_env_gate`, `resolve_self_margin`)."""
        return {
            "method": self.method, "barrier": self.barrier, "mode": self.mode,
            "env_rows": self.env_rows, "self_rows": min(self.self_rows, self_outputs),
            "sqp_iters": self.sqp_iters,
            "solver_iters": self.solver_iters, "control_period_s": self.control_period_s,
            "ik": {"iters": self.ik_iters, "damping": self.ik_damping,
                   "step_clip": self.ik_step_clip, "rot_weight": self.ik_rot_weight},
            "perception": {"r_cap": self.r_cap, "robot_margin": self.robot_margin},
            "candidates": self.candidates, "env_gate": env_gate, "self_margin": self_margin,
            "net_dtype": self.net_dtype,
        }  # fmt: skip


GATE_BASE = 0.2  # [m] above the ~0.16 m beyond which no row can bind (realtime.controller)


def held_out_max_error(ckpt: Checkpoint) -> float | None:
    """A checkpoint's largest |error| [m] on its held-out set (`eval.json` beside it; None
    without one)."""
    path = Path(ckpt.path) / "eval.json"
    if not path.is_file():
        return None
    return float(json.loads(path.read_text())["metrics"]["max_abs_error"])


def resolve_env_gate(cfg: ExportConfig, env: Checkpoint) -> float | None:
    """The bundle's env gate [m]: cfg.env_gate, or for `auto` GATE_BASE + the env network's
    held-out max |error| (None without an evaluation)."""
    if cfg.env_gate != "auto":
        return None if cfg.env_gate is None else float(cfg.env_gate)
    err = held_out_max_error(env)
    return None if err is None else round(GATE_BASE + err, 4)


def resolve_self_margin(cfg: ExportConfig, self_: Checkpoint) -> float | None:
    """The bundle's self margin [m]: None unless the self network is pairwise; cfg.self_margin,
    or for `auto` the self network's held-out max |error| rounded up to 0.1 mm (None without an
    evaluation)."""
    if not self_.net.cfg.pairwise or cfg.self_margin is None:
        return None
    if cfg.self_margin != "auto":
        return float(cfg.self_margin)
    err = held_out_max_error(self_)
    return None if err is None else math.ceil(err * 1e4) / 1e4


def params_dict(params: QPParams) -> dict:
    return {f.name: np.asarray(getattr(params, f.name), np.float64).tolist()
            for f in dataclasses.fields(params)}  # fmt: skip


def load_params(path: Path | None, dtype=None) -> QPParams:
    """A QPParams file (e.g. a sweep's best_params.json), or the paper's defaults for None."""
    if path is None:
        return QPParams.create(dtype=dtype)
    values = json.loads(Path(path).read_text())
    return QPParams.create(dtype=dtype, **values)


def _robot_section(arrays: dict[str, np.ndarray], frames) -> dict:
    return {
        "arrays": {name: np.asarray(arrays[name], np.float64).tolist() for name in ROBOT_SHAPES},
        "capsule_frame": list(frames),
        "capsule_names": list(C.CAPSULES),
        "frame_names": list(C.LINK_BODIES),
        "geometry_hash": geometry_digest([arrays[f] for f in C.GEOMETRY_FIELDS], frames),
        "description": "per arm (left, right): link0 pose in the world (base_pos, base_rot "
                       "world <- link0), chain offsets parent <- frame (body_pos, body_rot), "
                       "hinge axes and anchors in their frames, q_ref, limits, TCP in the hand, "
                       "capsules (endpoints in their frame, radius)",
    }  # fmt: skip


def _network_files(ckpt: Checkpoint) -> tuple[bytes, bytes, dict, float | None]:
    from flax import traverse_util

    flat = traverse_util.flatten_dict(ckpt.params, sep="/")
    weights = {k: np.ascontiguousarray(np.asarray(v, np.float32)) for k, v in flat.items()}
    net = ckpt.net
    model = mlp_to_onnx(net.cfg, net.q_lo, net.q_hi, weights, net.chain)
    params32 = {"params": {k: v for k, v in ckpt.params["params"].items()}}

    def apply(q, point):
        p = None if point is None else jnp.asarray(point)
        return net.apply(params32, jnp.asarray(q), p)

    parity = onnx_parity(model, apply, net.cfg)
    m = ckpt.manifest
    entry = {
        "net": m["net"],
        "normalisation": m["normalisation"],
        "outputs": m["outputs"],
        "inputs": ["q (7,) rad, point (3,) m in the arm's base frame"] if net.cfg.kind == "env"
        else ["q (14,) rad"],
        "geometry_hash": m["geometry_hash"],
        "checkpoint": {"path": str(ckpt.path), "step": m.get("step"),
                       "git_revision": m.get("git_revision"), "metrics": m.get("metrics", {})},
        "onnx_max_abs_diff_vs_flax": parity,
    }  # fmt: skip
    return st_save(weights), model.SerializeToString(), entry, parity


def export_bundle(out_dir: Path, env: Path | Checkpoint, self_: Path | Checkpoint,
                  params: QPParams, cfg: ExportConfig = ExportConfig(), source: dict | None = None,
                  mj_model=None) -> Path:  # fmt: skip
    """Writes the bundle (module docstring); returns its manifest path.

    The robot section is read from `mj_model` (default: the project's dual FR3) in float64,
    whatever JAX's precision. Raises `CheckpointError` for a checkpoint of another kind or
    another robot geometry.
    """
    out_dir = Path(out_dir)
    arrays, frames, _, _ = robot_arrays(mj_model if mj_model is not None else load_mj_model())
    robot = _robot_section(arrays, frames)
    ghash = robot["geometry_hash"]
    ckpts = {
        "env": env if isinstance(env, Checkpoint) else load_checkpoint(env, "env", ghash),
        "self": self_ if isinstance(self_, Checkpoint) else load_checkpoint(self_, "self", ghash),
    }
    networks = {}
    for kind, ckpt in ckpts.items():
        weights, model, entry, _ = _network_files(ckpt)
        atomic_write_bytes(out_dir / WEIGHTS[kind], weights)
        atomic_write_bytes(out_dir / ONNX[kind], model)
        networks[kind] = entry
    files = [*WEIGHTS.values(), *ONNX.values()]
    manifest = {
        "schema": SCHEMA,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "git_revision": git_revision(),
        "units": UNITS,
        "joint_order": joint_order(),
        "robot": robot,
        "networks": networks,
        "controller": cfg.controller(
            ckpts["self"].net.cfg.n_outputs,
            resolve_env_gate(cfg, ckpts["env"]),
            resolve_self_margin(cfg, ckpts["self"]),
        ),
        "qp_params": params_dict(params.validate()),
        "source": source or {},
        "files": {name: sha256_file(out_dir / name) for name in files},
    }
    manifest["content_sha256"] = manifest_digest(manifest)
    atomic_write_text(out_dir / MANIFEST, json.dumps(manifest, indent=2))
    return out_dir / MANIFEST
