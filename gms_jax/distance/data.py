"""Training data for the distance networks, generated on the device inside jit from the exact
capsule geometry (`gms_jax.geometry`): no files on the hot path.

d_env (FACTS 8, Koptev et al.): configurations uniform over the joint ranges widened by 5 %;
for every capsule of the arm (each link has one or two), points
  inside   25  uniform in the capsule's ball around a random axis point,
  surface  10  on the capsule's surface (axis point + radius along a random direction),
  outside  35  radius + U(0, 0.25) m from a random axis point (near the surface),
  close    20  uniform in the capsule's bounding box grown by 0.1 m,
  far      20  uniform in the workspace box x, y in [-1, 1], z in [-0.2, 1.3] m,
all in the arm's base frame, each labelled with its exact distance to every link (9 labels).
d_self: candidate configurations of both arms uniform over the widened ranges, then
importance-resampled without replacement (Gumbel top-k) with weight exp(-max(d, 0) / scale)
so that near-contact distances are well represented; the histogram is in the training report.
Each sample carries the minimum and all 12 x 12 capsule-pair distances (for pair heads).

Held-out test sets are drawn once from a seed (`held_out_set`) and stored as `.npz` with the
SHA-256 of their arrays; a stored set is reloaded only if its hash and shapes still match.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gms_jax import constants as C
from gms_jax.checks import require
from gms_jax.geometry.oracle import arm_point_distances, per_link_min, self_distance_matrix
from gms_jax.robot.kinematics import arm_capsules, arm_fk
from gms_jax.robot.model import ArmModel, DualArm

WORKSPACE_LO = (-1.0, -1.0, -0.2)  # FACTS 8 "far" box [m]
WORKSPACE_HI = (1.0, 1.0, 1.3)


@dataclass(frozen=True)
class EnvSampling:
    """Points per capsule and configuration (FACTS 8), and the joint-range widening."""

    inside: int = 25
    surface: int = 10
    outside: int = 35
    close: int = 20
    far: int = 20
    outside_max: float = 0.25
    close_margin: float = 0.1
    widen: float = 0.05

    def __post_init__(self):
        counts = (self.inside, self.surface, self.outside, self.close, self.far)
        if min(counts) < 0 or sum(counts) < 1:
            raise ValueError(f"env point counts must be >= 0 with a positive sum, got {counts}")
        require("train.env_sampling", "> 0", outside_max=self.outside_max)
        require("train.env_sampling", ">= 0", close_margin=self.close_margin, widen=self.widen)

    @property
    def per_capsule(self) -> int:
        return self.inside + self.surface + self.outside + self.close + self.far


@dataclass(frozen=True)
class SelfSampling:
    """Importance sampling of arm-arm configurations (module docstring)."""

    oversample: int = 8
    scale: float = 0.1
    widen: float = 0.05

    def __post_init__(self):
        require("train.self_sampling", ">= 1", oversample=self.oversample)
        require("train.self_sampling", "> 0", scale=self.scale)
        require("train.self_sampling", ">= 0", widen=self.widen)


@struct.dataclass
class EnvBatch:
    """q (B, 7) [rad]; points (B, P, 3) in the arm's base frame [m]; labels (B, P, 9) per link
    and capsule_labels (B, P, 12) per capsule [m]."""

    q: jax.Array
    points: jax.Array
    labels: jax.Array
    capsule_labels: jax.Array


@struct.dataclass
class SelfBatch:
    """q (B, 14) [rad]; d (B,) minimum arm-arm distance [m]; pairs (B, 144) the distance
    of every (left capsule, right capsule) pair, row-major [m]."""

    q: jax.Array
    d: jax.Array
    pairs: jax.Array


def local_arm(robot: DualArm) -> ArmModel:
    """The arm in its own base frame (both FR3 arms are the same robot; checked)."""
    arms = jax.tree.map(np.asarray, robot.arms)
    for name in ("body_pos", "body_rot", "joint_axis", "q_min", "q_max", "capsule_a",
                 "capsule_radius"):  # fmt: skip
        left, right = getattr(arms, name)
        if not np.allclose(left, right, atol=1e-12):
            raise ValueError(f"the two arms differ in {name}: one d_env network cannot serve both")
    one = jax.tree.map(lambda x: x[0], robot.arms)
    return one.replace(
        base_pos=jnp.zeros_like(one.base_pos), base_rot=jnp.eye(3, dtype=one.base_rot.dtype)
    )


def widened_limits(lo, hi, frac: float):
    """Joint ranges widened by `frac` of their width, about their centres."""
    mid, half = (hi + lo) / 2, (hi - lo) / 2
    return mid - (1 + frac) * half, mid + (1 + frac) * half


def _unit(key, shape, dtype):
    v = jax.random.normal(key, (*shape, 3), dtype)
    return v / jnp.linalg.norm(v, axis=-1, keepdims=True)


def link_labels(arm: ArmModel, q: jax.Array, points: jax.Array) -> jax.Array:
    """Exact per-link distances (P, 9) [m] from one arm at q (7,) to points (P, 3)."""
    return per_link_min(arm.capsule_frame, arm_point_distances(arm, q, points)).T


def _env_points(key, arm: ArmModel, q, s: EnvSampling):
    """Points (12 * per_capsule, 3) around the capsules of one arm at q."""
    caps = arm_capsules(arm, arm_fk(arm, q))
    dtype = caps.a.dtype
    n_caps = caps.a.shape[0]
    ks = jax.random.split(key, 8)

    def around(k, n, radius_fn):
        k1, k2, k3 = jax.random.split(k, 3)
        t = jax.random.uniform(k1, (n_caps, n, 1), dtype)
        axis = caps.a[:, None] + t * (caps.b - caps.a)[:, None]
        return axis + radius_fn(k3, (n_caps, n, 1)) * _unit(k2, (n_caps, n), dtype)

    r = caps.radius[:, None, None]
    inside = around(ks[0], s.inside, lambda k, sh: r * jax.random.uniform(k, sh, dtype) ** (1 / 3))
    surface = around(ks[1], s.surface, lambda k, sh: r * jnp.ones(sh, dtype))
    outside = around(
        ks[2], s.outside, lambda k, sh: r + s.outside_max * jax.random.uniform(k, sh, dtype)
    )
    lo = jnp.minimum(caps.a, caps.b) - caps.radius[:, None] - s.close_margin
    hi = jnp.maximum(caps.a, caps.b) + caps.radius[:, None] + s.close_margin
    u = jax.random.uniform(ks[3], (n_caps, s.close, 3), dtype)
    close = lo[:, None] + u * (hi - lo)[:, None]
    w_lo, w_hi = jnp.asarray(WORKSPACE_LO, dtype), jnp.asarray(WORKSPACE_HI, dtype)
    far = w_lo + jax.random.uniform(ks[4], (n_caps, s.far, 3), dtype) * (w_hi - w_lo)
    return jnp.concatenate([inside, surface, outside, close, far], axis=1).reshape(-1, 3)


def env_batch(key: jax.Array, arm: ArmModel, n_q: int, s: EnvSampling = EnvSampling()) -> EnvBatch:
    """A d_env batch of n_q configurations x (12 x s.per_capsule) points (jit-friendly)."""
    kq, kp = jax.random.split(key)
    lo, hi = widened_limits(arm.q_min, arm.q_max, s.widen)
    q = lo + jax.random.uniform(kq, (n_q, 7), lo.dtype) * (hi - lo)
    points = jax.vmap(lambda k, qi: _env_points(k, arm, qi, s))(jax.random.split(kp, n_q), q)
    caps = jax.vmap(lambda qi, p: arm_point_distances(arm, qi, p))(q, points)  # (B, 12, P)
    labels = per_link_min(arm.capsule_frame, caps)
    return EnvBatch(q=q, points=points, labels=jnp.swapaxes(labels, 1, 2),
                    capsule_labels=jnp.swapaxes(caps, 1, 2))  # fmt: skip


def self_pairs(robot: DualArm, q: jax.Array) -> jax.Array:
    """Exact distances (144,) [m] of the 12 x 12 capsule pairs at q (14,) (the pair labels)."""
    return self_distance_matrix(robot, q).reshape(-1)


def self_distance(robot: DualArm, q: jax.Array) -> jax.Array:
    """Exact minimum arm-arm distance () [m] at q (14,) (the d_self label)."""
    return jnp.min(self_pairs(robot, q))


def self_batch(
    key: jax.Array, robot: DualArm, n: int, s: SelfSampling = SelfSampling()
) -> SelfBatch:
    """n arm-arm configurations, importance-resampled towards contact (module docstring)."""
    kq, kg = jax.random.split(key)
    lo, hi = widened_limits(robot.q_min, robot.q_max, s.widen)
    pool = n * s.oversample
    q = lo + jax.random.uniform(kq, (pool, C.N_JOINTS), lo.dtype) * (hi - lo)
    pairs = jax.vmap(lambda qi: self_pairs(robot, qi))(q)
    d = pairs.min(axis=-1)
    if s.oversample == 1:
        return SelfBatch(q=q, d=d, pairs=pairs)
    log_w = -jnp.maximum(d, 0.0) / s.scale
    _, idx = jax.lax.top_k(log_w + jax.random.gumbel(kg, (pool,), d.dtype), n)
    return SelfBatch(q=q[idx], d=d[idx], pairs=pairs[idx])


# ---- held-out test sets -------------------------------------------------------------------


def array_hash(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over the named arrays' dtypes, shapes and bytes (sorted by name)."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def held_out_set(kind: str, robot: DualArm, seed: int, size: int, cache_dir: Path | None = None):
    """The fixed held-out set of `kind` (`env`: `size` configurations of EnvBatch; `self`:
    `size` SelfBatch samples) for a seed, as numpy arrays plus their hash.

    With cache_dir, the set is stored there once (`<kind>_<seed>_<size>_<geometry>.npz`) and
    reloaded on later calls after checking its hash; a mismatch regenerates it.
    Returns (dict of arrays, sha256).
    """
    from gms_jax.robot import geometry_hash

    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"{kind}_{seed}_{size}_{geometry_hash(robot)[:12]}.npz"
        if path.exists():
            with np.load(path) as z:
                arrays = {k: z[k] for k in z.files if k != "sha256"}
                stored = str(z["sha256"]) if "sha256" in z.files else ""
            if stored == array_hash(arrays):
                return arrays, stored
    key = jax.random.PRNGKey(seed)
    if kind == "env":
        b = jax.jit(env_batch, static_argnums=2)(key, local_arm(robot), size)
        arrays = {"q": b.q, "points": b.points, "labels": b.labels}
    elif kind == "self":
        b = jax.jit(self_batch, static_argnums=2)(key, robot, size)
        arrays = {"q": b.q, "d": b.d}
    else:
        raise ValueError(f"kind must be 'env' or 'self', got {kind!r}")
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    digest = array_hash(arrays)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.npz")  # runs side by side
        np.savez(tmp, sha256=np.asarray(digest), **arrays)
        tmp.replace(path)
    return arrays, digest
