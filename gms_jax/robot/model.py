"""The `DualArm` pytree: everything the kinematics and distances need, read from the MJCF.

Numbers (offsets, limits, capsules) are pytree leaves stacked with a leading arm axis of 2
(left, right), so per-arm code is written for one arm and `vmap`ped over the pair. Index
bookkeeping (which frame a capsule hangs on, MuJoCo addresses) is static.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from gms_jax import constants as C
from gms_jax.provenance import geometry_digest


@struct.dataclass
class ArmModel:
    """One arm (or, stacked, both arms with a leading axis of 2). Frames as in `constants`.

    Attributes:
        base_pos: (3,) position of link0 in the world [m].
        base_rot: (3, 3) rotation world <- link0.
        body_pos: (8, 3) offset of frames 1..8 (link1..link7, hand) in their parent [m].
        body_rot: (8, 3, 3) rotation parent <- frame at zero joint angle.
        joint_axis: (7, 3) hinge axis of joint i in frame i (unit).
        joint_anchor: (7, 3) hinge anchor of joint i in frame i [m].
        q_ref: (7,) joint angle at which `body_rot` holds (MuJoCo qpos0) [rad].
        q_min, q_max: (7,) joint limits [rad]; qd_max: (7,) velocity limits [rad/s].
        tcp_pos: (3,) TCP in the hand frame [m]; tcp_rot: (3, 3) hand <- TCP.
        capsule_a, capsule_b: (12, 3) capsule segment endpoints in their frame [m].
        capsule_radius: (12,) [m].
        capsule_frame: static, frame index (0..8) of each capsule.
    """

    base_pos: jax.Array
    base_rot: jax.Array
    body_pos: jax.Array
    body_rot: jax.Array
    joint_axis: jax.Array
    joint_anchor: jax.Array
    q_ref: jax.Array
    q_min: jax.Array
    q_max: jax.Array
    qd_max: jax.Array
    tcp_pos: jax.Array
    tcp_rot: jax.Array
    capsule_a: jax.Array
    capsule_b: jax.Array
    capsule_radius: jax.Array
    capsule_frame: tuple[int, ...] = struct.field(pytree_node=False)


@struct.dataclass
class DualArm:
    """Both arms. `arms` leaves carry a leading axis of 2 (left, right).

    Attributes:
        arms: stacked `ArmModel`.
        qpos_adr: static, MuJoCo qpos address of the 14 arm joints (left 7, right 7).
        dof_adr: static, MuJoCo dof address of the 14 arm joints.
    """

    arms: ArmModel
    qpos_adr: tuple[int, ...] = struct.field(pytree_node=False)
    dof_adr: tuple[int, ...] = struct.field(pytree_node=False)

    @property
    def q_min(self) -> jax.Array:
        """(14,) lower joint limits [rad]."""
        return self.arms.q_min.reshape(-1)

    @property
    def q_max(self) -> jax.Array:
        """(14,) upper joint limits [rad]."""
        return self.arms.q_max.reshape(-1)

    @property
    def qd_max(self) -> jax.Array:
        """(14,) joint velocity limits [rad/s]."""
        return self.arms.qd_max.reshape(-1)

    @property
    def dtype(self) -> jnp.dtype:
        return self.arms.base_pos.dtype

    def astype(self, dtype) -> DualArm:
        """The same robot with every floating leaf cast to `dtype`."""
        return jax.tree.map(lambda x: jnp.asarray(x, dtype), self)


def load_dual_arm_spec(
    path: str | Path = C.DUAL_FR3_XML, right_base: np.ndarray | None = None
) -> mujoco.MjSpec:
    """The dual-arm MJCF as an editable spec, optionally with another right-arm base.

    Args:
        path: the dual-arm MJCF.
        right_base: (4, 4) homogeneous transform left-base <- right-base; its rotation is
            orthonormalised (polar decomposition). None keeps the MJCF's (the paper's).
    """
    spec = mujoco.MjSpec.from_file(str(path))
    if right_base is not None:
        T = np.asarray(right_base, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"right_base must be a finite (4, 4) transform, got shape {T.shape}")
        u, s, vt = np.linalg.svd(T[:3, :3])
        if np.linalg.det(u @ vt) < 0 or np.max(np.abs(s - 1.0)) > 1e-3:
            raise ValueError("right_base rotation is not close to a proper rotation matrix")
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, (u @ vt).reshape(-1))
        frame = spec.frame("right_base")
        frame.pos = T[:3, 3]
        frame.quat = quat
    return spec


def load_mj_model(
    path: str | Path = C.DUAL_FR3_XML, right_base: np.ndarray | None = None
) -> mujoco.MjModel:
    """Compiled C MuJoCo model of the dual arm (see `load_dual_arm_spec`)."""
    return load_dual_arm_spec(path, right_base).compile()


def _quat_to_mat(quat: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=np.float64))
    return mat.reshape(3, 3)


def _arm_from_mj(
    m: mujoco.MjModel, d: mujoco.MjData, arm: str
) -> tuple[dict, list[int], list[int]]:
    name = lambda n: C.prefixed(arm, n)  # noqa: E731
    body_ids = [m.body(name(b)).id for b in C.LINK_BODIES]
    for parent, child in itertools.pairwise(body_ids):
        if m.body_parentid[child] != parent:
            raise ValueError(f"{m.body(child).name}: parent must be {m.body(parent).name}")
    base = body_ids[0]
    if m.body_jntnum[base] != 0:
        raise ValueError(f"{m.body(base).name} must be welded to the world (no joint)")
    f = {
        "base_pos": d.xpos[base].copy(),
        "base_rot": d.xmat[base].reshape(3, 3).copy(),
        "body_pos": np.stack([m.body_pos[b] for b in body_ids[1:]]),
        "body_rot": np.stack([_quat_to_mat(m.body_quat[b]) for b in body_ids[1:]]),
    }
    qpos_adr, dof_adr, axes, anchors, q_ref, q_lim = [], [], [], [], [], []
    for joint, body in zip(C.JOINTS, body_ids[1:], strict=False):
        j = m.joint(name(joint)).id
        if m.jnt_bodyid[j] != body or m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
            raise ValueError(f"{name(joint)} must be the hinge of {m.body(body).name}")
        qpos_adr.append(int(m.jnt_qposadr[j]))
        dof_adr.append(int(m.jnt_dofadr[j]))
        axes.append(m.jnt_axis[j])
        anchors.append(m.jnt_pos[j])
        q_ref.append(m.qpos0[m.jnt_qposadr[j]])
        q_lim.append(m.jnt_range[j])
    if m.body_jntnum[body_ids[-1]] != 0:
        raise ValueError(f"{m.body(body_ids[-1]).name} must be fixed to link7")
    limits = np.array(q_lim)
    f |= {
        "joint_axis": np.array(axes),
        "joint_anchor": np.array(anchors),
        "q_ref": np.array(q_ref),
        "q_min": limits[:, 0],
        "q_max": limits[:, 1],
        "qd_max": np.array(m.numeric(name(C.QD_MAX_NUMERIC)).data),
    }
    site = m.site(name(C.TCP_SITE)).id
    if m.site_bodyid[site] != body_ids[-1]:
        raise ValueError(f"{name(C.TCP_SITE)} must be a site of the hand")
    f |= {"tcp_pos": m.site_pos[site].copy(), "tcp_rot": _quat_to_mat(m.site_quat[site])}
    frames, cap_a, cap_b, cap_r = [], [], [], []
    for cap in C.CAPSULES:
        g = m.geom(name(C.capsule_geom(cap))).id
        if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_CAPSULE:
            raise ValueError(f"{m.geom(g).name} must be a capsule")
        if m.geom_bodyid[g] not in body_ids:
            raise ValueError(f"{m.geom(g).name} must hang on one of {C.LINK_BODIES}")
        axis = _quat_to_mat(m.geom_quat[g])[:, 2] * m.geom_size[g][1]
        frames.append(body_ids.index(int(m.geom_bodyid[g])))
        cap_a.append(m.geom_pos[g] - axis)
        cap_b.append(m.geom_pos[g] + axis)
        cap_r.append(m.geom_size[g][0])
    f |= {
        "capsule_a": np.array(cap_a),
        "capsule_b": np.array(cap_b),
        "capsule_radius": np.array(cap_r),
    }
    f["capsule_frame"] = tuple(frames)
    return f, qpos_adr, dof_adr


def dual_arm_from_mj(m: mujoco.MjModel, dtype=None) -> DualArm:
    """Builds the `DualArm` from a compiled MuJoCo model (named as in `constants`).

    Args:
        m: compiled dual-arm model.
        dtype: float dtype of the leaves; default float64 if jax x64 is enabled, else float32.
    """
    dtype = dtype or jnp.asarray(0.0).dtype
    arrays, frames, qpos_adr, dof_adr = robot_arrays(m)
    return DualArm(
        arms=ArmModel(**{k: jnp.asarray(v, dtype) for k, v in arrays.items()},
                      capsule_frame=frames),
        qpos_adr=qpos_adr,
        dof_adr=dof_adr,
    )  # fmt: skip


def robot_arrays(m: mujoco.MjModel):
    """The `ArmModel` leaves of a compiled model as float64 numpy arrays (leading axis 2), the
    capsule frames and the qpos / dof addresses: the robot without JAX (used by the export)."""
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)  # link0 poses: welded, so any qpos gives the bases
    per_arm = [_arm_from_mj(m, d, arm) for arm in C.ARMS]
    if per_arm[0][0]["capsule_frame"] != per_arm[1][0]["capsule_frame"]:
        raise ValueError("left and right arms must have the same capsule layout")
    frames = per_arm[0][0]["capsule_frame"]
    arrays = {
        k: np.stack([f[k] for f, _, _ in per_arm]).astype(np.float64)
        for k in per_arm[0][0]
        if k != "capsule_frame"
    }
    return (
        arrays,
        frames,
        tuple(per_arm[0][1] + per_arm[1][1]),
        tuple(per_arm[0][2] + per_arm[1][2]),
    )


def load_dual_arm(
    path: str | Path = C.DUAL_FR3_XML, right_base: np.ndarray | None = None, dtype=None
) -> DualArm:
    """The `DualArm` of an MJCF file (default: the project's dual FR3)."""
    return dual_arm_from_mj(load_mj_model(path, right_base), dtype)


def geometry_hash(robot: DualArm) -> str:
    """SHA-256 over bases, chain offsets, TCP and capsules (`constants.GEOMETRY_FIELDS`):
    identifies the geometry that distance labels and networks were made for. Hashed as
    float32, so a float32 and a float64 copy of the same robot share the hash."""
    a = robot.arms
    return geometry_digest([getattr(a, f) for f in C.GEOMETRY_FIELDS], a.capsule_frame)
