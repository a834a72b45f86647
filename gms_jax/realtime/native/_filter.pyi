import numpy as np

def filter_points(points: np.ndarray, seg_a: np.ndarray, seg_b: np.ndarray, cap_a: np.ndarray,
                  cap_b: np.ndarray, cap_r: np.ndarray, r_cap: float, margin: float,
                  kept_out: np.ndarray, d_out: np.ndarray, float32: bool = ...,
                  /) -> int: ...  # fmt: skip
def link_points(d_caps: np.ndarray, link_first: np.ndarray, link_second: np.ndarray,
                env_gate: float, candidates: int, links_out: np.ndarray, left_out: np.ndarray,
                right_out: np.ndarray) -> tuple[int, int]: ...  # fmt: skip
