"""Sweep specifications: designs over `QPParams` leaves crossed with scenario seeds.

A spec names axes (any scalar `QPParams` field: lambda_env, mu_self, alpha, beta, cbf_k, ...;
per-joint fields such as q_diag take one value for all joints), a design and the scenario
seeds. Designs:
- `grid`: the Cartesian product of every axis' values (`values`, or `num` points from `low`
  to `high`, log-spaced with `log: true`);
- `points`: explicit parameter sets, the i-th value of every axis together (all axes give
  `values` of one length), e.g. a few hand-picked settings or a best set beside a reference;
- `random`, `sobol`, `lhs`: `n_samples` points in the box [low, high] (log-uniform with
  `log: true`), uniform random, scrambled Sobol or Latin hypercube (scipy.stats.qmc), seeded.
Everything is validated before anything compiles: unknown fields, empty axes, non-positive
bounds on log axes, and values that `QPParams.values` refuses (named with the axis and value).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field

import numpy as np

from gms_jax import constants as C
from gms_jax.control import METHODS, QPParams

DESIGNS = ("grid", "points", "random", "sobol", "lhs")
SCENARIOS = ("paper", "randomized")
_FIELDS = {f.name for f in dataclasses.fields(QPParams)}


@dataclass(frozen=True)
class Axis:
    """One swept parameter. Either `values`, or `low`/`high` (and `num` for a grid)."""

    name: str
    values: tuple[float, ...] | None = None
    low: float | None = None
    high: float | None = None
    num: int | None = None
    log: bool = False

    def __post_init__(self):
        where = f"sweep.axes.{self.name}"
        if self.name not in _FIELDS:
            raise ValueError(f"{where}: not a QPParams field (one of {sorted(_FIELDS)})")
        if self.values is not None:
            vals = tuple(float(v) for v in self.values)
            if not vals:
                raise ValueError(f"{where}: empty list of values")
            if self.log and min(vals) <= 0:
                raise ValueError(f"{where}: log axis needs values > 0, got {min(vals)}")
            object.__setattr__(self, "values", vals)
            return
        if self.low is None or self.high is None:
            raise ValueError(f"{where}: give `values` or both `low` and `high`")
        if not self.low <= self.high:
            raise ValueError(f"{where}: low ({self.low}) > high ({self.high})")
        if self.log and self.low <= 0:
            raise ValueError(f"{where}: log axis needs low > 0, got {self.low}")
        if self.num is not None and self.num < 1:
            raise ValueError(f"{where}: num must be >= 1, got {self.num}")

    def grid(self) -> np.ndarray:
        if self.values is not None:
            return np.asarray(self.values)
        if self.num is None:
            raise ValueError(f"sweep.axes.{self.name}: a grid axis needs `values` or `num`")
        space = np.geomspace if self.log else np.linspace
        return space(float(self.low or 0.0), float(self.high or 0.0), self.num)

    def scale(self, u: np.ndarray) -> np.ndarray:
        """Maps unit samples u in [0, 1] into the axis' box (log-uniform if log)."""
        if self.values is not None:
            idx = np.minimum((u * len(self.values)).astype(int), len(self.values) - 1)
            return np.asarray(self.values)[idx]
        lo, hi = float(self.low or 0.0), float(self.high or 0.0)
        if self.log:
            return np.exp(np.log(lo) + u * (np.log(hi) - np.log(lo)))
        return lo + u * (hi - lo)


