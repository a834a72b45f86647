"""The exported bundle: its schema and a numpy-only reader that validates it.

A bundle directory (written by `gms_jax.export.export_bundle`) holds

  manifest.json       schema; units; joint order; the robot (chain, limits, capsules, base
                      transforms, geometry hash); each network's architecture, normalisation and
                      outputs; the controller (method, rows, control period, IK and perception
                      settings); the QP parameters; the SHA-256 of every file below; the git
                      revision; and `content_sha256`, the SHA-256 of the manifest itself
                      (canonical JSON without that field), so an edited manifest is refused too;
  env.safetensors     the env network's weights (`params/Dense_i/{kernel,bias}`, float32);
  self.safetensors    the self network's weights;
  env.onnx, self.onnx the networks as ONNX graphs (inputs q [, point]; see `gms_jax.export`).

`read_bundle` checks the schema, the manifest digest, every file's hash, the geometry hash
(recomputed from the robot arrays), the joint order and every array's shape, and raises
`BundleError` naming the first problem.
"""

from __future__ import annotations

import hashlib
import itertools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gms_jax import constants as C
from gms_jax.provenance import geometry_digest, sha256_file
from gms_jax.realtime.mlp import NumpyMLP

SCHEMA = "gms_jax.bundle/1"
MANIFEST = "manifest.json"
NETWORKS = ("env", "self")
WEIGHTS = {kind: f"{kind}.safetensors" for kind in NETWORKS}
ONNX = {kind: f"{kind}.onnx" for kind in NETWORKS}
UNITS = {
    "q": "rad",
    "dq": "rad per control period",
    "points": "m, world frame (= left arm base)",
    "distance": "m, signed, negative inside",
    "time": "s",
}
# Robot arrays with the shapes they must have (leading axis: left, right).
ROBOT_SHAPES = {
    "base_pos": (2, 3), "base_rot": (2, 3, 3), "body_pos": (2, 8, 3), "body_rot": (2, 8, 3, 3),
    "joint_axis": (2, 7, 3), "joint_anchor": (2, 7, 3), "q_ref": (2, 7), "q_min": (2, 7),
    "q_max": (2, 7), "qd_max": (2, 7), "tcp_pos": (2, 3), "tcp_rot": (2, 3, 3),
    "capsule_a": (2, C.N_CAPSULES, 3), "capsule_b": (2, C.N_CAPSULES, 3),
    "capsule_radius": (2, C.N_CAPSULES),
}  # fmt: skip
METHODS = ("log_barrier_qp", "cbf_qp")
N_JOINTS = C.N_JOINTS


class BundleError(ValueError):
    """A bundle that cannot be used (the message names the file and the mismatch)."""


def joint_order() -> list[str]:
    return [C.prefixed(arm, j) for arm in C.ARMS for j in C.JOINTS]


def manifest_digest(manifest: dict) -> str:
    """SHA-256 of the manifest's canonical JSON, without its own `content_sha256` field."""
    body = {k: v for k, v in manifest.items() if k != "content_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


@dataclass(frozen=True)
class Bundle:
    """A validated bundle: the manifest, the robot arrays and the two networks."""

    path: Path
    manifest: dict
    robot: dict[str, np.ndarray]
    capsule_frame: tuple[int, ...]
    env_net: NumpyMLP
    self_net: NumpyMLP

    @property
    def controller(self) -> dict:
        return self.manifest["controller"]

    @property
    def qp_params(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v, np.float64) for k, v in self.manifest["qp_params"].items()}


def _fail(path: Path, msg: str):
    raise BundleError(f"{path}: {msg}")


def _verified(path: Path, manifest: dict, name: str) -> bytes:
    want = manifest.get("files", {}).get(name)
    f = path / name
    if want is None:
        _fail(path, f"the manifest lists no hash for {name}")
    if not f.is_file():
        _fail(path, f"{name} is missing")
    got = sha256_file(f)
    if got != want:
        _fail(path, f"{name}: SHA-256 {got[:12]}... does not match the manifest's {want[:12]}... "
                    "(corrupted, truncated or replaced file)")  # fmt: skip
    return f.read_bytes()


