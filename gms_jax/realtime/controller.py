"""The real-time controller: one dual-arm robot, one control step at a time, without JAX.

`Controller.from_bundle(path)` loads an exported bundle; `step(q, points, targets)` runs the
whole pipeline of `gms_jax.sim.rollout`'s control step for one robot:

 1. input checks (shape, finite q and targets, staleness) -> hold on failure;
 2. q_de: damped-least-squares IK of the targets, warm-started at the last command;
 3. the paper's point filter: points within r_cap of a vicinity segment (an axis-aligned box
    around the segments discards far points first), minus points on the robot's capsules;
 4. d_env rows (the k links nearest the cloud, per arm) and d_self with their joint
    gradients from the networks (numpy forward and backward);
 5. the QP of paper Eq. 4-5 solved by the dual Newton method of `gms_jax.control.solver`.

With `candidates=None, env_gate=None, self_gate=None, self_margin=None, net_dtype="float64",
filter_dtype="float64"` these are the JAX controller's numbers (`gms_jax.control.Controller`
with a `LearnedDistance`) to ~1e-9 rad (tests/test_realtime.py). The defaults are faster: the
env network runs only for links within `env_gate` of the cloud (0.2 m + the network's held-out
max error) and only on the `candidates` (8) points nearest each such link by the exact capsule
distance, in float32; the arm-arm rows from `self_gate` up (0.28 m with the paper's parameters),
which cannot bind in one step, skip their backward pass; a pairwise self network runs only on
the capsule pairs whose exact distance `self_margin` (the network's held-out max error) leaves
in reach of a row (`_self_pairs`); the numpy filter's distances are
float32 (about 1 um; bench_realtime.py measures the effect of each on dq).

Every stage runs a C kernel of `gms_jax.realtime.native` where it was built
(`kernels="native"`, the default; each kernel is tested against the numpy code of its stage,
which `kernels="numpy"` runs instead): the same numbers to rounding (float32 rounding in the
networks; the filter's distances in float64). Where every stage has its kernel (the bundle's
controller as exported), `step` runs them, its input checks included, in one call of
`native.step` (native/step.c, which includes the other kernels' code) on buffers bound to it
once (`_fast_step`: the same numbers, bit for bit; a step far from obstacles in about half the
time of the stages called one by one).

`step` never raises: invalid input (NaN, wrong shape), stale input, a missed deadline or an
internal error return the hold command dq = 0 with a status (`STATUS_NAMES`).
"""

from __future__ import annotations

import functools
import math
import numbers
import time
from pathlib import Path

import numpy as np

from gms_jax.constants import PAIR_KEYPOINTS
from gms_jax.realtime import native, qp
from gms_jax.realtime.bundle import Bundle, read_bundle
from gms_jax.realtime.features import KinematicFeatures
from gms_jax.realtime.geometry import (
    Segments,
    bounding_box,
    capsule_pair_distances,
    in_box,
    point_features,
)
from gms_jax.realtime.kinematics import HAND, ArmChain, damped_pinv_apply, ik_dls, pose_error
from gms_jax.realtime.step_info import (
    DEADLINE_MISSED,
    INTERNAL_ERROR,
    INVALID_INPUT,
    MAX_ITER,
    SOLVED,
    STAGE_CONVERT,
    STAGE_ENV,
    STAGE_GROW,
    STAGE_INVALID,
    STAGE_NONFINITE,
    STALE_INPUT,
    STAT_KEPT,
    STAT_LEFT,
    STAT_POINTS,
    STAT_RIGHT,
    FastStep,
    Hold,
    StepInfo,
)

SELF_GATE_GRAD_BOUND = 28.0  # [m] bound on |grad d_self|_1 for `Controller._self_gate`
PAIR_SLACK = 1e-9  # [m] on the exact pair distances of `Controller._self_pairs`
SELF_PAIR_BLOCK = 4  # pairs per block of `Controller._self_evaluated` (native/selfdist.c ROWS)


def _finite(x: np.ndarray) -> bool:
    """Whether every entry of x is finite: by its sum first (NaN and inf propagate; a few us
    less than np.isfinite(x).all() on a step's small arrays), entry by entry only where the
    sum is not finite (finite entries whose sum overflows are finite)."""
    return math.isfinite(x.sum()) or bool(np.isfinite(x).all())


def _array(x, name: str) -> np.ndarray:
    """x as a C-contiguous float64 array (the kernels' layout), or a hold."""
    try:
        return np.ascontiguousarray(x, np.float64)
    except (TypeError, ValueError) as e:
        raise Hold(INVALID_INPUT, f"{name} is not a float array ({e})") from None


def _targets(targets) -> tuple[np.ndarray, np.ndarray]:
    """(2, 4, 4) TCP poses (any array-like) or a tuple (pos (2, 3), rot (2, 3, 3)) -> pos, rot
    (finite, C-contiguous: the kernels' layout)."""
    if isinstance(targets, tuple) and len(targets) == 2:
        pos, rot = _array(targets[0], "targets"), _array(targets[1], "targets")
        finite = pos.shape == (2, 3) and rot.shape == (2, 3, 3) and _finite(pos) and _finite(rot)
    else:
        T = _array(targets, "targets")
        if T.shape != (2, 4, 4):
            raise Hold(INVALID_INPUT, f"targets must be (2, 4, 4) poses, got {T.shape}")
        pos, rot = np.ascontiguousarray(T[:, :3, 3]), np.ascontiguousarray(T[:, :3, :3])
        finite = _finite(T)  # (the last row too: a NaN there is no pose either)
    if pos.shape != (2, 3) or rot.shape != (2, 3, 3):
        raise Hold(INVALID_INPUT, f"targets must be (2, 3) and (2, 3, 3), got {pos.shape} "
                                   f"and {rot.shape}")  # fmt: skip
    if not finite:
        raise Hold(INVALID_INPUT, "targets are not finite")
    return pos, rot


def _one_buffer(arrays: list) -> tuple[np.ndarray, list[np.ndarray]]:
    """Copies of the float32 arrays: one buffer, and C-contiguous views into it in order."""
    sizes = [np.size(a) for a in arrays]
    buffer = np.empty(sum(sizes), np.float32)
    views, at = [], 0
    for a, size in zip(arrays, sizes, strict=True):
        view = buffer[at : at + size].reshape(np.shape(a))
        view[...] = a
        views.append(view)
        at += size
    return buffer, views