@dataclass(frozen=True)
class SweepSpec:
    """What to run (static choices: method, mode, rows; data: axes and seeds).

    Attributes:
        axes: the swept parameters (`Axis`; dicts from a config are converted).
        design: one of DESIGNS; n_samples for the sampled designs; design_seed.
        scenario: `paper` (the same scenario for every seed: perception noise differs) or
            `randomized` (one randomised scenario per seed).
        seeds: scenario seeds per parameter set; seed0: the first.
        fixed: QPParams overrides held for the whole sweep.
        method, barrier, env_rows, self_rows: the controller (`gms_jax.control.Controller`).
        mode: `kinematic` or `physics`; control_dt, duration_s: timing.
        points_per_obstacle, ik_iters: rollout budget; noise_std [m], dropout: perception
            noise (with `paper`, the seeds differ only through it).
        chunk_size: rollouts per compiled call (None: derived from the device memory).
    """

    axes: tuple[Axis, ...]
    design: str = "grid"
    n_samples: int = 0
    design_seed: int = 0
    scenario: str = "paper"
    seeds: int = 4
    seed0: int = 0
    fixed: dict = field(default_factory=dict)
    method: str = "log_barrier_qp"
    barrier: str = "log"
    env_rows: int = C.ENV_ROWS
    self_rows: int = C.SELF_ROWS
    mode: str = "kinematic"
    control_dt: float = 0.025
    duration_s: float = 18.0
    points_per_obstacle: int = 128
    ik_iters: int = 5
    noise_std: float = 0.0
    dropout: float = 0.0
    chunk_size: int | None = None

    def __post_init__(self):
        axes = tuple(a if isinstance(a, Axis) else Axis(**a) for a in self.axes)
        if not axes:
            raise ValueError("sweep.axes: at least one axis")
        names = [a.name for a in axes]
        if len(set(names)) != len(names):
            raise ValueError(f"sweep.axes: repeated axis in {names}")
        object.__setattr__(self, "axes", axes)
        if self.design not in DESIGNS:
            raise ValueError(f"sweep.design must be one of {DESIGNS}, got {self.design!r}")
        if self.design == "points":
            lengths = {a.name: None if a.values is None else len(a.values) for a in axes}
            if None in lengths.values() or len(set(lengths.values())) != 1:
                raise ValueError("sweep.axes: design 'points' needs `values` of one length on "
                                 f"every axis, got {lengths}")  # fmt: skip
        elif self.design != "grid" and self.n_samples < 1:
            raise ValueError(f"sweep.n_samples must be >= 1 for design {self.design!r}")
        if self.scenario not in SCENARIOS:
            raise ValueError(f"sweep.scenario must be one of {SCENARIOS}, got {self.scenario!r}")
        if self.method not in METHODS:
            raise ValueError(f"sweep.method must be one of {METHODS}, got {self.method!r}")
        if self.seeds < 1:
            raise ValueError(f"sweep.seeds must be >= 1, got {self.seeds}")
        if self.chunk_size is not None and self.chunk_size < 1:
            raise ValueError(f"sweep.chunk_size must be >= 1, got {self.chunk_size}")
        unknown = set(self.fixed) - _FIELDS
        if unknown:
            raise ValueError(f"sweep.fixed: unknown QPParams field(s) {sorted(unknown)}")
        overlap = set(self.fixed) & set(names)
        if overlap:
            raise ValueError(f"sweep.fixed and sweep.axes both set {sorted(overlap)}")
        self.parameter_sets()  # validates every value

    def parameter_sets(self) -> dict[str, np.ndarray]:
        """{axis name: (P,) values}, one entry per parameter set, validated by QPParams."""
        if self.design == "grid":
            mesh = np.meshgrid(*[a.grid() for a in self.axes], indexing="ij")
            sets = {a.name: m.ravel() for a, m in zip(self.axes, mesh, strict=True)}
        elif self.design == "points":
            sets = {a.name: np.asarray(a.values) for a in self.axes}
        else:
            u = unit_samples(self.design, self.n_samples, len(self.axes), self.design_seed)
            sets = {a.name: a.scale(u[:, i]) for i, a in enumerate(self.axes)}
        for name, vals in sets.items():
            for v in np.unique(vals):
                try:
                    QPParams.values(**{**self.fixed, name: float(v)})
                except ValueError as e:
                    raise ValueError(f"sweep.axes.{name} = {v}: {e}") from e
        return sets

    @property
    def n_sets(self) -> int:
        return len(next(iter(self.parameter_sets().values())))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["axes"] = [dataclasses.asdict(a) for a in self.axes]
        return d

    def digest(self) -> str:
        """SHA-256 of the spec (chunks of a different spec are never mixed in)."""
        text = json.dumps(self.to_dict(), sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()

    def program_digest(self) -> str:
        """SHA-256 of the fields the compiled rollout depends on (not the parameter values,
        seeds or design, which are its inputs): specs that share it share one executable."""
        d = self.to_dict()
        text = json.dumps({k: d[k] for k in PROGRAM_FIELDS}, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()


PROGRAM_FIELDS = (  # the SweepSpec fields the compiled rollout depends on
    "scenario", "method", "barrier", "env_rows", "self_rows", "mode", "control_dt", "duration_s",
    "points_per_obstacle", "ik_iters", "noise_std", "dropout",
)  # fmt: skip


def unit_samples(design: str, n: int, dims: int, seed: int) -> np.ndarray:
    """(n, dims) points in [0, 1) of a sampled design."""
    from scipy.stats import qmc

    if design == "random":
        return np.random.default_rng(seed).uniform(size=(n, dims))
    if design == "sobol":
        return qmc.Sobol(d=dims, scramble=True, seed=seed).random(n)
    if design == "lhs":
        return qmc.LatinHypercube(d=dims, seed=seed).random(n)
    raise ValueError(f"not a sampled design: {design!r}")