def _network(path: Path, manifest: dict, kind: str) -> NumpyMLP:
    from safetensors.numpy import load as st_load

    entry = manifest["networks"][kind]
    try:
        weights = st_load(_verified(path, manifest, WEIGHTS[kind]))
    except BundleError:
        raise
    except Exception as e:  # safetensors raises its own types
        _fail(path, f"{WEIGHTS[kind]}: unreadable safetensors ({e})")
    arch, norm = entry["net"], entry["normalisation"]
    n_q = 7 if kind == "env" else N_JOINTS
    q_lo, q_hi = np.asarray(norm["q_lo"], np.float64), np.asarray(norm["q_hi"], np.float64)
    if q_lo.shape != (n_q,) or q_hi.shape != (n_q,) or not np.all(q_hi > q_lo):
        _fail(path, f"{kind} network: bad normalisation bounds")
    features = norm["features"]
    if features not in ("raw", "sincos", "kinematic"):
        _fail(path, f"{kind} network: unknown input features {features!r}")
    n_extra = {"env": 3 * C.N_FRAMES if features == "kinematic" else 3,
               "self": (2 * C.N_CAPSULES) ** 2 if features == "kinematic" else 0}[kind]  # fmt: skip
    n_in = n_q * (1 if features == "raw" else 3) + n_extra
    capsule_heads = kind == "env" and bool(arch.get("capsule_heads", False))
    pairwise = kind == "self" and bool(arch.get("pairwise", False))
    if kind == "env":
        n_out = C.N_CAPSULES if capsule_heads else C.N_FRAMES
    else:
        n_out = C.N_CAPSULES**2 if arch.get("pair_heads") else 1
    if pairwise and not (features == "kinematic" and n_out == C.N_CAPSULES**2):
        _fail(path, "self network: pairwise needs kinematic features and pair heads")
    # A pairwise network's MLP maps one pair's 4 distances to its output.
    widths = [4, *arch["hidden"], 1] if pairwise else [n_in, *arch["hidden"], n_out]
    kernels: list[np.ndarray] = []
    biases: list[np.ndarray] = []
    for i, (w_in, w_out) in enumerate(itertools.pairwise(widths)):
        for name, shape, out in (("kernel", (w_in, w_out), kernels), ("bias", (w_out,), biases)):
            key = f"params/Dense_{i}/{name}"
            if key not in weights:
                _fail(path, f"{WEIGHTS[kind]}: {key} missing for the architecture {arch}")
            if weights[key].shape != shape:
                _fail(path, f"{WEIGHTS[kind]}: {key} has shape {weights[key].shape}, the "
                            f"architecture needs {shape}")  # fmt: skip
            out.append(np.asarray(weights[key], np.float64))
    embedding = None
    if pairwise:
        key, shape = "params/pair_embedding", (n_out, widths[1])
        if key not in weights or weights[key].shape != shape:
            got = weights[key].shape if key in weights else "missing"
            _fail(path, f"{WEIGHTS[kind]}: {key} is {got}, the architecture needs {shape}")
        embedding = np.asarray(weights[key], np.float64)
    n_tensors = 2 * (len(widths) - 1) + pairwise
    if len(weights) != n_tensors:
        _fail(path, f"{WEIGHTS[kind]}: {len(weights)} tensors, the architecture has "
                    f"{n_tensors}")  # fmt: skip
    frames = tuple(int(f) for f in manifest["robot"]["capsule_frame"])
    if capsule_heads and frames != C.CAPSULE_FRAMES:
        _fail(path, f"env network: capsule heads need the capsules {C.CAPSULES} (frames "
                    f"{C.CAPSULE_FRAMES}), the robot has frames {frames}")  # fmt: skip
    return NumpyMLP(kind=kind, features=norm["features"], activation=arch["activation"],
                    q_lo=q_lo, q_hi=q_hi, kernels=tuple(kernels), biases=tuple(biases),
                    link_heads=C.LINK_CAPSULES if capsule_heads else None,
                    pair_embedding=embedding)  # fmt: skip


def read_bundle(path: str | Path) -> Bundle:
    """Loads and validates a bundle directory (module docstring); raises `BundleError`."""
    path = Path(path)
    mpath = path / MANIFEST
    if not mpath.is_file():
        _fail(path, f"no {MANIFEST} (not a gms_jax bundle: experiments/export.py writes one)")
    try:
        manifest = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        _fail(path, f"{MANIFEST} is not valid JSON ({e})")
    if not isinstance(manifest, dict) or manifest.get("schema") != SCHEMA:
        got = manifest.get("schema") if isinstance(manifest, dict) else None
        _fail(path, f"schema {got!r}, this controller reads {SCHEMA!r}")
    if manifest.get("content_sha256") != manifest_digest(manifest):
        _fail(path, f"{MANIFEST} was edited after export (content_sha256 does not match)")
    if manifest["joint_order"] != joint_order():
        _fail(path, f"joint order {manifest['joint_order']} is not {joint_order()}")
    rob = manifest["robot"]
    robot = {}
    for name, shape in ROBOT_SHAPES.items():
        arr = np.asarray(rob["arrays"].get(name, []), np.float64)
        if arr.shape != shape or not np.all(np.isfinite(arr)):
            _fail(path, f"robot.{name} has shape {arr.shape} (needs {shape}, finite)")
        robot[name] = arr
    frames = tuple(int(f) for f in rob["capsule_frame"])
    if len(frames) != C.N_CAPSULES or not all(0 <= f < C.N_FRAMES for f in frames):
        _fail(path, f"robot.capsule_frame {frames} is not a frame index per capsule")
    ghash = geometry_digest([robot[f] for f in C.GEOMETRY_FIELDS], frames)
    if ghash != rob["geometry_hash"]:
        _fail(path, "robot.geometry_hash does not match the robot arrays")
    for kind in NETWORKS:
        if manifest["networks"][kind]["geometry_hash"] != ghash:
            _fail(path, f"the {kind} network was trained for another robot geometry")
    ctrl = manifest["controller"]
    if ctrl["method"] not in METHODS:
        _fail(path, f"controller.method {ctrl['method']!r} is not one of {METHODS}")
    for f in ONNX.values():
        _verified(path, manifest, f)
    return Bundle(path=path, manifest=manifest, robot=robot, capsule_frame=frames,
                  env_net=_network(path, manifest, "env"),
                  self_net=_network(path, manifest, "self"))  # fmt: skip
