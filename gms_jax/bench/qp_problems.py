"""Random QP instances of the safety filter's class, shared by the solver tests and benchmark."""

from __future__ import annotations

import numpy as np


def random_feasible(rng, count, n=14, m=3):
    """Feasible by construction: every row holds with slack at an interior point x0.

    h spans 1e-2..1e2, rows are partly sparse (like per-arm rows) with norms 0.1..10, and the
    unconstrained target is spread so that 0-3 rows and many box coordinates are active."""
    h = 10.0 ** rng.uniform(-2, 2, (count, n))
    half = rng.uniform(0.05, 1.0, (count, n))
    ctr = rng.uniform(-0.5, 0.5, (count, n))
    lo, hi = ctr - half, ctr + half
    x0 = lo + (hi - lo) * rng.uniform(0.1, 0.9, (count, n))
    A = rng.normal(size=(count, m, n))
    A = np.where(rng.uniform(size=(count, m, n)) < rng.uniform(0, 0.6, (count, m, 1)), 0.0, A)
    A *= 10.0 ** rng.uniform(-1, 1, (count, m, 1))
    slack = rng.uniform(0.01, 0.5, (count, m)) * np.linalg.norm(A, axis=2)
    b = np.einsum("kmn,kn->km", A, x0) - slack
    spread = 10.0 ** rng.uniform(-1, 1, (count, 1))
    g = -h * (x0 + rng.normal(size=(count, n)) * spread * (hi - lo))
    return h, g, A, b, lo, hi
