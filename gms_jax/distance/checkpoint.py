"""Checkpoints of the distance networks: safetensors weights plus a JSON manifest.

A checkpoint directory holds
  manifest.json          schema, architecture (`NetConfig`), input normalisation, joint order,
                         units, the robot's geometry hash, git revision, training config and
                         step, and the SHA-256 of every file below;
  params.safetensors     the network weights (names like `params/Dense_0/kernel`);
  opt_state.safetensors  the optimiser state (leaves in tree order), for resuming.
Files are written to temporary names and renamed, the manifest last, so an interrupted save
leaves the previous checkpoint intact. Loading checks the schema, the requested kind, the joint
order, the geometry hash and every file's hash, and names what does not match.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from gms_jax import constants as C
from gms_jax.distance.kinematic import KinematicChain
from gms_jax.distance.nets import DistanceMLP, NetConfig, make_net
from gms_jax.provenance import atomic_write_bytes, atomic_write_text, git_revision, sha256_file

SCHEMA = "gms_jax.distance/1"
PARAMS_FILE = "params.safetensors"
OPT_FILE = "opt_state.safetensors"
MANIFEST = "manifest.json"
UNITS = {
    "q": "rad",
    "point": "m, in the arm's base frame (link0)",
    "distance": "m, signed, negative inside",
}


class CheckpointError(ValueError):
    """A checkpoint that cannot be used as asked (message names the mismatch)."""


def joint_order(kind: str) -> list[str]:
    """The network's joint inputs, in order."""
    if kind == "env":
        return list(C.JOINTS)
    return [C.prefixed(arm, j) for arm in C.ARMS for j in C.JOINTS]


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint: the network, its weights and the manifest."""

    net: DistanceMLP
    params: Any
    manifest: dict
    path: Path

    @property
    def cfg(self) -> NetConfig:
        return self.net.cfg


def _flatten(params) -> dict[str, np.ndarray]:
    flat = traverse_util.flatten_dict(jax.device_get(params), sep="/")
    return {k: np.ascontiguousarray(np.asarray(v)) for k, v in flat.items()}


def _leaves(tree) -> dict[str, np.ndarray]:
    leaves = jax.tree.leaves(jax.device_get(tree))
    return {f"{i:05d}": np.ascontiguousarray(np.asarray(x)) for i, x in enumerate(leaves)}


def save_checkpoint(
    path: Path,
    net: DistanceMLP,
    params,
    *,
    geometry_hash: str,
    opt_state=None,
    step: int = 0,
    config: dict | None = None,
    metrics: dict | None = None,
) -> Path:
    """Writes a checkpoint directory (module docstring); returns its manifest path."""
    path = Path(path)
    files = {PARAMS_FILE: st_save(_flatten(params))}
    if opt_state is not None:
        files[OPT_FILE] = st_save(_leaves(opt_state))
    for name, data in files.items():
        atomic_write_bytes(path / name, data)
    manifest = {
        "schema": SCHEMA,
        "kind": net.cfg.kind,
        "net": net.cfg.to_dict(),
        "normalisation": {
            "q_lo": list(net.q_lo),
            "q_hi": list(net.q_hi),
            "features": net.cfg.features,
            "rule": "x = 2 (q - q_lo) / (q_hi - q_lo) - 1; sincos adds sin q, cos q; "
            "kinematic adds the forward-kinematics features of gms_jax.distance.kinematic",
            **({"kinematics": net.chain.to_dict()} if net.chain is not None else {}),
        },
        "joint_order": joint_order(net.cfg.kind),
        "outputs": output_names(net.cfg),
        **({"heads": list(C.CAPSULES)} if net.cfg.capsule_heads else {}),
        "units": UNITS,
        "geometry_hash": geometry_hash,
        "git_revision": git_revision(),
        "step": int(step),
        "config": config or {},
        "metrics": metrics or {},
        "files": {name: sha256_file(path / name) for name in files},
    }
    atomic_write_text(path / MANIFEST, json.dumps(manifest, indent=2, default=float))
    return path / MANIFEST


def read_manifest(path: Path) -> dict:
    path = Path(path)
    mpath = path / MANIFEST
    if not mpath.is_file():
        raise CheckpointError(f"{path}: no {MANIFEST} (not a gms_jax distance checkpoint)")
    try:
        manifest = json.loads(mpath.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{mpath}: corrupted manifest ({e})") from e
    if manifest.get("schema") != SCHEMA:
        raise CheckpointError(f"{mpath}: schema {manifest.get('schema')!r}, expected {SCHEMA!r}")
    return manifest


def _read_verified(path: Path, name: str, manifest: dict) -> dict[str, np.ndarray]:
    fpath = path / name
    want = manifest.get("files", {}).get(name)
    if want is None or not fpath.is_file():
        raise CheckpointError(f"{path}: {name} missing")
    got = sha256_file(fpath)
    if got != want:
        raise CheckpointError(
            f"{fpath}: SHA-256 {got[:12]}... does not match the manifest's {want[:12]}... "
            "(truncated, corrupted or replaced file)"
        )
    try:
        return st_load(fpath.read_bytes())
    except Exception as e:  # safetensors raises its own error types
        raise CheckpointError(f"{fpath}: unreadable safetensors file ({e})") from e


def load_checkpoint(
    path: Path, kind: str | None = None, geometry_hash: str | None = None, dtype=None
) -> Checkpoint:
    """Loads and validates a checkpoint (module docstring).

    Args:
        path: the checkpoint directory.
        kind: `env` or `self` if the caller needs that network (mismatch refused).
        geometry_hash: the robot's `geometry_hash`; a network trained for another geometry
            is refused.
        dtype: cast the weights (default: as stored, float32).
    """
    path = Path(path)
    manifest = read_manifest(path)
    if kind is not None and manifest["kind"] != kind:
        raise CheckpointError(f"{path}: a {manifest['kind']!r} network, not {kind!r}")
    if geometry_hash is not None and manifest["geometry_hash"] != geometry_hash:
        raise CheckpointError(
            f"{path}: trained for geometry {manifest['geometry_hash'][:12]}..., this robot is "
            f"{geometry_hash[:12]}... (other base transform or capsules)"
        )
    if manifest["joint_order"] != joint_order(manifest["kind"]):
        raise CheckpointError(f"{path}: joint order {manifest['joint_order']} is not gms_jax's")
    try:
        cfg = NetConfig(**{**manifest["net"], "hidden": tuple(manifest["net"]["hidden"])})
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: bad architecture in the manifest ({e})") from e
    norm = manifest["normalisation"]
    chain = None
    if cfg.features == "kinematic":
        try:
            chain = KinematicChain.from_dict(norm["kinematics"])
        except (KeyError, TypeError, ValueError) as e:
            raise CheckpointError(f"{path}: kinematic network without a valid chain ({e})") from e
    net = make_net(cfg, norm["q_lo"], norm["q_hi"], chain)
    template = _init_template(net)
    stored = _read_verified(path, PARAMS_FILE, manifest)
    want = traverse_util.flatten_dict(template, sep="/")
    if set(stored) != set(want):
        raise CheckpointError(
            f"{path}: weights {sorted(set(stored) ^ set(want))} do not match the architecture"
        )
    for name, arr in want.items():
        if stored[name].shape != arr.shape:
            raise CheckpointError(
                f"{path}: {name} has shape {stored[name].shape}, architecture needs {arr.shape}"
            )
    flat = {tuple(k.split("/")): jnp.asarray(v, dtype or v.dtype) for k, v in stored.items()}
    return Checkpoint(
        net=net, params=traverse_util.unflatten_dict(flat), manifest=manifest, path=path
    )


def load_opt_state(path: Path, template):
    """The stored optimiser state, in the structure of `template` (a fresh `tx.init`)."""
    path = Path(path)
    manifest = read_manifest(path)
    stored = _read_verified(path, OPT_FILE, manifest)
    leaves, treedef = jax.tree.flatten(template)
    if len(stored) != len(leaves):
        raise CheckpointError(
            f"{path}: optimiser state has {len(stored)} leaves, expected {len(leaves)}"
        )
    restored = []
    for i, leaf in enumerate(leaves):
        arr = stored[f"{i:05d}"]
        if arr.size == np.size(leaf):  # safetensors stores 0-d arrays as shape (1,)
            arr = arr.reshape(np.shape(leaf))
        if arr.shape != np.shape(leaf):
            raise CheckpointError(
                f"{path}: optimiser leaf {i} shape {arr.shape} != {np.shape(leaf)}"
            )
        restored.append(jnp.asarray(arr, np.asarray(leaf).dtype))
    return jax.tree.unflatten(treedef, restored)


def output_names(cfg: NetConfig) -> list[str]:
    """The meaning of each network output, in order (the distance is their minimum)."""
    if cfg.kind == "env":  # capsule heads: the heads' minimum per link, still 9 outputs
        return list(C.LINK_BODIES)
    if cfg.pair_heads:
        return [f"d({a}, {b})" for a in C.CAPSULES for b in C.CAPSULES]
    return ["d_self"]


def _init_template(net: DistanceMLP):
    q = jnp.zeros(net.cfg.n_joints, jnp.float32)
    p = jnp.zeros(3, jnp.float32) if net.cfg.kind == "env" else None
    return jax.eval_shape(lambda: net.init(jax.random.PRNGKey(0), q, p))
