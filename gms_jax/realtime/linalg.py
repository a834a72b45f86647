"""Dense solves for the real-time step's small systems (6 x 6 IK Gram matrices, the QP's
m x m Newton systems).

`np.linalg.solve` spends ~6 of its ~9 us per call on argument checks and an `errstate`
context; the step's systems are symmetric positive definite by construction (a Gram matrix
plus damping^2 I; the QP's regularised Newton matrix), so `solve` calls numpy's LAPACK gesv
ufunc directly (~3 us). A singular system would give NaN and a RuntimeWarning rather than
raise LinAlgError: the step's finite checks turn that into a hold. Falls back to
`np.linalg.solve` if numpy ever moves the ufunc.
"""

from __future__ import annotations

from typing import Any

import numpy as np

_gesv: Any = None
_gesv1: Any = None
try:
    from numpy.linalg import _umath_linalg

    _gesv, _gesv1 = _umath_linalg.solve, _umath_linalg.solve1
except (ImportError, AttributeError):  # pragma: no cover - numpy without the private ufuncs
    pass


def solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with a x = b, float64: a (..., m, m), b (..., m, k) or (m,) for a single (m, m) a."""
    if _gesv is None:
        return np.linalg.solve(a, b)
    return (_gesv1 if b.ndim == 1 else _gesv)(a, b, signature="dd->d")
