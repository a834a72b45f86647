"""The kinematic input features of the distance networks in numpy, and their chain rule to q.

As `gms_jax.distance.kinematic` (`features="kinematic"`), from the joint frames S (2, 9, 4, 4)
of `ArmChain.frames`:
- env: a point p in the 9 link frames, R_i^T (p - o_i) (27 numbers per point);
- self: the smoothed distances sqrt(|k_l - k_r|^2 + eps^2) between the 24 capsule endpoints
  of the left arm (rows) and of the right arm (columns), 576 numbers.
The gradients use the hinge geometry of S: joint j turns everything after it about its world
axis z_j through its anchor a_j, so d x / d q_j = z_j x (x - a_j) for a point x fixed to a
frame after joint j, and d (R_i^T (p - o_i)) / d q_j = -R_i^T (z_j x (p - a_j)).
"""

from __future__ import annotations

import numpy as np

from gms_jax.realtime.kinematics import N_ARM, N_FRAMES, cross

KEYPOINT_EPS = 1e-3  # [m], as gms_jax.distance.kinematic


class KinematicFeatures:
    """Features and gradients for one robot.

    Args:
        frame_in_joint: (2, 9, 4, 4) joint frame <- link frame (`ArmChain.frame_in_joint`).
        cap_frame: (12,) frame of each capsule.
    """

    def __init__(self, frame_in_joint: np.ndarray, cap_frame: np.ndarray):
        self.frame_in_joint = frame_in_joint
        frames = np.concatenate([cap_frame, cap_frame])  # keypoints: a of all, then b
        # Joint j moves keypoint l iff l's frame comes after it: (7, 24).
        self.moved_by = (frames[None, :] > np.arange(N_ARM)[:, None]).astype(np.float64)

    @staticmethod
    def _hinges(S: np.ndarray, arm) -> tuple[np.ndarray, np.ndarray]:
        """World axes z_j and anchors a_j (..., 7, 3) of the arms `arm`."""
        J = S[arm, 1 : N_ARM + 1]
        return J[..., :3, 2], J[..., :3, 3]

    # ---- env --------------------------------------------------------------------------------

    def links(self, S: np.ndarray) -> np.ndarray:
        """Link frames (2, 9, 4, 4) world <- link i."""
        return S @ self.frame_in_joint

    def env(self, L: np.ndarray, points: np.ndarray, counts) -> np.ndarray:
        """(P, 27): world points (P, 3), the first counts[0] of the left arm, the rest of the
        right, in that arm's link frames L: p R_i - o_i R_i for all i as one (3, 27) product."""
        rot, pos = L[:, :, :3, :3], L[:, :, :3, 3]
        M = rot.transpose(0, 2, 1, 3).reshape(2, 3, 3 * N_FRAMES)  # M[a, x, 3 i + y] = R_i[x, y]
        offset = np.einsum("aix,aixy->aiy", pos, rot).reshape(2, 3 * N_FRAMES)
        n = counts[0]
        return np.concatenate([points[:n] @ M[0] - offset[0], points[n:] @ M[1] - offset[1]])

    def env_grad(self, S: np.ndarray, L: np.ndarray, points: np.ndarray, owner: np.ndarray,
                 g: np.ndarray) -> np.ndarray:  # fmt: skip
        """(k, 7): gradients (k, 27) w.r.t. the link-frame coordinates of world points (k, 3)
        of arms owner (k,) -> w.r.t. that arm's joints."""
        world = np.einsum("kixy,kiy->kix", L[owner, :, :3, :3], g.reshape(-1, N_FRAMES, 3))
        after = np.cumsum(world[:, ::-1], axis=1)[:, ::-1]  # sum over frames i >= f
        G = after[:, 1 : N_ARM + 1]  # joint j moves frames j + 1 ..
        z, a = self._hinges(S, owner)
        return -np.einsum("kjx,kjx->kj", z, cross(points[:, None, :] - a, G))

    # ---- self -------------------------------------------------------------------------------

    def self_(self, cap_a: np.ndarray, cap_b: np.ndarray):
        """(576,) keypoint distances and what `self_grad` needs (with the squared distances
        (24, 24) last), from the world capsule endpoints (2, 12, 3)."""
        kph = np.ones((2, 2 * cap_a.shape[1], 4))  # keypoints, homogeneous (2, 24, 4)
        kph[:, : cap_a.shape[1], :3], kph[:, cap_a.shape[1] :, :3] = cap_a, cap_b
        kp = kph[..., :3]
        diff = kp[0][:, None, :] - kp[1][None, :, :]  # (24, 24, 3)
        sq = np.einsum("lrx,lrx->lr", diff, diff)  # (24, 24) [m^2]
        dist = np.sqrt(sq + KEYPOINT_EPS**2)
        return dist.reshape(-1), (kph, dist, sq)

    def self_grad(self, S: np.ndarray, cache, g: np.ndarray) -> np.ndarray:
        """(k, 14): gradients (k, 576) w.r.t. the keypoint distances -> w.r.t. q.

        With f_l the force on keypoint l (over the other arm's keypoints r, the sum of
        w_lr (k_l - k_r), w = g / distance), joint j's gradient is the sum over the keypoints
        it moves of f_l . (z_j x (k_l - a_j)) = <f_l [k_l, 1]^T, [[z_j]_x, -z_j x a_j]>: the
        3 x 4 outer products summed per joint by one (7, 24) product, then one contraction
        with each joint's 3 x 4 hinge matrix (no 24 x 7 keypoint Jacobians)."""
        kph, dist, _ = cache
        kp = kph[..., :3]
        w = g.reshape(-1, *dist.shape) / dist  # (k, 24 left, 24 right)
        # [sum_r w_lr k_r, sum_r w_lr] by one product per arm
        sums = np.stack([w @ kph[1], w.transpose(0, 2, 1) @ kph[0]])  # (2, k, 24, 4)
        force = sums[..., 3:] * kp[:, None] - sums[..., :3]  # (2, k, 24, 3)
        outer = force[..., :, None] * kph[:, None, :, None, :]  # (2, k, 24, 3, 4)
        per_joint = self.moved_by @ outer.reshape(*force.shape[:3], 12)  # (2, k, 7, 12)
        z, a = self._hinges(S, slice(None))  # (2, 7, 3)
        skew = (z @ _SKEW).reshape(2, N_ARM, 3, 3)  # [z]_x: [z]_x v = z x v
        hinge = np.concatenate([skew, -(skew @ a[..., None])], axis=-1)  # (2, 7, 3, 4)
        grad = (per_joint * hinge.reshape(2, 1, N_ARM, 12)).sum(-1)  # (2, k, 7)
        return grad.transpose(1, 0, 2).reshape(g.shape[0], 2 * N_ARM)


# z @ _SKEW = [z]_x flattened (row-major): [z]_x[x, y] = sum_i eps_{x i y} z_i
_SKEW = np.zeros((3, 9))
for _x, _i, _y in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _SKEW[_i, 3 * _x + _y], _SKEW[_i, 3 * _y + _x] = 1.0, -1.0
