"""Typed stub of the C kernel `step.c` (the control step but the env rows in two calls:
gms_jax.realtime.Controller._step_fast)."""

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
F32 = NDArray[np.float32]

class Plan:
    """The controller's fixed arrays and parameters, held for the plan's life:

    chain (template (2, 9, 4, 4), cols, cols_turned (2, 7, 4, 2), q_ref, tcp (2, 4, 4), q_min,
    q_max (14,)); ik (iters, damping, step_clip, rot_weight); filter (cap_frame (12,), cap_a,
    cap_b (2, 12, 3) in their joint frames, cap_r (24,), r_cap, margin, link_first,
    link_second (18,), env_gate (+inf: none), candidates (0: every point)); self_ (moved_by
    (7, 24), pair_keypoints (144, 4), W0 (4, H), pair_bias (144, H), hidden_W, hidden_b
    (tuples), w_out (H,), b_out, self_margin, self_gate (+inf: none), self_rows); task
    (pinv_damping, task_gain); problem (q_min, q_max, dq_min, dq_max, task_clip (14,), alpha,
    beta, thresholds, activations (R,), d_floor, kind (0 log, 1 paper, 2 cbf), cbf_k); qp (h
    (14,), max_iter, tol, penalty); env_rows. Raises ValueError on a wrong dtype, size or
    value."""

    def __init__(
        self,
        chain: tuple[F64, F64, F64, F64, F64, F64, F64],
        ik: tuple[int, float, float, float],
        filter: tuple,
        self_: tuple,
        task: tuple[float, float],
        problem: tuple,
        qp: tuple[F64, int, float, float],
        env_rows: int,
        /,
    ) -> None: ...
    def head(
        self,
        q_init: F64,
        q: F64,
        points: F64,
        target_pos: F64,
        target_rot: F64,
        q_de_out: F64,
        S_out: F64,
        kept_out: I64,
        d_caps_out: F64,
        links_out: NDArray[np.uint8],
        left_out: I64,
        right_out: I64,
        times_out: F64,
        /,
    ) -> tuple[int, int, int]:
        """The IK, the joint frames, the point filter and the env candidates: (K, n_left,
        n_right); times_out (3,): the IK's, the filter's and the candidates' seconds."""
    def tail(
        self,
        q: F64,
        q_de: F64,
        S: F64,
        target_pos: F64,
        target_rot: F64,
        d: F64,
        grad: F64,
        y_init: F64,
        A_out: F64,
        b_out: F64,
        on_out: NDArray[np.bool_] | NDArray[np.uint8],
        x_out: F64,
        y_out: F64,
        times_out: F64,
        /,
    ) -> tuple[int, int, float, float, bool]:
        """The arm-arm rows into d[2 env_rows:], grad[2 env_rows:], the task term, the QP's
        rows and box, and the QP: (status, iterations, kkt_residual, max_violation, finite);
        times_out (2,): the arm-arm rows' and the QP's seconds."""
