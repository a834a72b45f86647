import numpy as np

def frames(q: np.ndarray, template: np.ndarray, cols: np.ndarray, cols_turned: np.ndarray,
           q_ref: np.ndarray, S_out: np.ndarray) -> None: ...  # fmt: skip
def ik(q_init: np.ndarray, target_pos: np.ndarray, target_rot: np.ndarray,
       template: np.ndarray, cols: np.ndarray, cols_turned: np.ndarray, q_ref: np.ndarray,
       tcp: np.ndarray, q_min: np.ndarray, q_max: np.ndarray, iters: int, damping: float,
       step_clip: float, rot_weight: float, q_out: np.ndarray) -> None: ...  # fmt: skip
def task(S: np.ndarray, tcp: np.ndarray, target_pos: np.ndarray, target_rot: np.ndarray,
         damping: float, gain: float, dq_out: np.ndarray) -> None: ...  # fmt: skip
