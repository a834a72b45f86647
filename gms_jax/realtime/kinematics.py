"""Forward kinematics, TCP Jacobians and IK of the dual arm in numpy (the real-time path).

The same chain as `gms_jax.robot.kinematics` (frame = parent * offset, then the hinge turns the
frame about its anchor by q - q_ref), rewritten for latency: both arms are one (2, ...) batch,
and each joint is one 4 x 4 product. Frame i is kept at its hinge anchor, turned so that the
hinge axis is its z axis ("joint frame" S_i = T_i Tr(anchor_i) U_i, with U_i e_z = axis_i):

    S_i = S_{i-1} C_i Rz(q_i - q_ref_i),   C_i = U_{i-1}^T Tr(-anchor_{i-1}) B_i Tr(anchor_i) U_i,

so a joint's world axis is column 2 of S_i, its anchor S_i's origin, Rz needs only a sine and a
cosine, and everything fixed to frame i (capsules, the TCP) is stored in joint-frame
coordinates. Frame 0 is link0 and frame 8 the hand (no joint: U = I, no anchor).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from gms_jax.realtime.linalg import solve

N_ARM = 7
N_FRAMES = 9
HAND = 8


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (3), broadcast: four gathers of the cyclic components and
    three products (np.cross's axis bookkeeping costs ~3x more on the small arrays of a
    step)."""
    return a[..., _NEXT] * b[..., _PREV] - a[..., _PREV] * b[..., _NEXT]


_NEXT, _PREV = np.array([1, 2, 0]), np.array([2, 0, 1])
# (a b^T).reshape(9) @ _LEVI_CIVITA = a x b: one product for the TCP Jacobian's 7 columns
_LEVI_CIVITA = np.zeros((9, 3))
for _i in range(3):
    _LEVI_CIVITA[3 * _NEXT[_i] + _PREV[_i], _i], _LEVI_CIVITA[3 * _PREV[_i] + _NEXT[_i], _i] = 1, -1


def _homogeneous(rot: np.ndarray, pos: np.ndarray) -> np.ndarray:
    T = np.zeros((*rot.shape[:-2], 4, 4))
    T[..., :3, :3] = rot
    T[..., :3, 3] = pos
    T[..., 3, 3] = 1.0
    return T


def _translation(p: np.ndarray) -> np.ndarray:
    return _homogeneous(np.broadcast_to(np.eye(3), (*p.shape[:-1], 3, 3)), p)


