import numpy as np

def inputs(q: np.ndarray, q_lo: np.ndarray, q_hi: np.ndarray, S: np.ndarray,
           frame_in_joint: np.ndarray, world: np.ndarray, n_left: int, W0: np.ndarray,
           b0: np.ndarray, pre_out: np.ndarray) -> None: ...  # fmt: skip
def dense(x: np.ndarray, W: np.ndarray, out: np.ndarray, next: np.ndarray = ..., /) -> None: ...
def dense_t(g: np.ndarray, W: np.ndarray, out: np.ndarray) -> None: ...
def silu(pre: np.ndarray, bias: np.ndarray, s_out: np.ndarray, h_out: np.ndarray) -> None: ...
def silu_grad(g: np.ndarray, pre: np.ndarray, s: np.ndarray, rows: np.ndarray,
              out: np.ndarray) -> None: ...  # fmt: skip
def select(out: np.ndarray, first: np.ndarray, second: np.ndarray, n_left: int,
           links: np.ndarray, k: int, d_out: np.ndarray, rows_out: np.ndarray,
           head_out: np.ndarray) -> tuple[int, int]: ...  # fmt: skip
def grad(q: np.ndarray, q_lo: np.ndarray, q_hi: np.ndarray, S: np.ndarray,
         frame_in_joint: np.ndarray, world: np.ndarray, slots: np.ndarray, k: int,
         g: np.ndarray, out: np.ndarray) -> None: ...  # fmt: skip
