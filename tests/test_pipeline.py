"""The main job end to end at a tiny size, and config validation."""

import dataclasses
import json

import pytest

import gms_jax.sim.compare as compare
from gms_jax.config import (
    CompareConfig,
    DistanceStageConfig,
    ExportStageConfig,
    FilterStageConfig,
    GeometryStageConfig,
    PipelineConfig,
    RobotConfig,
    SweepStageConfig,
    from_dict,
)
from gms_jax.pipeline import run_pipeline


def test_pipeline_runs_end_to_end(tmp_path, monkeypatch):
    cfg = PipelineConfig(
        geometry=GeometryStageConfig(n_random=8, n_points=16, sphere_points=8),
        filter=FilterStageConfig(
            n_points=16, n_steps=12, variants=["log_barrier_qp (paper row)", "unfiltered"]
        ),
        distance=DistanceStageConfig(
            hidden=[16], steps=40, env_batch=1, self_batch=128, eval_env=2, eval_self=500
        ),
        compare=CompareConfig(
            methods=["log_barrier_qp"],
            n_random=1,
            duration_s=6.0,
            rerun=False,
            paper_form=False,
            points_per_obstacle=16,
            ik_iters=2,
        ),
        sweep=SweepStageConfig(
            spec={
                "axes": [{"name": "alpha", "values": [1.0, 5.0]}],
                "seeds": 1,
                "scenario": "randomized",
                "duration_s": 0.5,
                "points_per_obstacle": 8,
                "ik_iters": 2,
            },
            held_out=1,
        ),
        export=ExportStageConfig(duration_s=1.0, fast_duration_s=0.2),
    )
    results = run_pipeline(cfg, tmp_path)
    # Every stage's checks hold but the one that is a wall-clock timing (the 40 Hz loop's
    # deadlines, which a loaded machine can miss: experiments/realtime.py measures it).
    timing = {"the 40 Hz loop misses no deadline"}
    failed = {name for r in results for name, ok in r.checks.items() if not ok}
    assert failed <= timing, [r.checks for r in results]
    assert len(results) == 6 and timing <= set(results[-1].checks)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert all(stage["wall_s"] > 0 for stage in summary["stages"].values())
    geometry = summary["stages"]["robot and exact geometry"]["metrics"]
    assert geometry["fk_parity_vs_mujoco_m"] < 1e-5
    assert geometry["start_d_self_m"] > 0.3  # the arms start ~0.4 m apart (link4 - link6)
    report = (tmp_path / "report.md").read_text()
    assert "geometry_start.png" in report and (tmp_path / "geometry_start.png").stat().st_size > 0
    assert (tmp_path / "distance" / "self" / "eval.json").is_file()
    assert (tmp_path / "sweep" / "report.md").is_file()
    assert (tmp_path / "sweep" / "best_params.json").is_file()
    assert (tmp_path / "export" / "bundle" / "env.onnx").is_file()
    loop = summary["stages"]["Export + real-time loop"]["metrics"]["loop_40hz"]
    assert loop["steps"] == 40 and 0 <= loop["deadline_misses"] <= loop["steps"]

    # Table I resumes: a rerun into the same directory loads every finished method ...
    saved = (tmp_path / "compare" / "summary.json").read_text()

    def no_recompute(*args, **kwargs):
        raise AssertionError("a finished method was computed again")

    monkeypatch.setattr(compare, "evaluate", no_recompute)
    compare.run_compare(cfg.compare, tmp_path / "compare")
    assert (tmp_path / "compare" / "summary.json").read_text() == saved
    # settle_s only changes the table: from t = 0 the settled error is the whole run's mean.
    compare.run_compare(dataclasses.replace(cfg.compare, settle_s=0.0), tmp_path / "compare")
    for row in json.loads((tmp_path / "compare" / "summary.json").read_text())["paper"]:
        assert row["mean_pos_error_settled"] == pytest.approx(row["mean_pos_error"], rel=1e-5)
    for row in json.loads(saved)["paper"]:  # the approach from the home pose left out
        assert 0.0 < row["mean_pos_error_settled"] < row["mean_pos_error"]
    # ... and refuses the results of another configuration.
    with pytest.raises(ValueError, match=r"another comparison .*n_random"):
        other = dataclasses.replace(cfg.compare, n_random=2)
        compare.run_compare(other, tmp_path / "compare")


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match=r"robot\.dtype"):
        RobotConfig(dtype="float16")
    with pytest.raises(ValueError, match=r"robot\.mjcf"):
        RobotConfig(mjcf="assets/nope.xml")
    with pytest.raises(ValueError, match=r"geometry\.n_random"):
        GeometryStageConfig(n_random=0)
    with pytest.raises(ValueError, match=r"distance\.steps"):
        DistanceStageConfig(steps=0)
    with pytest.raises(ValueError, match=r"distance\.self_nearest_weight must be >= 0"):
        DistanceStageConfig(self_nearest_weight=-1.0)
    with pytest.raises(ValueError, match=r"distance\.self_nearest_weight .* distance\.pair_heads"):
        DistanceStageConfig(pair_heads=False, pairwise=False)
    assert DistanceStageConfig(pair_heads=False, pairwise=False, self_nearest_weight=0.0)
    with pytest.raises(ValueError, match=r"compare\.env_checkpoint"):
        CompareConfig(distance="learned")
    with pytest.raises(ValueError, match=r"compare\.distance"):
        CompareConfig(distance="fcl")
    with pytest.raises(ValueError, match=r"compare\.n_random must be >= 1, got -1"):
        CompareConfig(n_random=-1)
    with pytest.raises(ValueError, match=r"compare\.self_rows must be >= 1, got 0"):
        CompareConfig(self_rows=0)
    with pytest.raises(ValueError, match=r"compare\.settle_s"):
        CompareConfig(settle_s=-1.0)
    with pytest.raises(ValueError, match=r"compare\.params: QPParams\.alpha must be > 0"):
        CompareConfig(params={"alpha": 0.0})
    with pytest.raises(ValueError, match=r"compare\.params: unknown QPParams .*\['alhpa'\]"):
        CompareConfig(params={"alhpa": 1.0})
    with pytest.raises(ValueError, match=r"compare\.params: QPParams\.dq_max must have shape"):
        CompareConfig(params={"dq_max": [0.01, 0.01]})
    with pytest.raises(ValueError, match=r"compare\.params_file: no such file"):
        CompareConfig(params_file="nope/best_params.json")
    with pytest.raises(ValueError, match=r"sweep\.axes\.alpha"):
        SweepStageConfig(spec={"axes": [{"name": "alpha", "values": [0.0]}]})
    with pytest.raises(ValueError, match=r"robot\.right_base"):
        RobotConfig(right_base=[[1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(ValueError, match=r"unknown GeometryStageConfig field\(s\): \['n_rnadom'\]"):
        from_dict(PipelineConfig, {"geometry": {"n_rnadom": 3}})
    cfg = from_dict(PipelineConfig, {"geometry": {"n_random": 3}, "robot": {"dtype": "float64"}})
    assert cfg.geometry.n_random == 3 and cfg.robot.dtype == "float64"