class Controller:
    """The exported safety-filter controller (module docstring).

    Args:
        bundle: a validated `Bundle` (see `from_bundle`).
        candidates: None runs the env network on every filtered point (exactly the JAX
            controller); an int c runs it on the c points nearest each link (exact capsule
            distance), at most 9 c points per arm; `bundle` (default) takes the bundle's
            `controller.candidates`.
        env_gate: links farther than this from the filtered cloud (exact distance) [m] give
            no env row and cost no network evaluation (`_link_points`); None: every link (with
            candidates=None, exactly the JAX controller); `bundle` (default): the bundle's
            `controller.env_gate` (None for bundles written before it).
        self_gate: arm-arm rows whose network distance is at or above this [m] are dropped
            before their backward pass (`_self_gate`: no such row can bind); `auto`
            (default): the bound for the bundle's method and parameters; None: every row
            (with the other shortcuts off, exactly the JAX controller).
        self_margin: a pairwise self network runs only on the capsule pairs whose output,
            if within this [m] of the pair's distance, could be among the `self_rows`
            smallest below `self_gate` (`_self_pairs`); None: on all 144 (exactly the JAX
            controller); `bundle` (default): the bundle's `controller.self_margin` (None for
            bundles written before it or without a pairwise self network).
        deadline_s: a step slower than this returns the hold command (default: the bundle's
            control period).
        max_age_s: an observation older than this (by its `stamp`) is stale.
        params: override QP parameters (name -> value), e.g. for another control rate.
        filter_dtype: the numpy point filter's distance arithmetic (robot-point removal, the
            r_cap test, the exact capsule distances of the env gate and the candidates):
            `float32` (default: ~1 um of rounding on these distances, and the passes over the
            cloud ~1.4x faster) or `float64` (the JAX controller's); the kept points stay
            float64. The filter's kernel computes in float64 either way (the direct formula,
            as accurate as the JAX code's and faster than numpy's float32).
        net_dtype: the networks' arithmetic (the rest is float64): `float64` (the JAX
            controller's numbers to ~1e-9 rad) or `float32` (the weights' own precision, ~2x
            faster networks; near a discontinuity, e.g. two links tied for the nearest row, it
            can take the other branch); `bundle` (default): the bundle's
            `controller.net_dtype` (float64 for bundles written before it).
        qp_solver: `dual_newton` (the JAX code's solver) or `slsqp`: SciPy SLSQP from dq = 0
            with `slsqp_maxiter` iterations (the paper: 2) on the nonlinear barrier rows (see
            `_slsqp`), the baseline of bench_realtime.py (imports scipy).
        kernels: `native` (default): each stage whose C kernel was built (`native.available()`)
            runs it, the others their numpy code; `numpy`: every stage in numpy (the
            reference the kernels are tested against).
    """

    def __init__(self, bundle: Bundle, *, candidates: int | str | None = "bundle",
                 env_gate: float | str | None = "bundle", self_gate: float | str | None = "auto",
                 self_margin: float | str | None = "bundle", deadline_s: float | None = None,
                 max_age_s: float | None = None, params: dict | None = None,
                 net_dtype: str = "bundle", filter_dtype: str = "float32",
                 qp_solver: str = "dual_newton", slsqp_maxiter: int = 2,
                 kernels: str = "native"):  # fmt: skip
        c = bundle.controller
        if kernels not in ("native", "numpy"):
            raise ValueError(f"kernels must be native or numpy, got {kernels!r}")
        self.kernels = {name: (module if kernels == "native" else None)
                        for name, module in native.KERNELS.items()}  # fmt: skip
        self._native_qp = self.kernels["qp"] is not None
        self.bundle = bundle
        self.chain = ArmChain.from_arrays(bundle.robot)
        if net_dtype == "bundle":
            net_dtype = c.get("net_dtype", "float64")
        if net_dtype not in ("float32", "float64"):
            raise ValueError(f"net_dtype must be float32 or float64, got {net_dtype!r}")
        if filter_dtype not in ("float32", "float64"):
            raise ValueError(f"filter_dtype must be float32 or float64, got {filter_dtype!r}")
        self.filter_dtype = np.dtype(filter_dtype)
        self.env_net = bundle.env_net.astype(net_dtype)
        self.self_net = bundle.self_net.astype(net_dtype)
        self.method, self.barrier, self.mode = c["method"], c["barrier"], c["mode"]
        self.env_rows, self.self_rows = int(c["env_rows"]), int(c["self_rows"])
        n_self = self.self_net.n_outputs
        if not 1 <= self.self_rows <= n_self:
            raise ValueError(f"self_rows must be in [1, {n_self}] (the self network's outputs), "
                             f"got {self.self_rows}")  # fmt: skip
        if not 1 <= self.env_rows <= 9:
            raise ValueError(f"env_rows must be in [1, 9] links, got {self.env_rows}")
        self.sqp_iters, self.solver_iters = int(c["sqp_iters"]), int(c["solver_iters"])
        self.control_period_s = float(c["control_period_s"])
        self.ik = {k: c["ik"][k] for k in ("iters", "damping", "step_clip", "rot_weight")}
        self.r_cap = float(c["perception"]["r_cap"])
        self.margin = float(c["perception"]["robot_margin"])
        self.p = bundle.qp_params | {
            k: np.asarray(v, np.float64) for k, v in (params or {}).items()
        }
        if candidates == "bundle":
            candidates = c.get("candidates")
        if candidates is not None and (not isinstance(candidates, int) or candidates < 1):
            raise ValueError(f"candidates must be None or >= 1, got {candidates}")
        self.candidates = candidates
        if env_gate == "bundle":
            env_gate = c.get("env_gate")
        if env_gate is not None and not (isinstance(env_gate, numbers.Real) and env_gate > 0):
            raise ValueError(f"env_gate must be None or > 0 [m], got {env_gate!r}")
        self.env_gate = None if env_gate is None else float(env_gate)
        if self_gate == "auto":
            self_gate = self._self_gate()
        if self_gate is not None and not (isinstance(self_gate, numbers.Real) and self_gate > 0):
            raise ValueError(f"self_gate must be 'auto', None or > 0 [m], got {self_gate!r}")
        self.self_gate = None if self_gate is None else float(self_gate)
        if self_margin == "bundle":
            self_margin = c.get("self_margin") if self.self_net.pairwise else None
        if self_margin is not None:
            if not (isinstance(self_margin, numbers.Real) and self_margin >= 0):
                raise ValueError(f"self_margin must be None or >= 0 [m], got {self_margin!r}")
            if not (self.self_net.pairwise and self.self_net.kinematic):
                raise ValueError("self_margin is for a pairwise self network")
        self.self_margin = None if self_margin is None else float(self_margin)
        if qp_solver not in ("dual_newton", "slsqp"):
            raise ValueError(f"qp_solver must be dual_newton or slsqp, got {qp_solver!r}")
        self.qp_solver, self.slsqp_maxiter = qp_solver, int(slsqp_maxiter)
        self.deadline_s = self.control_period_s if deadline_s is None else float(deadline_s)
        self.max_age_s = max_age_s
        r = bundle.robot
        self.base_pos, self.base_rot = r["base_pos"], r["base_rot"]
        # Capsule endpoints in the joint frame of their link (see kinematics.py).
        frames = np.asarray(bundle.capsule_frame)
        fa = self.chain.frame_in_joint[:, frames]  # (2, 12, 4, 4)
        self.cap_frame = frames
        self._cap_frame64 = np.ascontiguousarray(frames, np.int64)
        self._last_capsules: tuple = (None, None, None)
        self.cap_a = np.einsum("akxy,aky->akx", fa[..., :3, :3], r["capsule_a"]) + fa[..., :3, 3]
        self.cap_b = np.einsum("akxy,aky->akx", fa[..., :3, :3], r["capsule_b"]) + fa[..., :3, 3]
        self.cap_r_flat = r["capsule_radius"].reshape(-1, 1)
        self._cap_r_filter = self.cap_r_flat.astype(self.filter_dtype)
        self.cap_radius = r["capsule_radius"]  # (2, 12)
        counts = np.bincount(frames, minlength=HAND + 1)
        if np.any(np.diff(frames) < 0) or counts.min() < 1 or counts.max() > 2:
            raise ValueError("capsules must be listed by frame, one or two per frame")
        # Per-link minimum over the 24 capsules: min(d[first], d[second]) (second = first
        # for one-capsule links).
        first = np.searchsorted(frames, np.arange(HAND + 1))
        second = np.searchsorted(frames, np.arange(HAND + 1), side="right") - 1
        self.link_first = np.concatenate([first, first + len(frames)])
        self.link_second = np.concatenate([second, second + len(frames)])
        self.features = KinematicFeatures(self.chain.frame_in_joint, frames)
        # the QP's warm start, updated in place (the step's kernel holds it: `_plan`)
        self._y = np.zeros(2 * self.env_rows + self.self_rows)
        self.reset()

    @classmethod
    def from_bundle(cls, path: str | Path, **options) -> Controller:
        """Loads and validates the bundle at `path` (raises `BundleError` naming the problem)."""
        return cls(read_bundle(path), **options)

    def reset(self, q_cmd: np.ndarray | None = None) -> None:
        """Forgets the warm starts (IK at q_cmd, or at the next measured q; QP multipliers)."""
        self._q_cmd = None if q_cmd is None else np.asarray(q_cmd, np.float64).copy()
        self._y[:] = 0.0

    # ---- the step ----------------------------------------------------------------------------

    def step(self, q, points, targets, *, stamp: float | None = None):
        """One control step: (dq (14,) [rad per period], StepInfo). Never raises.

        Args:
            q: (14,) measured joints [rad].
            points: (N, 3) camera points, world frame [m] (N may be 0; non-finite rows are
                dropped).
            targets: (2, 4, 4) TCP target poses world <- TCP (an array or a list of two
                4 x 4 poses), or a tuple (pos (2, 3), rot (2, 3, 3)).
            stamp: `time.monotonic()` when the observation was taken (staleness check).
        """
        if (fast := self._fast_step) is not None:
            return fast(q, points, targets, stamp)
        t0 = time.perf_counter()
        info = None
        try:
            info = StepInfo()
            dq = self._step(q, points, targets, stamp, info)
        except Hold as h:
            return self._hold(t0, q, info if h.info is None else h.info, h.status, str(h))
        except Exception as e:  # never raise inside the control loop
            return self._hold(t0, q, info, INTERNAL_ERROR, f"{type(e).__name__}: {e}")
        info.latency_s = latency = time.perf_counter() - t0
        if latency <= self.deadline_s:
            self._q_cmd = self._q_next  # q + dq (q was checked)
            return dq, info
        return self._late(t0, q, info, latency)

    def _late(self, t0: float, q, info: StepInfo, latency: float) -> tuple[np.ndarray, StepInfo]:
        """The hold of a step that missed its deadline."""
        message = f"step took {1e3 * latency:.2f} ms > {1e3 * self.deadline_s:.2f} ms"
        return self._hold(t0, q, info, DEADLINE_MISSED, message, latency)

    def _hold(
        self,
        t0: float,
        q,
        info: StepInfo | None,
        status: int,
        message: str,
        latency: float | None = None,
    ) -> tuple[np.ndarray, StepInfo]:
        """The hold command dq = 0 with its status (info: the step's so far, if any); the
        warm starts from q."""
        info = StepInfo() if info is None else info
        info.status, info.message = status, message
        info.latency_s = time.perf_counter() - t0 if latency is None else latency
        dq = np.zeros(14)
        self._y[:] = 0.0
        q_arr = np.asarray(q, np.float64) if np.shape(q) == (14,) else None
        if q_arr is not None and np.isfinite(q_arr).all():
            self._q_cmd = q_arr + dq
        return dq, info

    def _validate(self, q, points, targets, stamp):
        """The step's inputs as the stages take them, (q, points, target_pos, target_rot), or
        the hold that names the first check failed (q, then the observation's age, the
        targets, the points)."""
        q = _array(q, "q")
        if q.shape != (14,) or not _finite(q):
            raise Hold(INVALID_INPUT, f"q must be 14 finite joint angles, got shape {q.shape}")
        if stamp is not None and self.max_age_s is not None:
            age = time.monotonic() - stamp
            if not age <= self.max_age_s:
                raise Hold(STALE_INPUT, f"observation is {age:.3f} s old (> {self.max_age_s} s)")
        target_pos, target_rot = _targets(targets)
        pts = _array(points, "points")
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise Hold(INVALID_INPUT, f"points must be (N, 3), got {pts.shape}")
        return q, pts, target_pos, target_rot

    def _step(self, q, points, targets, stamp, info: StepInfo) -> np.ndarray:
        """The step stage by stage (`_fast_step` where `_plan` is not None)."""
        q, pts, target_pos, target_rot = self._validate(q, points, targets, stamp)
        info.n_points = pts.shape[0]
        stages = info.stages_s
        clock = time.perf_counter

        t = clock()
        q_init = q if self._q_cmd is None else self._q_cmd
        q_de = self._ik(q_init, target_pos, target_rot)
        info.q_de = q_de
        stages["ik"] = clock() - t

        t = clock()
        S = self._frames(q)
        kept, d_caps = self._filter(S, pts)
        info.n_kept = kept.shape[0]
        stages["filter"] = clock() - t

        t = clock()
        selection = self._link_points(d_caps)  # fixed for the step: SQP / SLSQP reuse it
        d, grad = self._distances(q, kept, selection, S)
        stages["distance"] = clock() - t

        t = clock()
        h = self._h
        dq_task = self._task(S, target_pos, target_rot).reshape(-1)
        g, lo, hi, A, b, on, finite = self._problem(q, q_de, dq_task, d, grad)
        if self.qp_solver == "slsqp":
            sol = self._slsqp(h, g, A, b, lo, hi, on, q, kept, selection)
        else:
            sol = qp.solve_box_qp(h, g, A, b, lo, hi, on, max_iter=self.solver_iters,
                                  y_init=self._y, native=self._native_qp)  # fmt: skip
        iterations = sol.iterations
        if self.method == "log_barrier_qp" and self.mode == "sqp":
            for _ in range(self.sqp_iters - 1):
                d_k, grad_k = self._distances(q + sol.x, kept, selection)
                A_k, b_k, _ = self._rows(d_k, grad_k)
                b_k = np.where(on, b_k + A_k @ sol.x, 0.0)
                sol = qp.solve_box_qp(h, g, A_k, b_k, lo, hi, on, max_iter=self.solver_iters,
                                      y_init=sol.y, native=self._native_qp)  # fmt: skip
                iterations += sol.iterations
        stages["qp"] = clock() - t
        if not finite:
            raise Hold(INVALID_INPUT, "non-finite distance gradient or task term")
        info.status, info.iterations = sol.status, iterations
        info.kkt_residual, info.max_violation = sol.kkt_residual, sol.max_violation
        info.d, info.active = d, on
        info.rows = (A, b, sol.x)
        self._y[:] = sol.y
        self._q_next = q + sol.x
        return sol.x

    @functools.cached_property
    def _plan(self):
        """The step's C kernel and its buffers (`FastStep`: the controller's arrays bound
        once) for `_fast_step`, where every stage has its kernel (the bundle's controller as
        exported) and the step is one QP (not the SQP mode, not SLSQP); else None (the
        stage-by-stage `_step`)."""
        k, p = self.kernels, self.p
        scalars = not (np.ndim(p["alpha"]) or np.ndim(p["beta"]) or np.ndim(p["task_gain"]))
        one_qp = self.qp_solver == "dual_newton" and not (
            self.method == "log_barrier_qp" and self.mode == "sqp"
        )
        built = None not in (k["step"], self._self_kernel)
        if not (built and one_qp and scalars and self._no_rows.shape[0] <= 64):
            return None
        ch, box, (_, net, weights) = self.chain, self._box, self._self_kernel
        kind = 2 if self.method == "cbf_qp" else 0 if self.barrier == "log" else 1
        inf, c = np.inf, np.ascontiguousarray
        ik = self._ik_args
        arrays = (
            (ch._template, ch._cols, ch._cols_turned, ch._q_ref, ch.tcp, ch.q_min, ch.q_max),
            ik[7:],
            (self._cap_frame64, c(self.cap_a), c(self.cap_b), c(self.cap_r_flat), self.r_cap,
             self.margin, self.link_first, self.link_second,
             inf if self.env_gate is None else self.env_gate, self.candidates or 0),
            (self.features.moved_by, *net, inf if self.self_margin is None else self.self_margin,
             inf if self.self_gate is None else self.self_gate, self.self_rows, weights),
            (float(p["pinv_damping"]), float(p["task_gain"])),
            (box["q_min"], box["q_max"], box["dq_min"], box["dq_max"], box["task_clip"],
             float(p["alpha"]), float(p["beta"]), self._thresholds, self._activations,
             float(p["d_floor"]), kind, float(p["cbf_k"])),
            (self._h, int(self.solver_iters), float(qp.DEFAULT_TOL), float(qp.DEFAULT_PENALTY)),
            self.env_rows,
            None if self._env_kernel is None else self._env_kernel[1],
        )  # fmt: skip
        return FastStep(k["step"].Plan, arrays, self._y, self._no_rows)

    @functools.cached_property
    def _fast_step(self):
        """`step` in the step's kernel (`_plan`; None where it does not apply): its input
        checks, the stages and the QP in one call (the env network's rows too, where
        `_env_kernel` applies; else two, the numpy env rows between them). The same C code on
        the same arrays as the stage-by-stage step, so the same numbers.

        A closure over the kernel and its buffers, not a method: a step after other work (as
        at 40 Hz beside other processes) finds the Python objects it reads out of the caches,
        each attribute looked up a few cold cache lines, and the method's lookups and frames
        cost such a step ~10 us (bench_realtime.py's `ours`, docs/results.md)."""
        if (fast := self._plan) is None:
            return None
        plan_step, q_next = fast.plan.step, fast.q_next
        clock, monotonic, new_info = time.perf_counter, time.monotonic, object.__new__

        def step(q, points, targets, stamp):
            t0 = clock()
            info = None
            try:
                if stamp is not None and self.max_age_s is not None:
                    if not monotonic() - stamp <= self.max_age_s:
                        self._validate(q, points, targets, stamp)  # (raises: q, then the age)
                q_cmd = self._q_cmd
                done = plan_step(q, q if q_cmd is None else q_cmd, points, targets)
                if done.__class__ is not tuple:  # a stage, not (dq, snapshot)
                    done = self._step_fast_rest(fast, done, q, points, targets, stamp)
                dq, snapshot = done
                info = new_info(StepInfo)  # its fields read from the snapshot (`FastStep.field`)
                info._fast, info._snap = fast, snapshot
            except Hold as h:
                return self._hold(t0, q, info if h.info is None else h.info, h.status, str(h))
            except Exception as e:  # never raise inside the control loop
                return self._hold(t0, q, info, INTERNAL_ERROR, f"{type(e).__name__}: {e}")
            info.latency_s = latency = clock() - t0
            if latency <= self.deadline_s:
                # q + dq, the next IK's warm start: the buffer itself (the next step reads it
                # before it writes it; a hold sets another)
                self._q_cmd = q_next
                return dq, info
            return self._late(t0, q, info, latency)

        return step

    def _step_fast_rest(self, fast: FastStep, stage: int, q, points, targets,
                        stamp) -> tuple[np.ndarray, bytearray]:  # fmt: skip
        """The kernel's step after a first call that did not finish it (`stage`): the inputs
        converted (not C-contiguous float64 arrays, e.g. lists), the buffers grown, the failed
        check named (a hold), and the env rows computed before the step finishes. Returns the
        kernel's (dq, snapshot) of the finished step; raises the hold of a step with a
        non-finite term (its info from the buffers)."""
        plan, stats = fast.plan, fast.stats
        done: int | tuple[np.ndarray, bytearray] = stage  # (a finished step's equals no stage)
        if done == STAGE_CONVERT:
            q, points = _array(q, "q"), _array(points, "points")
            if isinstance(targets, tuple) and len(targets) == 2:
                targets = (_array(targets[0], "targets"), _array(targets[1], "targets"))
            else:
                targets = _array(targets, "targets")
            done = plan.step(q, q if self._q_cmd is None else self._q_cmd, points, targets)
        if done == STAGE_GROW:
            fast.reserve(max(int(stats[STAT_POINTS]), 2 * fast.capacity))
            done = plan.step(q, q if self._q_cmd is None else self._q_cmd, points, targets)
        if done in (STAGE_INVALID, STAGE_CONVERT):
            self._validate(q, points, targets, stamp)  # raises the hold naming the check
            raise Hold(INVALID_INPUT, "invalid input")  # (the kernel's checks are its own)
        if done == STAGE_ENV:
            K, n_left, n_right = (int(stats[i]) for i in (STAT_KEPT, STAT_LEFT, STAT_RIGHT))
            self._env_rows(np.asarray(q), fast.S, np.asarray(points)[fast.kept[:K]],
                           [fast.left[:n_left], fast.right[:n_right]], fast.links.view(bool),
                           fast.d, fast.grad)  # fmt: skip
            done = plan.finish()
        if done == STAGE_NONFINITE:
            info = object.__new__(StepInfo)
            info._fast, info._snap = fast, bytearray(fast.out)
            info.d = info.active = info.rows = None
            raise Hold(INVALID_INPUT, "non-finite distance gradient or task term", info)
        if not isinstance(done, tuple):
            raise RuntimeError(f"the step's kernel stopped at stage {done}")
        return done

    # ---- stages ------------------------------------------------------------------------------

    def _frames(self, q):
        """Joint frames S (2, 9, 4, 4) at q (`ArmChain.frames`)."""
        if (kin := self.kernels["kin"]) is None:
            return self.chain.frames(q)
        S, ch = np.empty((2, 9, 4, 4)), self.chain
        kin.frames(q, ch._template, ch._cols, ch._cols_turned, ch._q_ref, S)
        return S

    def _ik(self, q_init, target_pos, target_rot):
        """q_de (14,): the damped-least-squares IK of the targets from q_init (`ik_dls`)."""
        if (kin := self.kernels["kin"]) is None:
            return ik_dls(self.chain, q_init, target_pos, target_rot, **self.ik)
        q = np.empty(14)
        kin.ik(q_init, np.ascontiguousarray(target_pos), np.ascontiguousarray(target_rot),
               *self._ik_args, q)  # fmt: skip
        return q

    @functools.cached_property
    def _ik_args(self) -> tuple:
        """The chain's arrays and the IK parameters, as `kin.ik` takes them."""
        ch, ik = self.chain, self.ik
        return (ch._template, ch._cols, ch._cols_turned, ch._q_ref, ch.tcp, ch.q_min, ch.q_max,
                int(ik["iters"]), float(ik["damping"]), float(ik["step_clip"]),
                float(ik["rot_weight"]))  # fmt: skip

    def _task(self, S, target_pos, target_rot):
        """The task term J^+ (task_gain err) (2, 7) at frames S, before its clip."""
        p = self.p
        if (kin := self.kernels["kin"]) is None or np.ndim(p["task_gain"]):
            _, jac, err = pose_error(self.chain, S, target_pos, target_rot)
            return damped_pinv_apply(jac, float(p["pinv_damping"]), p["task_gain"] * err)
        dq = np.empty((2, 7))
        kin.task(S, self.chain.tcp, np.ascontiguousarray(target_pos),
                 np.ascontiguousarray(target_rot), float(p["pinv_damping"]),
                 float(p["task_gain"]), dq)  # fmt: skip
        return dq

    def _capsules(self, S):
        """World capsule endpoints a, b (2, 12, 3) at joint frames S (the last S's kept: the
        filter and the arm-arm rows of a step share them)."""
        if (kin := self.kernels["kin"]) is not None:
            if self._last_capsules[0] is not S:
                a, b = np.empty((2, 12, 3)), np.empty((2, 12, 3))
                kin.capsules(S, self._cap_frame64, self.cap_a, self.cap_b, a, b)
                self._last_capsules = (S, a, b)
            return self._last_capsules[1:]
        F = S[:, self.cap_frame]
        rot, pos = F[..., :3, :3], F[..., :3, 3]
        a = (rot @ self.cap_a[..., None])[..., 0] + pos
        b = (rot @ self.cap_b[..., None])[..., 0] + pos
        return a, b

    def _filter(self, S, pts):
        """The paper's point filter at joint frames S.

        Returns the kept points (K, 3) and their exact signed distances (24, K) [m] to the
        capsules (left 12, right 12; in `filter_dtype`, or float64 by the kernel: the
        transposed view of its (K, 24)), which the candidate selection reuses."""
        if (kernel := self.kernels["filter"]) is not None:
            if (kin := self.kernels["kin"]) is not None:
                seg_a, seg_b = np.empty((2, 8, 3)), np.empty((2, 8, 3))
                kin.vicinity(S, self.chain.tcp, seg_a, seg_b)
            else:
                seg_a, seg_b = self.chain.vicinity_segments(S, self.chain.tcp_pose(S))
            a, b = self._capsules(S)
            pts = np.ascontiguousarray(pts)
            kept, d = np.empty(pts.shape[0], np.int64), np.empty((pts.shape[0], 24))
            n = kernel.filter_points(pts, seg_a.reshape(-1, 3), seg_b.reshape(-1, 3),
                                     a.reshape(-1, 3), b.reshape(-1, 3), self.cap_r_flat,
                                     self.r_cap, self.margin, kept, d)  # fmt: skip
            return pts[kept[:n]], d[:n].T
        seg_a, seg_b = self.chain.vicinity_segments(S, self.chain.tcp_pose(S))
        # Zero-length segments (coinciding anchors) lie inside their neighbours' capsules.
        seg = np.linalg.norm(seg_b - seg_a, axis=-1).reshape(-1) > 0
        seg_a, seg_b = seg_a.reshape(-1, 3)[seg], seg_b.reshape(-1, 3)[seg]
        lo, hi = bounding_box(seg_a, seg_b, self.r_cap)
        P = pts.T
        P = P[:, in_box(P, lo, hi)]  # NaN compares False: non-finite points go here
        dtype = self.filter_dtype
        X = point_features(P, dtype)
        # Robot points first (the cloud's points on the arms lie in the box and within r_cap
        # of the segments): the vicinity test then runs on fewer points; the same set.
        a, b = self._capsules(S)
        d = np.sqrt(Segments.of(a, b).astype(dtype).sq_distances(X)) - self._cap_r_filter
        off = d.min(axis=0, initial=np.inf) >= self.margin
        P, X, d = P[:, off], X[:, off], d[:, off]
        near = Segments.of(seg_a, seg_b).astype(dtype).sq_distances(X).min(axis=0, initial=np.inf)
        keep = near <= self.r_cap**2
        return P[:, keep].T, d[:, keep]

    def _link_points(self, d_caps):
        """Per arm, the indices of the points the env network runs on, and the links (18,)
        (left 9, right 9) that may give a row.

        A link is gated out when its exact distance to the nearest kept point is at least
        `env_gate`. Such a row could only bind if log(d / lambda) <= |grad d|_1 |dq|_inf / d,
        and |grad d|_1 is at most the sum of the seven joints' lever arms (~7 m for the FR3):
        with the paper's lambda = 0.1 m and 0.01 rad per step no row beyond ~0.16 m can, so
        the export's `auto` gate, 0.2 m plus the env network's largest held-out error (0.225 m
        for the bundle's network, 0.30 m for an early one), never skips a link the network
        could place in that range (bench_realtime.py measures the effect on dq). With
        `candidates` only the c points nearest each gated-in link are kept (exact capsule
        distance)."""
        if (kernel := self.kernels["filter"]) is not None:
            n = d_caps.shape[1]
            links, left, right = (
                np.empty(18, np.uint8),
                np.empty(n, np.int64),
                np.empty(n, np.int64),
            )
            sides = kernel.link_points(d_caps.T, self.link_first, self.link_second,
                                       np.inf if self.env_gate is None else self.env_gate,
                                       self.candidates or 0, links, left, right)  # fmt: skip
            return [left[: sides[0]], right[: sides[1]]], links.view(bool)
        per_link = d_caps[self.link_first]  # (18, K): links of the left arm, then the right
        np.minimum(per_link, d_caps[self.link_second], out=per_link)
        n = per_link.shape[1]
        if self.env_gate is None:
            links = np.ones(per_link.shape[0], bool)
        else:
            links = per_link.min(axis=1, initial=np.inf) < self.env_gate
        if self.candidates is None or n <= self.candidates:
            every = np.arange(n)
            return [every if links[9 * a : 9 * a + 9].any() else every[:0] for a in (0, 1)], links
        rows = np.flatnonzero(links)
        per_link = per_link[rows]
        picked = []
        for _ in range(self.candidates):  # c argmin passes beat a partition for small c
            j = np.argmin(per_link, axis=1)
            picked.append(j)
            per_link[np.arange(rows.size), j] = np.inf
        picked = np.stack(picked, 1) if rows.size else np.zeros((0, 1), int)
        left = rows < 9
        index = []
        for side in (left, ~left):  # the sorted union of the side's picks
            mark = np.zeros(n, bool)
            mark[picked[side]] = True
            index.append(np.flatnonzero(mark))
        return index, links

    def _distances(self, q, kept, selection, S=None):
        """Row distances (R,) and gradients (R, 14) in row order (env left, env right, self)
        at q (joint frames S at q, if known), the env network on the `_link_points`
        selection."""
        k, ks = self.env_rows, self.self_rows
        grad = np.zeros((2 * k + ks, 14))
        d = self._no_rows.copy()
        index, links = selection
        kinematic = self.env_net.kinematic or self.self_net.kinematic
        if kinematic and S is None:
            S = self._frames(q)
        if len(index[0]) + len(index[1]) > 0:
            self._env_rows(q, S, kept, index, links, d, grad)
        if self._self_kernel is not None:
            d[2 * k :], grad[2 * k :] = self._self_rows_native(S)
        elif self.self_net.kinematic:
            a, b = self._capsules(S)
            x, x_cache = self.features.self_(a, b)
            d[2 * k :], grad[2 * k :] = self.self_net.smallest(
                q,
                ks,
                x,
                lambda g_x: self.features.self_grad(S, x_cache, g_x),
                self.self_gate,
                None if self.self_margin is None else self._self_evaluated(q, x, a, b),
            )
        else:
            d[2 * k :], grad[2 * k :] = self.self_net.smallest(q, ks, gate=self.self_gate)
        return d, grad

    def _env_rows(self, q, S, kept, index, links, d, grad):
        """The env rows of `_distances` into d[:2k] and grad[:2k] for a non-empty selection
        (index, links) of `_link_points`: by the kernel where it applies
        (`_env_rows_native`), else in numpy."""
        if self._env_kernel is not None:
            return self._env_rows_native(q, S, kept, index, links, d, grad)
        k = self.env_rows
        owner = np.repeat([0, 1], [len(i) for i in index])
        if self.env_net.kinematic:
            L = self.features.links(S)
            world = np.concatenate([kept[i] for i in index])
            extra = self.features.env(L, world, [len(i) for i in index])
        else:
            extra = np.concatenate([(kept[i] - self.base_pos[arm]) @ self.base_rot[arm]
                                    for arm, i in enumerate(index)])  # fmt: skip
        out, cache = self.env_net.forward(q.reshape(2, 7), extra, owner)
        out, heads = self.env_net.per_link(out)  # (P, 9); capsule heads: which head
        rows, outs, slots = [], [], []
        start = 0
        for arm, i in enumerate(index):
            if len(i) == 0:
                continue
            block = out[start : start + len(i)]  # (P_arm, 9)
            idx = np.argmin(block, axis=0)
            d_link = np.where(links[9 * arm : 9 * arm + 9],
                              block[idx, np.arange(block.shape[1])], np.inf)  # fmt: skip
            near = np.argsort(d_link, kind="stable")[:k]
            near = near[np.isfinite(d_link[near])]
            d[k * arm : k * arm + near.size] = d_link[near]
            rows.append(start + idx[near])
            outs.append(near if heads is None else heads[start + idx[near], near])
            slots.append((arm, near.size))
            start += len(i)
        rows_ = np.concatenate(rows)
        g, g_x = self.env_net.input_grad(cache, rows_, np.concatenate(outs))
        if g_x is not None:
            g = g + self.features.env_grad(S, L, world[rows_], owner[rows_], g_x)
        j = 0
        for arm, m in slots:
            grad[k * arm : k * arm + m, 7 * arm : 7 * arm + 7] = g[j : j + m]
            j += m

    @functools.cached_property
    def _env_kernel(self):
        """The env rows' kernel and the env network as it takes it (`envnet.c`'s `EnvNet`:
        the output layer zero-padded to the AVX2 loop's 8 columns), where it applies (a
        kinematic float32 silu network; else None: the numpy code)."""
        net, kernel = self.env_net, self.kernels["envnet"]
        widths = [W.shape[1] for W in net.kernels[:-1]]
        if kernel is None or not (net.kinematic and net.activation == "silu"
                                  and net.dtype == np.float32 and net.n_joints == 7
                                  and 2 <= len(net.kernels) <= 16
                                  and max(widths, default=0) <= 2048):  # fmt: skip
            return None
        c = np.ascontiguousarray
        heads = net._link_heads or (np.arange(9), np.arange(9))
        n_out = net.kernels[-1].shape[1]
        pad = -n_out % 8
        kernels = (*map(c, net.kernels[:-1]), c(np.pad(net.kernels[-1], ((0, 0), (0, pad)))))
        biases = (*map(c, net.biases[:-1]), c(np.pad(net.biases[-1], (0, pad))))
        env = (c(heads[0], np.int64), c(heads[1], np.int64), c(net.q_lo, np.float64),
               c(net.q_hi, np.float64), c(self.chain.frame_in_joint), kernels, biases)  # fmt: skip
        return kernel, env

    def _env_rows_native(self, q, S, kept, index, links, d, grad):
        """The env rows of `_distances` by the kernel (`envnet.rows`, which the step's kernel
        runs inside its step too): fills d[:2k] and grad[:2k] (the numpy code's numbers to
        float32 rounding)."""
        kernel, env = self._env_kernel
        k = self.env_rows
        world = kept[np.concatenate(index)]
        kernel.rows(env, q, S, world, len(index[0]), links.view(np.uint8), k, d[: 2 * k], grad)

    @functools.cached_property
    def _self_kernel(self):
        """The arm-arm rows' kernel, the self network's arrays it takes and the buffer of its
        float32 weights, where it applies (a pairwise kinematic float32 silu network; else
        None: the numpy code)."""
        net, kernel = self.self_net, self.kernels["selfdist"]
        if kernel is None or not (net.pairwise and net.kinematic and net.activation == "silu"
                                  and net.dtype == np.float32):  # fmt: skip
            return None
        # The weights but the pair biases (of which a step reads a few rows) in one buffer:
        # the step's kernel has it fetched into the caches while its filter runs.
        hidden_W, hidden_b = net.kernels[1:-1], net.biases[1:-1]
        weights, views = _one_buffer([*hidden_W, *hidden_b, net.kernels[0],
                                      net.kernels[-1][:, 0]])  # fmt: skip
        W, b = tuple(views[: len(hidden_W)]), tuple(views[len(hidden_W) : -2])
        W0, w_out = views[-2:]
        arrays = (np.ascontiguousarray(PAIR_KEYPOINTS, np.int64), W0,
                  np.ascontiguousarray(net._pair_bias), W, b, w_out,
                  float(net.biases[-1][0]))  # fmt: skip
        return kernel, arrays, weights

    def _self_rows_native(self, S):
        """The `self_rows` arm-arm rows (k,) and gradients (k, 14) at frames S by the kernel:
        the numpy code's numbers (`_self_evaluated`, `NumpyMLP.smallest`) to float32 rounding."""
        kernel, net, _ = self._self_kernel
        a, b = self._capsules(S)
        d, grad = np.empty(self.self_rows), np.empty((self.self_rows, 14))
        kernel.self_rows(a, b, np.ascontiguousarray(S), self.features.moved_by, self.cap_radius,
                         np.inf if self.self_margin is None else self.self_margin,
                         np.inf if self.self_gate is None else self.self_gate, self.self_rows,
                         *net, d, grad)  # fmt: skip
        return d, grad

    def _self_pairs(self, a: np.ndarray, b: np.ndarray, D: np.ndarray | None = None):
        """The pairs (ascending flat indices) a pairwise self network runs on, at the world
        capsule endpoints a, b (2, 12, 3) (D: their pair distances (144,), if known).

        With every output within m = `self_margin` of its pair's exact distance D (the pair
        labels the network learnt, `geometry.capsule_pair_distances`), a pair's output is at
        least D - m, and at least `self_rows` outputs are at most the k-th smallest D + m: a
        pair with D - m at or above that, or at or above `self_gate` (where rows are dropped
        anyway), can give no row, and is not evaluated (`PAIR_SLACK` covers the rounding of D
        against the JAX code's)."""
        if D is None:
            D = capsule_pair_distances(a, b, self.cap_radius).reshape(-1)
        m, k = self.self_margin, self.self_rows
        cutoff = np.partition(D, k - 1)[k - 1] + m
        if self.self_gate is not None:
            cutoff = min(cutoff, self.self_gate)
        return np.flatnonzero(D - m < cutoff + PAIR_SLACK)

    def _self_evaluated(self, q, x, a, b) -> np.ndarray:
        """The pairs (ascending) a pairwise self network's rows come from, at its features x
        and the world capsule endpoints a, b (2, 12, 3): of the `_self_pairs` candidates, taken
        nearest first (by exact distance D, then index) in blocks of SELF_PAIR_BLOCK, those up
        to the first block after which no candidate left can be among the `self_rows` smallest
        outputs below the gate (with every output within m = `self_margin` of its D: the next
        candidate's D - m above the k-th smallest output so far, or at the gate). Where the
        arms are close this is about half the candidates. The C kernel evaluates block by block
        and stops there; here every candidate's output is computed, and the stop found after."""
        D = capsule_pair_distances(a, b, self.cap_radius).reshape(-1)
        pairs = self._self_pairs(a, b, D)
        order = pairs[np.lexsort((pairs, D[pairs]))]
        if order.size == 0:
            return order
        out = self.self_net.forward(q[None], x[None], pairs=order)[0][0].astype(np.float64)
        gate = np.inf if self.self_gate is None else self.self_gate
        k = self.self_rows
        for end in range(SELF_PAIR_BLOCK, order.size, SELF_PAIR_BLOCK):
            kth = np.partition(out[:end], k - 1)[k - 1] if end >= k else np.inf
            nxt = D[order[end]] - self.self_margin - PAIR_SLACK
            if nxt >= gate or nxt > kth:
                return np.sort(order[:end])
        return pairs

    def _slsqp(self, h, g, A, b, lo, hi, on, q, kept, selection) -> qp.QPResult:
        """The step's problem by SciPy SLSQP from dq = 0, as the paper solved it: for the
        log barrier the nonlinear rows ln(d(q + dq) / threshold) >= 0, every evaluation
        running the networks at q + dq (cbf_qp keeps its linear rows)."""
        from scipy.optimize import minimize

        if self.method == "log_barrier_qp":
            threshold = self._thresholds[on]
            cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

            def rows(x):
                key = x.tobytes()
                if key not in cache:
                    d, grad = self._distances(q + x, kept, selection)
                    d_safe = np.maximum(np.where(np.isfinite(d), d, 1.0), self.p["d_floor"])[on]
                    cache.clear()
                    cache[key] = (np.log(d_safe / threshold), grad[on] / d_safe[:, None])
                return cache[key]

            fun, jac = (lambda x: rows(x)[0]), (lambda x: rows(x)[1])
        else:
            A_on, b_on = A[on], b[on]
            fun, jac = (lambda x: A_on @ x - b_on), (lambda x: A_on)
        cons = [{"type": "ineq", "fun": fun, "jac": jac}] if on.any() else []
        res = minimize(lambda x: 0.5 * x @ (h * x) + g @ x, np.clip(0.0, lo, hi),
                       jac=lambda x: h * x + g, bounds=list(zip(lo, hi, strict=True)),
                       constraints=cons, method="SLSQP",
                       options={"maxiter": self.slsqp_maxiter, "ftol": 1e-10})  # fmt: skip
        x = np.clip(res.x, lo, hi)
        viol = float(np.max(np.maximum(b[on] - A[on] @ x, 0.0), initial=0.0))
        status = SOLVED if res.success else MAX_ITER
        return qp.QPResult(x, np.zeros_like(b), status, int(res.nit), np.nan, viol)

    def _self_gate(self) -> float | None:
        """The distance [m] from which no arm-arm row can bind in one step.

        A row's change over the step is grad d . dq, at most G |dq|_inf with G = |grad d|_1:
        each of the 14 joints moves the witness points by at most its lever arm (on the FR3
        under 1 m each and 3.6 m summed over an arm's seven, the largest over 3,000 random
        configurations), so G < 7.3 m for the exact distance; SELF_GATE_GRAD_BOUND = 28 m
        leaves the network's gradient ~4x that. A log row (ln(d / mu) + grad d . dq / d >= 0)
        can bind only while d ln(d / mu) <= G |dq|_inf, the paper's form (ln(d / mu) +
        grad d . dq >= 0) while ln(d / mu) <= G |dq|_inf, a CBF row (grad d . dq >=
        -k (d - mu)) while k (d - mu) <= G |dq|_inf: the gate is the largest such d (0.276 m
        with the paper's mu = 0.1 m and 0.01 rad per step, log rows). None when a row is
        switched off by an activation distance below the gate anyway (nothing to save)."""
        p = self.p
        step = float(np.max(np.maximum(np.abs(p["dq_min"]), np.abs(p["dq_max"]))))
        mu, reach = float(p["mu_self"]), SELF_GATE_GRAD_BOUND * step
        if self.method == "cbf_qp":
            gate = mu + reach / float(p["cbf_k"])
        elif self.barrier == "paper":
            gate = mu * np.exp(reach)
        else:  # d ln(d / mu) = reach, increasing in d >= mu: bisection
            lo, hi = mu, mu + reach + 1.0
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if mid * np.log(mid / mu) < reach else (lo, mid)
            gate = hi
        return None if gate >= float(p["activation_self"]) else float(gate)

    @functools.cached_property
    def _thresholds(self) -> np.ndarray:
        """(R,) lambda on the env rows, mu on the arm-arm rows."""
        return self._per_row(self.p["lambda_env"], self.p["mu_self"])

    @functools.cached_property
    def _activations(self) -> np.ndarray:
        """(R,) the distances below which a row is switched on."""
        return self._per_row(self.p["activation_env"], self.p["activation_self"])

    def _per_row(self, env, self_) -> np.ndarray:
        """(R,) row-order vector: `env` on the env rows, `self_` on the arm-arm rows."""
        return np.concatenate([np.full(2 * self.env_rows, env), np.full(self.self_rows, self_)])

    @functools.cached_property
    def _no_rows(self) -> np.ndarray:
        """(R,) +inf: the row distances before any row is found."""
        return np.full(2 * self.env_rows + self.self_rows, np.inf)

    @functools.cached_property
    def _h(self) -> np.ndarray:
        """(14,) the QP's diagonal Hessian alpha + beta + 2 Q."""
        p = self.p
        return np.ascontiguousarray(np.broadcast_to(p["alpha"] + p["beta"] + 2.0 * p["q_diag"],
                                                    14), np.float64)  # fmt: skip

    @functools.cached_property
    def _box(self) -> dict[str, np.ndarray]:
        """The per-joint parameters of `_problem` as (14,) float64 arrays."""
        p = self.p
        return {name: np.ascontiguousarray(np.broadcast_to(value, 14), np.float64)
                for name, value in (("q_min", self.chain.q_min), ("q_max", self.chain.q_max),
                                    ("dq_min", p["dq_min"]), ("dq_max", p["dq_max"]),
                                    ("task_clip", p["task_clip"]))}  # fmt: skip

    def _problem(self, q, q_de, dq_task, d, grad):
        """The step's QP but h: the task term clipped (dq_task, in place), g, the box (lo, hi),
        the rows (A, b, on), and whether the inputs were finite (grad, dq_task, q_de; no NaN
        d). By the kernel where built, else in numpy (`_rows`)."""
        p, box = self.p, self._box
        if (kernel := self.kernels["problem"]) is not None and np.ndim(p["alpha"]) == 0:
            g, lo, hi, b = np.empty(14), np.empty(14), np.empty(14), np.empty(d.shape[0])
            A, on = np.empty_like(grad), np.empty(d.shape[0], bool)
            kind = 2 if self.method == "cbf_qp" else 0 if self.barrier == "log" else 1
            finite = kernel.problem(q, q_de, dq_task, d, grad, box["q_min"], box["q_max"],
                                    box["dq_min"], box["dq_max"], box["task_clip"],
                                    float(p["alpha"]), float(p["beta"]), self._thresholds,
                                    self._activations, float(p["d_floor"]), kind,
                                    float(p["cbf_k"]), g, lo, hi, A, b, on)  # fmt: skip
            return g, lo, hi, A, b, on, finite
        finite = bool(np.isfinite(grad).all() and np.isfinite(dq_task).all()
                      and np.isfinite(q_de).all() and not np.isnan(d).any())  # fmt: skip
        np.minimum(np.maximum(dq_task, -box["task_clip"], out=dq_task), box["task_clip"],
                   out=dq_task)  # fmt: skip
        g = -p["alpha"] * dq_task + p["beta"] * (q - q_de)
        lo = np.maximum(box["q_min"] - q, box["dq_min"])
        hi = np.minimum(box["q_max"] - q, box["dq_max"])
        lo, hi = np.minimum(lo, box["dq_max"]), np.maximum(hi, box["dq_min"])
        return g, lo, hi, *self._rows(d, grad), finite

    def _rows(self, d, grad):
        """Rows (A, b, on) of the method, as `control.problem.barrier_rows` / `cbf_rows`."""
        p = self.p
        threshold, activation = self._thresholds, self._activations
        finite = np.isfinite(d)
        on = finite & (d < activation)
        if self.method == "cbf_qp":
            return grad, np.where(on, -p["cbf_k"] * (d - threshold), 0.0), on
        d_safe = np.maximum(np.where(finite, d, 1.0), p["d_floor"])
        b = -np.log(d_safe / threshold)
        A = grad / d_safe[:, None] if self.barrier == "log" else grad
        return A, np.where(on, b, 0.0), on
