"""Batched evaluation of controllers on scenarios: the engine of Table I (`experiments/compare.py`).

Rollouts are vmapped over scenarios (one compiled function per method and shape); per-rollout
metrics come back to the host as numpy. Diverged rollouts are flagged, never averaged in.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from gms_jax.control import Controller, Observation, QPParams
from gms_jax.sim.metrics import summary
from gms_jax.sim.rollout import (
    DEFAULT_ROLLOUT,
    RolloutConfig,
    StepRecord,
    rollout,
    vmap_rollouts,
)
from gms_jax.sim.scenario import Scenario, obstacles_at, targets_at
from gms_jax.sim.scene import Scene


def evaluate(
    scene: Scene,
    controller: Controller,
    params: QPParams,
    scenarios: Scenario,
    keys: jax.Array,
    n_steps: int,
    cfg: RolloutConfig = DEFAULT_ROLLOUT,
    *,
    chunk: int | None = None,
    done: dict[str, np.ndarray] | None = None,
    on_chunk: Callable[[dict[str, np.ndarray]], None] | None = None,
) -> dict[str, np.ndarray]:
    """Per-rollout metrics (`metrics.summary`) of a batch of scenarios (leading axis B).

    Args:
        chunk: rollouts per compiled call (None: all B at once). The last chunk is filled up
            with copies of the last scenario, so one shape compiles.
        done: the metrics of the first rollouts, from an interrupted run; they are not rerun.
        on_chunk: called with the metrics of every rollout so far after each chunk (progress
            bars, partial saves).
    """
    run = jax.jit(vmap_rollouts(
        lambda s, k: summary(rollout(scene, controller, params, s, k, n_steps, cfg)[1]), scene
    ))  # fmt: skip
    n = keys.shape[0]
    size = n if chunk is None else min(int(chunk), n)
    if size < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    out = done
    start = 0 if done is None else len(next(iter(done.values())))
    for lo in range(start, n, size):
        idx = np.minimum(np.arange(lo, lo + size), n - 1)
        part = run(jax.tree.map(lambda x, i=idx: x[i], scenarios), keys[idx])
        part = {k: np.asarray(v)[: n - lo] for k, v in part.items()}
        out = part if out is None else {k: np.concatenate([out[k], part[k]]) for k in part}
        if on_chunk is not None:
            on_chunk(out)
    assert out is not None
    return out


def trace(
    scene: Scene,
    controller: Controller,
    params: QPParams,
    scenario: Scenario,
    key: jax.Array,
    n_steps: int,
    cfg: RolloutConfig = DEFAULT_ROLLOUT,
) -> tuple[StepRecord, dict[str, np.ndarray]]:
    """One recorded rollout (per-step records) and its metrics, for figures and recordings."""
    cfg = RolloutConfig(**{**cfg.__dict__, "record": True})
    rec, m = jax.jit(lambda k: rollout(scene, controller, params, scenario, k, n_steps, cfg))(key)
    return jax.tree.map(np.asarray, rec), {k: np.asarray(v) for k, v in summary(m).items()}


def step_wall_time_us(
    controller: Controller, params: QPParams, record: StepRecord, n: int = 200
) -> dict[str, float]:
    """Wall time of one jitted controller step for one robot, measured outside jit on the
    observations of a recorded rollout (the paper's "opt cost time"): p50 / p99 [us]."""
    step = jax.jit(controller.step)
    state = controller.init()
    steps = record.q.shape[0]
    obs = [
        Observation(q=jnp.asarray(record.q[k]), q_de=jnp.asarray(record.q[k]),
                    target_pos=jnp.asarray(record.target[k]),
                    target_rot=jnp.asarray(np.broadcast_to(np.eye(3), (2, 3, 3))),
                    points=jnp.asarray(record.points[k]), mask=jnp.asarray(record.mask[k]))
        for k in np.linspace(0, steps - 1, min(n, steps)).astype(int)
    ]  # fmt: skip
    jax.block_until_ready(step(params, state, obs[0]))
    times = []
    for o in obs:
        t0 = time.perf_counter()
        jax.block_until_ready(step(params, state, o))
        times.append((time.perf_counter() - t0) * 1e6)
    return {"p50_us": float(np.percentile(times, 50)), "p99_us": float(np.percentile(times, 99))}


def mean_ci(values: np.ndarray, level: float = 0.95) -> tuple[float, float, float]:
    """Mean and Student-t confidence interval of finite values (nan if none)."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return (np.nan, np.nan, np.nan)
    m = float(v.mean())
    if v.size < 2:
        return (m, m, m)
    half = float(stats.t.ppf(0.5 + level / 2, v.size - 1) * v.std(ddof=1) / np.sqrt(v.size))
    return (m, m - half, m + half)


def rate_ci(successes: np.ndarray, level: float = 0.95) -> tuple[float, float, float]:
    """Proportion and Wilson score interval of a boolean array."""
    s = np.asarray(successes, bool)
    n = s.size
    if n == 0:
        return (np.nan, np.nan, np.nan)
    p = s.mean()
    z = stats.norm.ppf(0.5 + level / 2)
    centre = (p + z**2 / (2 * n)) / (1 + z**2 / n)
    half = z * np.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / (1 + z**2 / n)
    return (float(p), float(centre - half), float(centre + half))


def obstacle_tracks(scenario: Scenario, times: np.ndarray) -> np.ndarray:
    """(T, 4, 3) obstacle centres of an unbatched scenario at the given times [m]."""
    return np.asarray(jax.vmap(lambda t: obstacles_at(scenario, t)[0])(jnp.asarray(times)))


def target_tracks(scenario: Scenario, times: np.ndarray) -> np.ndarray:
    """(T, 2, 3) TCP targets of an unbatched scenario at the given times [m]."""
    return np.asarray(jax.vmap(lambda t: targets_at(scenario, t)[0])(jnp.asarray(times)))
