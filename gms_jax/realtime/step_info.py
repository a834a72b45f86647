"""What a real-time step returns: its status codes, `StepInfo`, and the buffers the step's C
kernel leaves its outcome in (`FastStep`), from which a `StepInfo` reads its fields.

Package-internal besides the statuses and `StepInfo` (re-exported by `gms_jax.realtime`):
`Controller` raises `Hold` for a hold command and drives `FastStep`'s kernel, whose stages
(STAGE_*) and `stats` entries (STAT_*) are native/step.c's.
"""

from __future__ import annotations

import numpy as np

from gms_jax.realtime import qp

SOLVED, INFEASIBLE, MAX_ITER, INVALID_INPUT = (
    qp.SOLVED,
    qp.INFEASIBLE,
    qp.MAX_ITER,
    qp.INVALID_INPUT,
)
DEADLINE_MISSED, STALE_INPUT, INTERNAL_ERROR = 4, 5, 6
STATUS_NAMES = ("solved", "infeasible", "max_iter", "invalid_input", "deadline_missed",
                "stale_input", "internal_error")  # fmt: skip
HOLDS = (INVALID_INPUT, DEADLINE_MISSED, STALE_INPUT, INTERNAL_ERROR)


_INFO_FIELDS = ("status", "latency_s", "iterations", "kkt_residual", "max_violation", "d",
                "active", "rows", "n_points", "n_kept", "q_de", "stages_s", "message")  # fmt: skip


class StepInfo:
    """Diagnostics of one step.

    Attributes:
        status: one of the codes in STATUS_NAMES (0-2 as the QP solver; 3-6 are holds).
        latency_s: wall time of the step [s].
        iterations: QP Newton iterations (summed over SQP passes).
        kkt_residual, max_violation: of the last QP (inf on a hold before the QP).
        d: (R,) row distances [m] (env left, env right, self).
        active: (R,) rows switched on.
        slack: (R,) row values at dq (+inf if off; computed when read, from `rows`).
        rows: the QP's (A (R, 14), b (R,), dq (14,)) (None on a hold before the QP).
        n_points, n_kept: input points, and points left after the filter.
        q_de: (14,) the IK solution [rad].
        stages_s: wall time of each stage [s].
        message: why a hold was returned ('' otherwise).

    The step's kernel (`Controller._fast_step`) leaves its outcome in one copy of its buffers
    (`FastStep.out`) and each field is read from that copy when first asked for: a step
    makes dq, the copy and this object, not a dozen arrays and objects, each of which costs a
    step after other work (as at 40 Hz beside other processes) trips to memory.
    """

    __slots__ = (*_INFO_FIELDS, "_fast", "_snap")
    _fast: FastStep  # (where the kernel's step made it: `Controller._fast_step`)
    _snap: bytearray

    def __init__(self, status: int = SOLVED, latency_s: float = 0.0, iterations: int = 0,
                 kkt_residual: float = np.inf, max_violation: float = np.inf,
                 d: np.ndarray | None = None, active: np.ndarray | None = None,
                 rows: tuple | None = None, n_points: int = 0, n_kept: int = 0,
                 q_de: np.ndarray | None = None, stages_s: dict[str, float] | None = None,
                 message: str = ""):  # fmt: skip
        self.status, self.latency_s, self.iterations = status, latency_s, iterations
        self.kkt_residual, self.max_violation = kkt_residual, max_violation
        self.d, self.active, self.rows = d, active, rows  # rows: (A, b, dq) of the QP
        self.n_points, self.n_kept, self.q_de = n_points, n_kept, q_de
        self.stages_s = {} if stages_s is None else stages_s
        self.message = message

    def __getattr__(self, name: str):
        """A field the kernel's step left in its snapshot (`Controller._fast_step`), read
        (once) when first asked for (only called for attributes not set)."""
        if name not in _INFO_FIELDS:
            raise AttributeError(f"'StepInfo' object has no attribute '{name}'")
        try:
            fast, snap = self._fast, self._snap
        except AttributeError:
            raise AttributeError(name) from None
        value = fast.field(snap, name)
        setattr(self, name, value)
        return value

    def __repr__(self) -> str:
        return "StepInfo(" + ", ".join(f"{k}={getattr(self, k)!r}" for k in _INFO_FIELDS) + ")"

    def __reduce__(self):
        return StepInfo, tuple(getattr(self, k) for k in _INFO_FIELDS)

    @property
    def slack(self) -> np.ndarray | None:
        if self.rows is None or self.active is None:
            return None
        A, b, x = self.rows
        return np.where(self.active, A @ x - b, np.inf)

    @property
    def status_name(self) -> str:
        return STATUS_NAMES[self.status]

    @property
    def hold(self) -> bool:
        return self.status in HOLDS


