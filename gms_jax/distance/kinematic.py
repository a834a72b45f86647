"""Kinematic input features of the distance networks (`features="kinematic"`).

The paper's networks see the joint angles and, for d_env, the point in the arm's base frame;
everything about the links' shapes must then be learned through the forward kinematics. With
kinematic features the network still takes (q, point) but first runs the arm's forward
kinematics (differentiable, inside the network):

- env: the point expressed in each of the arm's 9 link frames, R_i^T (p - o_i) (27 numbers;
  frame 0 is the base, so the point itself is among them), beside the joint features. Each
  per-link output is then a function of the point in its own link's frame, which is the
  representation of Li et al. 2024 (robot distance fields in link frames) in one network.
- self: the distances between every left and every right keypoint (24 x 24 = 576), the
  keypoints being the capsule segment endpoints of each arm in the world (both bases), beside
  the joint features.

Both are smooth in q (the keypoint distances use sqrt(|.|^2 + eps^2), eps = 1 mm), so the QP's
gradient by autodiff stays continuous. The chain (`KinematicChain`) is stored in every
checkpoint's manifest, so a network carries the kinematics it was trained with; the manifest's
geometry hash ties both to the robot.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np

from gms_jax import constants as C
from gms_jax.robot.kinematics import arm_fk
from gms_jax.robot.model import DualArm

KEYPOINT_EPS = 1e-3  # [m] smoothing of the keypoint distances at 0
_CHAIN_FIELDS = ("body_pos", "body_rot", "joint_axis", "joint_anchor", "q_ref")
_FIELDS = (*_CHAIN_FIELDS, "base_pos", "base_rot", "capsule_a", "capsule_b")


def _tuples(x) -> tuple:
    """An array as nested tuples of floats (hashable)."""
    x = np.asarray(x, np.float64)
    return tuple(float(v) if x.ndim == 1 else _tuples(v) for v in x)


@dataclass(frozen=True)
class KinematicChain:
    """The FR3 chain and both bases as nested tuples (hashable: a static module attribute).

    Attributes:
        body_pos, body_rot, joint_axis, joint_anchor, q_ref: one arm's chain (`ArmModel`).
        base_pos (2, 3), base_rot (2, 3, 3): the arms' bases in the world.
        capsule_a, capsule_b (12, 3): capsule endpoints in their frames; capsule_frame (12,).
    """

    body_pos: tuple
    body_rot: tuple
    joint_axis: tuple
    joint_anchor: tuple
    q_ref: tuple
    base_pos: tuple
    base_rot: tuple
    capsule_a: tuple
    capsule_b: tuple
    capsule_frame: tuple[int, ...]

    @classmethod
    def from_robot(cls, robot: DualArm) -> KinematicChain:
        a = robot.arms
        for name in (*_CHAIN_FIELDS, "capsule_a", "capsule_b"):
            v = np.asarray(getattr(a, name), np.float64)
            if not np.allclose(v[0], v[1], atol=1e-9):
                raise ValueError(f"kinematic features need identical arms; {name} differs")
        return cls(**{f: _tuples(np.asarray(getattr(a, f))[0]) for f in _CHAIN_FIELDS},
                   base_pos=_tuples(a.base_pos), base_rot=_tuples(a.base_rot),
                   capsule_a=_tuples(np.asarray(a.capsule_a)[0]),
                   capsule_b=_tuples(np.asarray(a.capsule_b)[0]),
                   capsule_frame=tuple(int(f) for f in a.capsule_frame))  # fmt: skip

    @classmethod
    def from_dict(cls, d: dict) -> KinematicChain:
        missing = sorted((set(_FIELDS) | {"capsule_frame"}) - set(d))
        if missing:
            raise ValueError(f"kinematic chain lacks {missing}")
        return cls(**{f: _tuples(d[f]) for f in _FIELDS},
                   capsule_frame=tuple(int(v) for v in d["capsule_frame"]))  # fmt: skip

    def to_dict(self) -> dict:
        return {f: np.asarray(getattr(self, f)).tolist() for f in _FIELDS} | {
            "capsule_frame": list(self.capsule_frame)
        }

    def arrays(self, dtype) -> dict[str, np.ndarray]:
        return {f: np.asarray(getattr(self, f), dtype) for f in _FIELDS}


def _chain(k: KinematicChain, dtype, base: int | None) -> SimpleNamespace:
    """The fields `arm_fk` reads, for one arm with base `base` (0 left, 1 right) or the
    identity (None: the arm's base frame)."""
    arr = k.arrays(dtype)
    pos = np.zeros(3, dtype) if base is None else arr["base_pos"][base]
    rot = np.eye(3, dtype=dtype) if base is None else arr["base_rot"][base]
    return SimpleNamespace(base_pos=jnp.asarray(pos), base_rot=jnp.asarray(rot),
                           **{f: jnp.asarray(arr[f]) for f in _CHAIN_FIELDS})  # fmt: skip


def env_point_features(k: KinematicChain, q: jax.Array, point: jax.Array) -> jax.Array:
    """q (..., 7) [rad], point (..., 3) in the arm's base frame -> (..., 27): the point in
    each link frame (frame-major, xyz)."""
    chain = _chain(k, q.dtype, None)

    def frames(qa):
        f = arm_fk(chain, qa)  # type: ignore[arg-type]
        return f.pos, f.rot

    pos, rot = jnp.vectorize(frames, signature="(7)->(9,3),(9,3,3)")(q)
    local = jnp.einsum("...iba,...ib->...ia", rot, point[..., None, :] - pos)
    return local.reshape(*local.shape[:-2], 3 * C.N_FRAMES)


def keypoints(k: KinematicChain, q_arm: jax.Array, arm: int) -> jax.Array:
    """(7,) joints of arm `arm` -> (24, 3) world capsule endpoints (a of all, then b)."""
    f = arm_fk(_chain(k, q_arm.dtype, arm), q_arm)  # type: ignore[arg-type]
    idx = np.asarray(k.capsule_frame)
    pos, rot = f.pos[idx], f.rot[idx]
    a = pos + jnp.einsum("kab,kb->ka", rot, jnp.asarray(k.capsule_a, q_arm.dtype))
    b = pos + jnp.einsum("kab,kb->ka", rot, jnp.asarray(k.capsule_b, q_arm.dtype))
    return jnp.concatenate([a, b])


def self_features(k: KinematicChain, q: jax.Array) -> jax.Array:
    """q (..., 14) [rad] -> (..., 576): smoothed distances between every left keypoint (rows)
    and every right keypoint (columns), row-major [m]."""

    def one(qq):
        left, right = keypoints(k, qq[:7], 0), keypoints(k, qq[7:], 1)
        diff = left[:, None, :] - right[None, :, :]
        return jnp.sqrt(jnp.sum(diff * diff, -1) + KEYPOINT_EPS**2).reshape(-1)

    return jnp.vectorize(one, signature="(14)->(n)")(q)