def _z_to(axis: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) whose z column is the unit `axis` (..., 3)."""
    z = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    helper = np.where(np.abs(z[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    return np.stack([x, np.cross(z, x), z], axis=-1)


@dataclass(frozen=True)
class ArmChain:
    """Precomputed chain of both arms (leading axis 2 = left, right), from a bundle's robot.

    Attributes:
        base: (2, 4, 4) world <- link0 (= S_0).
        links: (2, 8, 4, 4) C_1..C_7 and C_8 = U_7^T Tr(-anchor_7) B_hand.
        q_ref: (2, 7) joint angle of zero rotation [rad].
        frame_in_joint: (2, 9, 4, 4) joint frame i <- frame i, U_i^T Tr(-anchor_i) (identity
            for link0 and the hand): frame i's pose is S_i @ frame_in_joint[i].
        tcp: (2, 4, 4) hand <- TCP.
        q_min, q_max: (14,) joint limits [rad].
    """

    base: np.ndarray
    links: np.ndarray
    q_ref: np.ndarray
    frame_in_joint: np.ndarray
    tcp: np.ndarray
    q_min: np.ndarray
    q_max: np.ndarray
    # What `frames` fills in: [base, base C_1, C_2 .. C_8] (2, 9, 4, 4) (S_0 folded into the
    # first factor), and columns 0, 1 of C_i and of C_i Rz(pi / 2) (2, 7, 4, 2), so that
    # C_i Rz(t)[:, :2] = cols cos t + cols_turned sin t.
    _template: np.ndarray = dataclasses.field(init=False, repr=False, compare=False)
    _cols: np.ndarray = dataclasses.field(init=False, repr=False, compare=False)
    _cols_turned: np.ndarray = dataclasses.field(init=False, repr=False, compare=False)
    _q_ref: np.ndarray = dataclasses.field(init=False, repr=False, compare=False)

    def __post_init__(self):
        first = self.base[:, None] @ self.links[:, :1]
        template = np.concatenate([self.base[:, None], first, self.links[:, 1:]], axis=1)
        cols = template[:, 1 : N_ARM + 1, :, :2]
        turned = np.stack([cols[..., 1], -cols[..., 0]], axis=-1)
        for name, value in (
            ("_template", template),
            ("_cols", np.ascontiguousarray(cols)),
            ("_cols_turned", turned),
            ("_q_ref", self.q_ref.reshape(-1)),
        ):
            object.__setattr__(self, name, value)

    @classmethod
    def from_arrays(cls, r: dict[str, np.ndarray]) -> ArmChain:
        """From the robot arrays of a bundle (names as `gms_jax.robot.ArmModel`, leading 2)."""
        anchor = r["joint_anchor"]  # (2, 7, 3)
        body = _homogeneous(r["body_rot"], r["body_pos"])  # (2, 8, 4, 4)
        zeros = np.zeros((2, 1, 3))
        eye = np.broadcast_to(np.eye(3), (2, 1, 3, 3))
        U = _homogeneous(np.concatenate([eye, _z_to(r["joint_axis"]), eye], 1), np.zeros((2, 9, 3)))
        Ut = U.transpose(0, 1, 3, 2)
        A = _translation(np.concatenate([zeros, anchor, zeros], 1))  # (2, 9, 4, 4)
        A_inv = _translation(-np.concatenate([zeros, anchor, zeros], 1))
        links = Ut[:, :-1] @ A_inv[:, :-1] @ body @ A[:, 1:] @ U[:, 1:]
        return cls(
            base=_homogeneous(r["base_rot"], r["base_pos"]), links=links, q_ref=r["q_ref"],
            frame_in_joint=Ut @ A_inv, tcp=_homogeneous(r["tcp_rot"], r["tcp_pos"]),
            q_min=r["q_min"].reshape(-1), q_max=r["q_max"].reshape(-1),
        )  # fmt: skip

    def frames(self, q: np.ndarray) -> np.ndarray:
        """Joint frames S (2, 9, 4, 4) world <- joint frame i at q (14,) [rad].

        The chain S_i = S_0 M_1 ... M_i (M_i = C_i Rz(q_i), M_8 = C_8) as a prefix product
        of [S_0 M_1, M_2, .., M_8] in 3 batched steps (Hillis-Steele: P_i <- P_{i-d} P_i for
        d = 1, 2, 4), not 7 sequential ones."""
        theta = q - self._q_ref
        c = np.cos(theta).reshape(2, N_ARM, 1, 1)
        s = np.sin(theta).reshape(2, N_ARM, 1, 1)
        P = self._template.copy()
        # C_i Rz(theta): only columns 0 and 1 change.
        P[:, 1 : N_ARM + 1, :, :2] = self._cols * c + self._cols_turned * s
        R = P[:, 1:]
        for d in (1, 2, 4):
            R[:, d:] = R[:, :-d] @ R[:, d:]
        return P

    def tcp_pose(self, S: np.ndarray) -> np.ndarray:
        """(2, 4, 4) world <- TCP."""
        return S[:, HAND] @ self.tcp

    def tcp_jacobian(self, S: np.ndarray, tcp: np.ndarray) -> np.ndarray:
        """Geometric TCP Jacobians (2, 6, 7): rows [linear; angular], as `arm_jacobian`
        (a transposed view of (2, 7, 6) rows [z_j x (p - a_j), z_j])."""
        hinge = S[:, 1 : N_ARM + 1, :3, 2:]  # (2, 7, 3, 2): axis z_j, anchor a_j
        z = hinge[..., 0]
        outer = z[..., :, None] * (tcp[:, None, :3, 3] - hinge[..., 1])[..., None, :]
        jac = np.empty((2, N_ARM, 6))
        jac[..., :3] = outer.reshape(2, N_ARM, 9) @ _LEVI_CIVITA
        jac[..., 3:] = z
        return jac.transpose(0, 2, 1)

    def vicinity_segments(self, S: np.ndarray, tcp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Segments between adjacent joint centres (base, 7 anchors, TCP): a, b (2, 8, 3)."""
        centres = np.concatenate([S[:, : N_ARM + 1, :3, 3], tcp[:, None, :3, 3]], 1)
        return centres[:, :-1], centres[:, 1:]


