"""The configs' number checks name the field and the value they refuse."""

import math

import pytest

from gms_jax.checks import require
from gms_jax.distance.data import EnvSampling, SelfSampling
from gms_jax.distance.train import TrainConfig
from gms_jax.export.bundle import ExportConfig
from gms_jax.sim.rollout import RolloutConfig
from gms_jax.sim.scene import SimConfig
from gms_jax.sweep.tune import TuneConfig


def test_require_names_the_first_value_that_breaks_the_rule():
    require("x", "> 0", a=1e-9, b=3)
    require("x", ">= 0", a=0.0)
    with pytest.raises(ValueError, match=r"^x\.b must be >= 1, got 0$"):
        require("x", ">= 1", a=1, b=0, c=-1)
    with pytest.raises(ValueError, match=r"^x\.a must be >= 0, got nan$"):
        require("x", ">= 0", a=math.nan)
    with pytest.raises(KeyError):
        require("x", "< 0", a=-1)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: SimConfig(physics_dt=-0.005), r"sim\.physics_dt must be > 0, got -0\.005"),
        (lambda: SimConfig(ls_iterations=0), r"sim\.ls_iterations must be >= 1, got 0"),
        (lambda: RolloutConfig(ik_iters=0), r"rollout\.ik_iters must be >= 1, got 0"),
        (lambda: RolloutConfig(dropout=1.0), r"rollout\.dropout must be in \[0, 1\), got 1\.0"),
        (lambda: EnvSampling(widen=-0.1), r"train\.env_sampling\.widen must be >= 0, got -0\.1"),
        (lambda: SelfSampling(scale=0.0), r"train\.self_sampling\.scale must be > 0, got 0\.0"),
        (lambda: TrainConfig(band=0.0), r"train\.band must be > 0, got 0\.0"),
        (lambda: ExportConfig(mode="sqpp"), r"export\.mode must be linearized or sqp, got 'sqpp'"),
        (lambda: ExportConfig(r_cap=-0.25), r"export\.r_cap must be > 0, got -0\.25"),
        (lambda: TuneConfig(lr=0.0), r"tune\.lr must be > 0, got 0\.0"),
    ],
)
def test_configs_name_the_refused_field(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_an_entry_point_refuses_a_config_in_one_line():
    from omegaconf import OmegaConf

    from gms_jax.config import CompareConfig, from_hydra

    with pytest.raises(SystemExit, match=r"^config error: compare\.n_random must be >= 1, got 0$"):
        from_hydra(CompareConfig, OmegaConf.create({"n_random": 0}))
    assert from_hydra(CompareConfig, OmegaConf.create({"n_random": 3})).n_random == 3


def test_config_errors_turns_a_missing_field_into_one_line():
    from gms_jax.config import config_errors
    from gms_jax.sweep import SweepSpec

    with pytest.raises(SystemExit, match=r"^config error: sweep: .*unexpected keyword .*'foo'"):
        with config_errors("sweep"):
            SweepSpec(foo=1)


def test_a_sweep_directory_is_checked_for_the_files_it_needs(tmp_path):
    from gms_jax.sweep.analysis import analyze, check_sweep_dir

    (tmp_path / "manifest.json").write_text("{}")
    check_sweep_dir(tmp_path, "manifest.json")
    with pytest.raises(FileNotFoundError, match=r"no aggregate\.csv \(not a finished sweep"):
        check_sweep_dir(tmp_path, "manifest.json", "aggregate.csv")
    with pytest.raises(FileNotFoundError, match=r"no aggregate\.csv"):
        analyze(tmp_path)


def test_positive_int_refuses_what_is_not_a_count():
    import argparse

    from gms_jax.checks import positive_int

    assert positive_int("3") == 3
    for text in ("0", "-2", "1.5", "x"):
        with pytest.raises(argparse.ArgumentTypeError, match=r"must be an integer >= 1"):
            positive_int(text)