class Hold(Exception):
    """A hold command's status and message (with the step's info so far, if any): raised
    inside a step, returned as (dq = 0, info) by `Controller.step`."""

    def __init__(self, status: int, message: str, info: StepInfo | None = None):
        super().__init__(message)
        self.status, self.info = status, info  # info: the step's so far, if any


# step.c's stages (0: done) and its STAT_* entries of `stats`
STAGE_ENV, STAGE_INVALID, STAGE_GROW, STAGE_CONVERT, STAGE_NONFINITE = range(1, 6)
(STAT_POINTS, STAT_KEPT, STAT_LEFT, STAT_RIGHT, STAT_STATUS, STAT_ITERATIONS, STAT_KKT,
 STAT_VIOLATION, STAT_IK_S, STAT_FILTER_S, STAT_ROWS_S, STAT_QP_S,
 STATS) = range(13)  # fmt: skip


# the scalar StepInfo fields in `stats`: (type, entry)
_STAT_FIELDS = {"status": (int, STAT_STATUS), "iterations": (int, STAT_ITERATIONS),
                "n_points": (int, STAT_POINTS), "n_kept": (int, STAT_KEPT),
                "kkt_residual": (float, STAT_KKT),
                "max_violation": (float, STAT_VIOLATION)}  # fmt: skip


class FastStep:
    """The step's kernel (`plan`: a `native.step.Plan` of `Plan` on `arrays`, the controller's
    fixed arrays and parameters) and the buffers it writes in place, bound to it: the fixed
    ones (with y (R,), the QP's warm start, and no_rows (R,): step.c's `Plan`) and the
    per-point ones for up to `capacity` points (`reserve`). What a step leaves for its caller
    (x, q_next, q_de, d, b, A, on and the counts and outcome `stats`) lies in one float64
    array `out`, which the kernel copies once per step (the step's snapshot, a bytearray):
    `StepInfo` reads its fields from the copy (`field`)."""

    CAPACITY = 4096  # points, at first
    __slots__ = ("A", "S", "at", "b", "capacity", "d", "d_caps", "grad", "kept", "left", "links",
                 "on", "out", "plan", "q_de", "q_next", "right", "stats", "x")  # fmt: skip

    def __init__(self, Plan, arrays: tuple, y: np.ndarray, no_rows: np.ndarray):
        R = y.shape[0]
        sizes = {"x": 14, "q_next": 14, "q_de": 14, "d": R, "b": R, "A": 14 * R,
                 "on": -(-R // 8), "stats": STATS}  # fmt: skip
        ends = np.cumsum(list(sizes.values())).tolist()
        self.at = {k: slice(end - n, end) for (k, n), end in zip(sizes.items(), ends, strict=True)}
        self.out = np.zeros(ends[-1])
        self.x, self.q_next, self.q_de, self.d, self.b, self.stats = (
            self.out[self.at[k]] for k in ("x", "q_next", "q_de", "d", "b", "stats")
        )
        self.A = self.out[self.at["A"]].reshape(R, 14)
        self.on = self._on(self.out)
        self.S, self.links = np.empty((2, 9, 4, 4)), np.zeros(18, np.uint8)
        self.grad = np.zeros((R, 14))
        self.plan = Plan(*arrays, (self.S, self.links, self.grad, y, self.q_next, self.q_de,
                                   self.x, self.d, self.A, self.b, self.on, no_rows,
                                   self.stats, self.out))  # fmt: skip
        self.reserve(self.CAPACITY)

    def _on(self, out: np.ndarray) -> np.ndarray:
        """The rows switched on (R,) bool in `out` (or a copy of it): bytes of its `on` part."""
        start = 8 * self.at["on"].start
        return out.view(np.uint8)[start : start + self.d.shape[0]].view(bool)

    def reserve(self, n: int) -> None:
        """Binds per-point buffers for clouds of up to n points."""
        self.kept, self.d_caps = np.empty(n, np.int64), np.empty((n, 24))
        self.left, self.right = np.empty(n, np.int64), np.empty(n, np.int64)
        self.plan.reserve(self.kept, self.d_caps, self.left, self.right)
        self.capacity = n

    def field(self, snapshot: bytearray, name: str):
        """The `StepInfo` field `name` of the step whose `out` the snapshot is a copy of (the
        kernel's, or `bytearray(out)` for a step the kernel left non-finite)."""
        snap = np.frombuffer(snapshot)
        s = snap[self.at["stats"]]
        if name in ("d", "q_de"):
            return snap[self.at[name]]
        if name == "active":
            return self._on(snap)
        if name == "rows":
            return snap[self.at["A"]].reshape(-1, 14), snap[self.at["b"]], snap[self.at["x"]]
        if name == "message":
            return ""
        if name == "stages_s":
            return {"ik": float(s[STAT_IK_S]), "filter": float(s[STAT_FILTER_S]),
                    "distance": float(s[STAT_ROWS_S]), "qp": float(s[STAT_QP_S])}  # fmt: skip
        kind, at = _STAT_FIELDS[name]
        return kind(s[at])
