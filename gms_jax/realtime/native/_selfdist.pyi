"""Typed stub of the C kernel `selfdist.c` (the arm-arm rows of a pairwise self network: the
self part of gms_jax.realtime.Controller._distances in C)."""

import numpy as np
from numpy.typing import NDArray

def self_rows(
    cap_a: NDArray[np.float64],
    cap_b: NDArray[np.float64],
    S: NDArray[np.float64],
    moved_by: NDArray[np.float64],
    cap_radius: NDArray[np.float64],
    self_margin: float,
    self_gate: float,
    k: int,
    pair_keypoints: NDArray[np.int64],
    W0: NDArray[np.float32],
    pair_bias: NDArray[np.float32],
    hidden_W: tuple[NDArray[np.float32], ...],
    hidden_b: tuple[NDArray[np.float32], ...],
    w_out: NDArray[np.float32],
    b_out: float,
    d_out: NDArray[np.float64],
    grad_out: NDArray[np.float64],
    /,
) -> int:
    """The k arm-arm rows of a pairwise silu self network in float32: writes their distances
    into d_out (k,) ascending (+inf at or above self_gate and where fewer than k pairs were
    evaluated) and their joint gradients into grad_out (k, 14); returns the number of capsule
    pairs evaluated (`Controller._self_evaluated`; all 144 for self_margin = +inf). cap_a, cap_b
    (2, 12, 3) world capsule endpoints, S (2, 9, 4, 4) the joint frames (joint j's world axis
    and anchor: frame j + 1's z column and origin), moved_by (7, 24), cap_radius (2, 12);
    self_gate +inf: none; W0 (4, H), pair_bias (144, H) (first bias + pair embedding),
    hidden_W (H, H) and hidden_b (H,) per middle layer, w_out (H,). Raises ValueError on a
    wrong dtype, size or value."""

def self_pairs(
    cap_a: NDArray[np.float64],
    cap_b: NDArray[np.float64],
    cap_radius: NDArray[np.float64],
    self_margin: float,
    self_gate: float,
    k: int,
    pairs_out: NDArray[np.int64],
    /,
) -> int:
    """The candidate pairs of `self_rows` (`Controller._self_pairs`: those whose exact
    distance leaves them in reach of a row) into pairs_out (144,)[:m], in the order it
    evaluates them (by exact distance, then flat index); returns m."""
