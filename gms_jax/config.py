"""Typed experiment configs, registered in hydra's ConfigStore.

The entry points in `experiments/` convert the hydra config to these dataclasses once
(`from_hydra`); library code never sees OmegaConf. Each dataclass validates itself on
construction and names the offending field.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gms_jax import constants as C
from gms_jax.checks import require

_DTYPES = ("float32", "float64")


@dataclass
class RobotConfig:
    """Which dual-arm model to load.

    Attributes:
        mjcf: path of the dual-arm MJCF; a relative path is taken from the project root.
        right_base: optional 4x4 transform left-base <- right-base (None: the MJCF's, i.e. the
            paper's).
        dtype: float dtype of kinematics and distances.
    """

    mjcf: str = "assets/fr3/dual_fr3.xml"
    right_base: list[list[float]] | None = None
    dtype: str = "float32"

    @property
    def mjcf_path(self) -> Path:
        path = Path(self.mjcf)
        return path if path.is_absolute() else C.PROJECT_ROOT / path

    def __post_init__(self):
        if not self.mjcf_path.is_file():
            raise ValueError(f"robot.mjcf: no such file {self.mjcf_path}")
        if self.dtype not in _DTYPES:
            raise ValueError(f"robot.dtype must be one of {_DTYPES}, got {self.dtype!r}")
        if self.right_base is not None and np.shape(self.right_base) != (4, 4):
            raise ValueError(f"robot.right_base must be 4x4, got shape {np.shape(self.right_base)}")


@dataclass
class GeometryStageConfig:
    """The pipeline's robot + exact-distance stage.

    Attributes:
        n_random: random configurations evaluated in one batch.
        n_points: points of the random cloud for the batched d_env.
        sphere_points: points sampled on each obstacle sphere for the start configuration.
    """

    n_random: int = 256
    n_points: int = 512
    sphere_points: int = 64

    def __post_init__(self):
        require("geometry", ">= 1", n_random=self.n_random, n_points=self.n_points,
                sphere_points=self.sphere_points)  # fmt: skip


@dataclass
class FilterStageConfig:
    """The pipeline's safety-filter stage: an obstacle inside lambda at the start pose.

    Attributes:
        obstacle_below_tcp: sphere centre distance under the left TCP [m].
        n_points: points sampled on the sphere.
        n_steps: kinematic control steps.
        recover_within: steps within which the paper's QP must lift d_env above lambda.
        variants: which controllers to step (`gms_jax.pipeline.filter_stage.VARIANTS`); the
            paper's row and `unfiltered` carry the stage's checks.
    """

    obstacle_below_tcp: float = 0.10
    variants: list[str] = field(
        default_factory=lambda: [
            "log_barrier_qp (paper row)",
            "log_barrier_qp (log row)",
            "cbf_qp",
            "dawn_ik",
            "unfiltered",
        ]
    )
    n_points: int = 64
    n_steps: int = 25
    recover_within: int = 10

    def __post_init__(self):
        require("filter", "> 0", obstacle_below_tcp=self.obstacle_below_tcp)
        require("filter", ">= 1", n_points=self.n_points, n_steps=self.n_steps,
                recover_within=self.recover_within)  # fmt: skip


DISTANCES = ("exact", "learned", "both")
CHUNK_CPU = 64  # compare.chunk on a CPU: a saved chunk and a progress step every few minutes


def _cpu_sweep() -> dict[str, Any]:
    return {
        "design": "grid",
        "axes": [
            {"name": "lambda_env", "values": [0.06, 0.1]},
            {"name": "alpha", "values": [1.0, 5.0]},
        ],
        "scenario": "randomized",
        "seeds": 2,
        "duration_s": 3.0,
        "points_per_obstacle": 32,
    }


@dataclass
class SweepStageConfig:
    """Pipeline stage: a CPU-sized parameter sweep and its report (`gms_jax.sweep`).

    Attributes:
        spec: a `SweepSpec` as a mapping (as in `configs/sweep/*.yaml`).
        held_out: held-out seeds on which the best set is re-evaluated.
    """

    spec: dict[str, Any] = field(default_factory=_cpu_sweep)
    held_out: int = 4

    def __post_init__(self):
        from gms_jax.sweep import SweepSpec

        if self.held_out < 1:
            raise ValueError(f"sweep.held_out must be >= 1, got {self.held_out}")
        SweepSpec(**self.spec)  # validates the specification before anything compiles


@dataclass
class DistanceStageConfig:
    """Pipeline stage: train and evaluate both distance networks (CPU-sized by default).

    Attributes:
        hidden: hidden widths of both networks.
        features: their input features (`gms_jax.distance.nets.FEATURES`).
        steps: optimiser steps per network.
        env_batch: configurations per env step (each with 1,320 points).
        self_batch: configurations per self step.
        eval_env, eval_self: held-out set sizes (configurations / samples).
        self_data_reuse: the self network's `TrainConfig.data_reuse` (its labels are most of
            its step on a CPU; the env network draws fresh batches).
        pair_heads, capsule_heads: `NetConfig`'s output heads (self: one per capsule pair;
            env: one per capsule), as `train_distance.py`'s CPU profile has them
            (configs/net/*.yaml, configs/train/cpu.yaml).
        pairwise: the self network as one MLP (`hidden`) shared by the capsule pairs
            (`NetConfig.pairwise`; needs `pair_heads` and kinematic features).
        self_nearest_weight: the self network's `TrainConfig.nearest_weight` (extra loss weight
            on the capsule pairs near each sample's minimum; needs `pair_heads`).
    """

    hidden: list[int] = field(default_factory=lambda: [64, 64])
    features: str = "kinematic"
    pair_heads: bool = True
    capsule_heads: bool = False
    pairwise: bool = True
    steps: int = 600
    env_batch: int = 4
    self_batch: int = 256
    eval_env: int = 16
    eval_self: int = 5000
    self_data_reuse: int = 4
    self_nearest_weight: float = 1024.0

    def __post_init__(self):
        require("distance", ">= 1", steps=self.steps, env_batch=self.env_batch,
                self_batch=self.self_batch, eval_env=self.eval_env, eval_self=self.eval_self,
                self_data_reuse=self.self_data_reuse)  # fmt: skip
        if not self.self_nearest_weight >= 0:
            raise ValueError(
                f"distance.self_nearest_weight must be >= 0, got {self.self_nearest_weight}"
            )
        if self.self_nearest_weight > 0 and not self.pair_heads:
            raise ValueError("distance.self_nearest_weight weighs the self network's capsule "
                             "pairs: it needs distance.pair_heads (or set it to 0)")  # fmt: skip
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"distance.hidden must be widths >= 1, got {self.hidden}")
        from gms_jax.distance.nets import FEATURES

        if self.features not in FEATURES:
            raise ValueError(f"distance.features must be one of {FEATURES}, got {self.features!r}")
        if self.pairwise and not (self.pair_heads and self.features == "kinematic"):
            raise ValueError(
                "distance.pairwise needs distance.pair_heads and "
                "distance.features=kinematic (it reads each pair's keypoints)"
            )


@dataclass
class ExportStageConfig:
    """Pipeline stage: export the stage's networks and the sweep's best parameters to a bundle
    and run it in the real-time loop (C MuJoCo, wall clock, the paper scenario).

    Attributes:
        duration_s: scenario time of the 40 Hz run [s].
        fast_rate_hz, fast_duration_s: a second, short run at this rate whose deadline misses
            are reported (the 1 kHz capability check).
        candidates: env network candidates per link (`realtime.Controller`); `bundle`: the
            bundle's own setting.
    """

    duration_s: float = 6.0
    fast_rate_hz: float = 1000.0
    fast_duration_s: float = 1.0
    candidates: int | str = "bundle"

    def __post_init__(self):
        require("export", "> 0", duration_s=self.duration_s, fast_rate_hz=self.fast_rate_hz,
                fast_duration_s=self.fast_duration_s)  # fmt: skip
        if self.candidates != "bundle" and not (
            isinstance(self.candidates, int) and self.candidates >= 1
        ):
            raise ValueError(f"export.candidates must be 'bundle' or >= 1, got {self.candidates!r}")


@dataclass
class CompareConfig:
    """Table I (`experiments/compare.py`).

    Attributes:
        methods: controllers to compare (`gms_jax.control.METHODS`).
        n_random: randomised scenarios (1,000 or more on a GPU).
        mode: `kinematic` or `physics` (`gms_jax.sim.SimConfig`).
        control_dt, physics_dt: control period and MuJoCo timestep [s].
        duration_s: rollout length [s] (the paper's 18 s).
        tracking: physics-mode servo model (`gms_jax.sim.SimConfig.tracking`).
        barrier: `paper` or `log` barrier row (`gms_jax.control.problem.barrier_rows`).
        env_rows, self_rows: constraint rows per arm / arm-arm (`Controller.env_rows`); every
            method gets the same rows. The default (log rows, 3 + 4 rows) is gms_jax's
            formulation; barrier=paper env_rows=1 self_rows=1 is the paper's literal one.
        paper_form: also run the paper's QP in its literal form (barrier `paper`, one row per
            constraint) as the extra method `log_barrier_qp[paper]`.
        opposed_rows: with exact distances, every method's gms_jax rows also hold each env
            row's capsule off its nearest cloud point on the other side
            (`Controller.opposed_rows`); `log_barrier_qp[paper]` and the `@learned` entries
            keep one row per capsule (link).
        points_per_obstacle, ik_iters: perception and IK budget per step.
        distance: `exact` (capsule geometry), `learned` (the networks of env_checkpoint and
            self_checkpoint) or `both` (every method with each; learned rows are suffixed
            `@learned`, side by side with the exact ones).
        env_checkpoint, self_checkpoint: checkpoint directories of the learned networks.
        rerun: write one .rrd per method of the `paper` rollout (needs rerun-sdk).
        chunk: randomised rollouts per compiled call (`sim.evaluate`); each finished chunk is
            saved, so a stopped run loses at most one, and the progress bar moves per chunk.
            None: all at once on an accelerator (the fastest), CHUNK_CPU on a CPU.
        randomized: keyword overrides of `gms_jax.sim.randomized_scenario` for the randomised
            scenarios, e.g. {obstacles: targets} or {orbit_speed_range: [0.3, 1.0]}.
        settle_s: the `paper` table also gives the mean position error over the steps at
            t >= settle_s [s] (`mean_pos_error_settled`; the arms start at the home pose, about
            0.3 m from their ellipses, and the approach weighs heavily in the whole run's
            mean; None for a run no longer than settle_s). Only the table reads it: a stopped
            run resumes with another value.
        params: `QPParams` overrides for every method (e.g. {alpha: 1.0, beta: 5.0}); {} is
            the paper's text setting with the reference code's clamps (`QPParams.create`).
            Per-period fields (task_clip, dq_min, dq_max) are in rad per control period.
        params_file: a JSON file of `QPParams` fields (a sweep's best_params.json), applied
            before `params`; None: none.
    """

    methods: list[str] = field(
        default_factory=lambda: [
            "log_barrier_qp",
            "cbf_qp",
            "dawn_ik",
            "collision_ik",
            "unfiltered",
        ]
    )
    n_random: int = 16
    seed: int = 0
    mode: str = "kinematic"
    control_dt: float = 0.025
    physics_dt: float = 0.005
    duration_s: float = 18.0
    tracking: str = "interpolated"
    barrier: str = "log"
    env_rows: int = C.ENV_ROWS
    self_rows: int = C.SELF_ROWS
    paper_form: bool = True
    opposed_rows: bool = False
    points_per_obstacle: int = 128
    ik_iters: int = 5
    distance: str = "exact"
    env_checkpoint: str | None = None
    self_checkpoint: str | None = None
    rerun: bool = True
    chunk: int | None = None
    randomized: dict[str, Any] = field(default_factory=dict)
    settle_s: float = 2.0
    params: dict[str, Any] = field(default_factory=dict)
    params_file: str | None = None

    def __post_init__(self):
        from gms_jax.control import BARRIERS, METHODS, QPParams
        from gms_jax.sim.scenario import RANDOMIZED_OPTIONS

        unknown = [m for m in self.methods if m not in METHODS]
        if unknown or not self.methods:
            raise ValueError(
                f"compare.methods must be a non-empty subset of {METHODS}, got {unknown}"
            )
        if self.barrier not in BARRIERS:
            raise ValueError(f"compare.barrier must be one of {BARRIERS}, got {self.barrier!r}")
        require("compare", ">= 1", n_random=self.n_random, env_rows=self.env_rows,
                self_rows=self.self_rows)  # fmt: skip
        require("compare", "> 0", duration_s=self.duration_s)
        if self.chunk is not None and self.chunk < 1:
            raise ValueError(f"compare.chunk must be null or >= 1, got {self.chunk}")
        if not self.settle_s >= 0.0:
            raise ValueError(f"compare.settle_s must be >= 0 s, got {self.settle_s}")
        if self.distance not in DISTANCES:
            raise ValueError(f"compare.distance must be one of {DISTANCES}, got {self.distance!r}")
        if self.distance != "exact" and not (self.env_checkpoint and self.self_checkpoint):
            raise ValueError(
                f"compare.distance={self.distance} needs compare.env_checkpoint and "
                "compare.self_checkpoint (directories written by experiments/train_distance.py)"
            )
        unknown = sorted(set(self.randomized) - set(RANDOMIZED_OPTIONS))
        if unknown:
            raise ValueError(f"compare.randomized: unknown option(s) {unknown}; options are "
                             f"{sorted(RANDOMIZED_OPTIONS)}")  # fmt: skip
        if self.params_file is not None and not Path(self.params_file).is_file():
            raise ValueError(f"compare.params_file: no such file {self.params_file}")
        values = self.params_kwargs()
        try:
            QPParams.values(**values)
        except ValueError as e:
            where = "params_file / params" if self.params_file else "params"
            raise ValueError(f"compare.{where}: {e}") from None
        self.sim_config()

    def params_kwargs(self) -> dict[str, Any]:
        """The `QPParams.create` keyword arguments of `params_file` then `params` (lists become
        arrays)."""
        values: dict[str, Any] = {}
        if self.params_file is not None:
            try:
                values = json.loads(Path(self.params_file).read_text())
            except json.JSONDecodeError as e:
                raise ValueError(
                    f"compare.params_file: {self.params_file} is not JSON: {e}"
                ) from None
            if not isinstance(values, dict):
                raise ValueError(f"compare.params_file: {self.params_file} holds no mapping")
        values = values | dict(self.params)
        return {k: np.asarray(v, np.float64) if isinstance(v, list | tuple) else v
                for k, v in values.items()}  # fmt: skip

    def randomized_kwargs(self) -> dict[str, Any]:
        """`randomized` as keyword arguments (lists become the (min, max) tuples)."""
        return {k: tuple(v) if isinstance(v, list | tuple) else v
                for k, v in dict(self.randomized).items()}  # fmt: skip

    def sim_config(self):
        """The `SimConfig` of this comparison (validated)."""
        from gms_jax.sim.scene import SimConfig

        return SimConfig(
            mode=self.mode,
            control_dt=self.control_dt,
            physics_dt=self.physics_dt,
            tracking=self.tracking,
        )


@dataclass
class PipelineConfig:
    """The main job: every capability's stage, CPU-sized by default."""

    robot: RobotConfig = field(default_factory=RobotConfig)
    geometry: GeometryStageConfig = field(default_factory=GeometryStageConfig)
    filter: FilterStageConfig = field(default_factory=FilterStageConfig)
    distance: DistanceStageConfig = field(default_factory=DistanceStageConfig)
    sweep: SweepStageConfig = field(default_factory=SweepStageConfig)
    compare: CompareConfig = field(default_factory=lambda: CompareConfig(n_random=2, rerun=False))
    export: ExportStageConfig = field(default_factory=ExportStageConfig)
    seed: int = 0
    profile: str = "cpu"


def from_dict(cls, data: dict[str, Any]):
    """Builds dataclass `cls` from a plain nested dict, recursing into dataclass fields.

    Unknown keys raise a ValueError naming them (a typo in an override must not pass silently).
    """
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(names)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s): {sorted(unknown)}")
    kwargs = {}
    for key, value in data.items():
        ftype = names[key].type
        sub = _DATACLASSES.get(ftype if isinstance(ftype, str) else getattr(ftype, "__name__", ""))
        kwargs[key] = (
            from_dict(sub, value) if sub is not None and isinstance(value, dict) else value
        )
    return cls(**kwargs)


@contextlib.contextmanager
def config_errors(where: str = "") -> Iterator[None]:
    """For the experiments' entry points, around building their configs: a config refused
    (a ValueError of its checks, or a TypeError for a field the dataclass lacks) ends the
    program with one line, `config error: [where: ]<the message>`, instead of a traceback."""
    try:
        yield
    except (TypeError, ValueError) as e:
        raise SystemExit(f"config error: {where}{': ' if where else ''}{e}") from None


def from_hydra(cls, cfg) -> Any:
    """Converts a hydra/OmegaConf config into dataclass `cls` (resolving interpolations), for
    the experiments' entry points: a refused config ends the program (`config_errors`)."""
    from omegaconf import OmegaConf

    data = OmegaConf.to_container(cfg, resolve=True)
    with config_errors():
        if not isinstance(data, dict):
            raise ValueError(f"expected a mapping config, got {type(data).__name__}")
        data.pop("hydra", None)
        return from_dict(cls, {str(k): v for k, v in data.items()})


_DATACLASSES = {
    c.__name__: c
    for c in (
        RobotConfig,
        GeometryStageConfig,
        FilterStageConfig,
        DistanceStageConfig,
        SweepStageConfig,
        ExportStageConfig,
        CompareConfig,
        PipelineConfig,
    )
}


def register_configs() -> None:
    """Registers the schemas in hydra's ConfigStore (so YAML is checked against them)."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(name="pipeline_schema", node=PipelineConfig)
    cs.store(name="compare_schema", node=CompareConfig)
    cs.store(group="robot", name="robot_schema", node=RobotConfig)
