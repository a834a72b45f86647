"""`QPParams`: every number a sweep may vary, as pytree leaves (so a sweep is a vmap axis).

One flat dataclass serves the paper's filter and its baselines; each method reads its fields
(listed per group below). Build with `QPParams.create(...)`, which validates concrete values
and names the offending field; traced values (inside jit/vmap) are not re-checked.
`QPParams.values(...)` gives the same fields, checked, as numpy arrays without touching JAX
(for config validation).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gms_jax import constants as C

_N = C.N_JOINTS


@struct.dataclass
class QPParams:
    """Parameters of the safety filter and its baselines. Scalars are () arrays, per-joint
    fields (14,). Units: distances [m]; joint increments [rad per control period].

    Objective (paper Eq. 4), all methods:
        alpha: weight of the task term 1/2 |dq - J+ v_de|^2 (> 0).
        beta: weight of the joint term 1/2 |dq + q_c - q_de|^2 (>= 0).
        q_diag: (14,) diagonal of Q in dq^T Q dq (>= 0).
    Task velocity:
        task_gain: v_de = task_gain * (TCP target - TCP) per period, position and rotation
            (rotation as the axis-angle error) [1/period] (>= 0).
        task_clip: elementwise clip of J+ v_de [rad] (> 0; the reference code's 0.01).
        pinv_damping: damping of J+ = J^T (J J^T + damping^2 I)^-1 [m] (>= 0).
    Limits (per control period):
        dq_min, dq_max: (14,) bounds zeta on dq [rad] (dq_min < 0 < dq_max).
    Log-barrier rows (paper Eq. 5), `log_barrier_qp`:
        lambda_env: obstacle threshold [m] (> 0).  mu_self: arm-arm threshold [m] (> 0).
        activation_env, activation_self: a row is on only while d < activation [m]; +inf
            (default) keeps rows always on, lambda/mu gives the paper's real-robot mode.
        d_floor: distances below this are clamped before the log [m] (> 0).
    Baselines:
        cbf_k: class-K gain of `cbf_qp`, b(k+1) >= (1 - K) b(k) (0 < K <= 1).
        dawn_weight, dawn_eps: `dawn_ik` penalty weight / d^2 below eps [m].
        groove_c, groove_r, groove_eps: `collision_ik` groove loss width, quartic weight and
            threshold [m]; groove_weight scales the loss against the objective.
        penalty_lr: step size of the penalty baselines' fixed-budget optimiser.
    """

    alpha: jax.Array
    beta: jax.Array
    q_diag: jax.Array
    task_gain: jax.Array
    task_clip: jax.Array
    pinv_damping: jax.Array
    dq_min: jax.Array
    dq_max: jax.Array
    lambda_env: jax.Array
    mu_self: jax.Array
    activation_env: jax.Array
    activation_self: jax.Array
    d_floor: jax.Array
    cbf_k: jax.Array
    dawn_weight: jax.Array
    dawn_eps: jax.Array
    groove_c: jax.Array
    groove_r: jax.Array
    groove_eps: jax.Array
    groove_weight: jax.Array
    penalty_lr: jax.Array

    @classmethod
    def values(cls, **overrides) -> dict[str, np.ndarray]:
        """The fields of `create(**overrides)` as validated float64 numpy arrays, without
        JAX: a config checks its parameters at import without starting a backend."""
        unknown = set(overrides) - set(_DEFAULTS)
        if unknown:
            raise ValueError(f"unknown QPParams field(s): {sorted(unknown)}")
        arrays = {}
        for name, value in (_DEFAULTS | overrides).items():
            arr = np.asarray(value, dtype=np.float64)
            want = (_N,) if name in _PER_JOINT else ()
            if arr.shape != want:
                if name in _PER_JOINT and arr.shape == ():
                    arr = np.full(_N, float(arr))
                else:
                    raise ValueError(f"QPParams.{name} must have shape {want}, got {arr.shape}")
            arrays[name] = arr
        _check(arrays)
        return arrays

    @classmethod
    def create(cls, dtype=None, **overrides) -> QPParams:
        """The paper's text setting (lambda = mu = 0.1 m, alpha = 5, beta = 1, Q = I), with
        the reference code's per-step clamps (0.01 rad), then `overrides`; validated."""
        arrays = cls.values(**overrides)
        dtype = dtype or jnp.asarray(0.0).dtype
        # checked again in `dtype` (a value valid in float64 may round to an invalid one)
        return cls(**{k: jnp.asarray(v, dtype) for k, v in arrays.items()}).validate()

    def validate(self) -> QPParams:
        """Raises ValueError naming the first invalid field (concrete values only)."""
        leaves = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        if not any(isinstance(v, jax.core.Tracer) for v in leaves.values()):
            _check({k: np.asarray(x, np.float64) for k, x in leaves.items()})
        return self


_PER_JOINT = ("q_diag", "dq_min", "dq_max")
_DEFAULTS = {
    "alpha": 5.0,
    "beta": 1.0,
    "q_diag": np.ones(_N),
    "task_gain": 1.0,
    "task_clip": 0.01,
    "pinv_damping": 0.01,
    "dq_min": -0.01 * np.ones(_N),
    "dq_max": 0.01 * np.ones(_N),
    "lambda_env": 0.1,
    "mu_self": 0.1,
    "activation_env": np.inf,
    "activation_self": np.inf,
    "d_floor": 1e-4,
    "cbf_k": 0.9,
    "dawn_weight": 100.0,
    "dawn_eps": 0.1,
    "groove_c": 2.5,
    "groove_r": 0.01,
    "groove_eps": 0.1,
    "groove_weight": 1.0,
    "penalty_lr": 0.5,
}


def _check(v: dict[str, np.ndarray]) -> None:
    """Raises ValueError naming the first field of `v` (float64 arrays) out of its range."""
    for name, arr in v.items():
        if np.any(np.isnan(arr)):
            raise ValueError(f"QPParams.{name} is NaN")
    rules = [
        ("alpha", v["alpha"] > 0, "> 0"),
        ("beta", v["beta"] >= 0, ">= 0"),
        ("q_diag", np.all(v["q_diag"] >= 0), ">= 0"),
        ("task_gain", v["task_gain"] >= 0, ">= 0"),
        ("task_clip", v["task_clip"] > 0, "> 0"),
        ("pinv_damping", v["pinv_damping"] >= 0, ">= 0"),
        ("dq_min", np.all(v["dq_min"] < 0), "< 0 (hold must be feasible)"),
        ("dq_max", np.all(v["dq_max"] > 0), "> 0 (hold must be feasible)"),
        ("lambda_env", v["lambda_env"] > 0, "> 0"),
        ("mu_self", v["mu_self"] > 0, "> 0"),
        ("activation_env", v["activation_env"] > 0, "> 0"),
        ("activation_self", v["activation_self"] > 0, "> 0"),
        ("d_floor", v["d_floor"] > 0, "> 0"),
        ("cbf_k", (v["cbf_k"] > 0) & (v["cbf_k"] <= 1), "in (0, 1]"),
        ("dawn_weight", v["dawn_weight"] >= 0, ">= 0"),
        ("dawn_eps", v["dawn_eps"] > 0, "> 0"),
        ("groove_c", v["groove_c"] > 0, "> 0"),
        ("groove_r", v["groove_r"] >= 0, ">= 0"),
        ("groove_eps", v["groove_eps"] > 0, "> 0"),
        ("groove_weight", v["groove_weight"] >= 0, ">= 0"),
        ("penalty_lr", v["penalty_lr"] > 0, "> 0"),
    ]
    for name, ok, rule in rules:
        if not np.all(np.asarray(ok)):
            raise ValueError(f"QPParams.{name} must be {rule}, got {v[name]}")
