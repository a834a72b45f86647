"""The C kernel of the joint frames, the IK and the task term (native/kin.c) against the numpy
reference (gms_jax.realtime.kinematics)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gms_jax.realtime import Controller, native
from gms_jax.realtime.kinematics import damped_pinv_apply, ik_dls, pose_error

pytestmark = pytest.mark.skipif(native.kin is None, reason="the kin kernel is not built")


def _chain_args(ch):
    return ch._template, ch._cols, ch._cols_turned, ch._q_ref


def _targets(rng, ch, q, spread):
    """TCP targets near the TCPs at q (positions +- spread [m], rotations up to ~pi)."""
    tcp = ch.tcp_pose(ch.frames(q))
    pos = tcp[:, :3, 3] + rng.normal(0, spread, (2, 3))
    turn = Rotation.from_rotvec(rng.normal(0, 1.2, (2, 3))).as_matrix()
    return np.ascontiguousarray(pos), np.ascontiguousarray(turn @ tcp[:, :3, :3])


@pytest.mark.parametrize("rot_weight", [1.0, 0.5])
def test_frames_ik_and_task_match_numpy(bundle, robot, rot_weight):
    """200 random configurations and targets (rotation errors up to ~pi, so both branches of
    the rotation error): frames, IK (5 iterations, clipped steps) and the task term equal the
    numpy code's to float rounding."""
    ch = Controller.from_bundle(bundle).chain
    rng = np.random.default_rng(3)
    lo, hi = np.asarray(robot.q_min), np.asarray(robot.q_max)
    S, q_out, dq = np.empty((2, 9, 4, 4)), np.empty(14), np.empty((2, 7))
    worst = np.zeros(3)
    for _ in range(200):
        q = rng.uniform(lo, hi)
        native.kin.frames(q, *_chain_args(ch), S)
        worst[0] = max(worst[0], np.abs(S - ch.frames(q)).max())
        tp, tr = _targets(rng, ch, q, 0.1)
        q_init = q + rng.normal(0, 0.05, 14)  # partly outside the limits: clipped first
        ref = ik_dls(ch, q_init, tp, tr, iters=5, damping=0.05, step_clip=0.2,
                     rot_weight=rot_weight)  # fmt: skip
        native.kin.ik(q_init, tp, tr, *_chain_args(ch), ch.tcp, ch.q_min, ch.q_max, 5, 0.05,
                      0.2, rot_weight, q_out)  # fmt: skip
        worst[1] = max(worst[1], np.abs(q_out - ref).max())
        _, jac, err = pose_error(ch, S, tp, tr)
        native.kin.task(S, ch.tcp, tp, tr, 0.01, 0.7, dq)
        worst[2] = max(worst[2], np.abs(dq - damped_pinv_apply(jac, 0.01, 0.7 * err)).max())
    assert worst[0] < 1e-14 and worst[1] < 1e-10 and worst[2] < 1e-10, worst


def test_bad_arguments_raise(bundle):
    ch = Controller.from_bundle(bundle).chain
    with pytest.raises(ValueError, match="q: expected 14 elements"):
        native.kin.frames(np.zeros(7), *_chain_args(ch), np.empty((2, 9, 4, 4)))
    with pytest.raises(ValueError, match="S_out: expected dtype"):
        native.kin.frames(np.zeros(14), *_chain_args(ch), np.empty((2, 9, 4, 4), np.float32))