def rotation_error(r_target: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Axis-angle vectors (2, 3) of r_target r^T, per arm (as `robot.spatial.rotation_error`:
    the skew part's axis, or past pi/2 the symmetric part's). The per-arm scalars are Python
    floats (`math`): half the time of numpy calls on length-2 arrays, the same numbers."""
    e = r_target @ r.transpose(0, 2, 1)
    out = np.empty((2, 3))
    for a, (x, y, z, trace) in enumerate((e.reshape(2, 9) @ _VEE_TRACE).tolist()):
        # [x, y, z] = vee(E - E^T) / 2 = sin(angle) axis, trace = 1 + 2 cos(angle)
        s = math.sqrt(x * x + y * y + z * z)
        c = min(max(0.5 * (trace - 1.0), -1.0), 1.0)
        angle = math.atan2(s, c)
        if c < 0:  # past pi/2: the axis from the symmetric part
            outer = 0.5 * (e[a] + e[a].T) - c * np.eye(3)
            i = int(np.argmax(np.diag(outer)))
            col = outer[:, i] / math.sqrt(max(outer[i, i] * (1.0 - c), _TINY))
            out[a] = angle * (-col if col[0] * x + col[1] * y + col[2] * z < 0 else col)
        else:  # angle / s -> 1 as s -> 0 (for s = 0 the vector is 0 either way)
            f = angle / max(s, _TINY)
            out[a] = (x * f, y * f, z * f)
    return out


# e.reshape(9) @ _VEE_TRACE = [(e21 - e12) / 2, (e02 - e20) / 2, (e10 - e01) / 2, trace e]
_VEE_TRACE = np.zeros((9, 4))
for _col, (_plus, _minus) in enumerate(((7, 5), (2, 6), (3, 1))):
    _VEE_TRACE[_plus, _col], _VEE_TRACE[_minus, _col] = 0.5, -0.5
_VEE_TRACE[[0, 4, 8], 3] = 1.0
_TINY = np.finfo(float).tiny


def damped_pinv_apply(jac: np.ndarray, damping: float, v: np.ndarray) -> np.ndarray:
    """J^T (J J^T + damping^2 I)^-1 v for stacked (2, 6, 7) J and (2, 6) v -> (2, 7)."""
    gram = jac @ jac.transpose(0, 2, 1)
    gram.reshape(2, 36)[:, ::7] += damping**2  # the diagonals
    return (solve(gram, v[..., None]).transpose(0, 2, 1) @ jac)[:, 0]


def pose_error(chain: ArmChain, S, target_pos, target_rot):
    """TCP pose, Jacobian and the error [p* - p; rot error] (2, 6) at anchor frames S."""
    tcp = chain.tcp_pose(S)
    jac = chain.tcp_jacobian(S, tcp)
    err = np.empty((2, 6))
    err[:, :3] = target_pos - tcp[:, :3, 3]
    err[:, 3:] = rotation_error(target_rot, tcp[:, :3, :3])
    return tcp, jac, err


def ik_dls(chain: ArmChain, q_init, target_pos, target_rot, *, iters, damping, step_clip,
           rot_weight) -> np.ndarray:  # fmt: skip
    """Damped-least-squares IK of both TCPs, as `gms_jax.robot.ik.ik_dls`; returns q (14,)."""
    lo, hi = chain.q_min, chain.q_max
    q = np.minimum(np.maximum(q_init, lo), hi)
    weighted = rot_weight != 1.0
    w = np.array([1.0, 1.0, 1.0, rot_weight, rot_weight, rot_weight])
    for _ in range(iters):
        _, jac, err = pose_error(chain, chain.frames(q), target_pos, target_rot)
        if weighted:
            jac, err = w[:, None] * jac, w * err
        dq = damped_pinv_apply(jac, damping, err)
        for a, largest in enumerate(np.abs(dq).max(axis=1).tolist()):  # |dq|_inf <= step_clip
            if largest > step_clip:
                dq[a] *= step_clip / largest
        q = np.minimum(np.maximum(q + dq.reshape(-1), lo), hi)
    return q
