"""Typed stub of the C kernel `step.c` (the control step in one call, two around the env
rows where the plan has no env network: gms_jax.realtime.Controller._fast_step)."""

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
F32 = NDArray[np.float32]

class Plan:
    """The controller's fixed arrays and parameters, and the step's buffers, held for the plan's
    life:

    chain (template (2, 9, 4, 4), cols, cols_turned (2, 7, 4, 2), q_ref, tcp (2, 4, 4), q_min,
    q_max (14,)); ik (iters, damping, step_clip, rot_weight); filter (cap_frame (12,), cap_a,
    cap_b (2, 12, 3) in their joint frames, cap_r (24,), r_cap, margin, link_first,
    link_second (18,), env_gate (+inf: none), candidates (0: every point)); self_ (moved_by
    (7, 24), pair_keypoints (144, 4), W0 (4, H), pair_bias (144, H), hidden_W, hidden_b
    (tuples), w_out (H,), b_out, self_margin, self_gate (+inf: none), self_rows); task
    (pinv_damping, task_gain); problem (q_min, q_max, dq_min, dq_max, task_clip (14,), alpha,
    beta, thresholds, activations (R,), d_floor, kind (0 log, 1 paper, 2 cbf), cbf_k); qp (h
    (14,), max_iter, tol, penalty); env_rows; env (envnet.c's `rows` env tuple, run inside
    the step; None: the caller's, between `step` and `finish`). Raises ValueError on a wrong
    dtype, size or value."""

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
        env: tuple | None,
        buffers: tuple,
        /,
    ) -> None:
        """self_ ends with the self network's float32 weights in one buffer (fetched into the
        caches while the filter runs). buffers: the step's, written in place by every step:
        S (2, 9, 4, 4), links (18,) uint8, grad (R, 14), y (R,) (the QP's warm start, updated
        in place), q_next, q_de, x (14,), d (R,), A (R, 14), b (R,), on (R,) bool, no_rows
        (R,) (read: the rows' values without a network row), stats (12,) float64: the
        cloud's points, the points kept, the env network's points per arm, the QP's status,
        iterations, KKT residual and largest violation, and the seconds of the IK, the filter,
        the rows (the env rows' too) and the QP (step.c's STAT_*), and out, the float64 buffer
        that x, q_next, q_de, d, b, A, on and stats are views of (a finished step's snapshot
        copies it)."""
    def reserve(self, kept: I64, d_caps: F64, left: I64, right: I64, /) -> None:
        """Binds the per-point buffers (C,), (C, 24), (C,), (C,) for clouds of up to C points."""
    def step(
        self,
        q: F64,
        q_init: F64,
        points: F64,
        targets: F64 | tuple[F64, F64],
        /,
    ) -> tuple[F64, bytearray] | int:
        """(dq, snapshot) where the whole step ran: dq a new array (14,), the snapshot a copy
        of `out` (the outcome, with stats); else the stage: 1 up to the env rows where the
        plan has no env network (then `finish`), 2 an input failed its check, 3 more points
        than the buffers hold (stats[0]: how many), 4 an input is no C-contiguous float64
        array, 5 the whole step but the task term or a row's gradient is not finite (a
        hold)."""
    def finish(self) -> tuple[F64, bytearray] | int:
        """The rest of the step after stage 1, the env rows in d and grad: as `step`."""

def simd() -> str:
    """'avx512', 'avx2' or 'portable': the SIMD loops the kernels take on this CPU (capped by
    the environment variable GMS_NATIVE_ISA)."""
