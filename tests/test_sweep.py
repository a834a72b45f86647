"""Sweeps: equal to one-by-one rollouts, resumable without loss, sharding-invariant, validated."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from gms_jax.control import QPParams
from gms_jax.sim.metrics import summary
from gms_jax.sim.rollout import RolloutConfig, rollout
from gms_jax.sim.scenario import paper_scenario
from gms_jax.sweep import SweepSpec, plan, run_sweep
from gms_jax.sweep.run import parse_shard

SPEC = {
    "axes": [
        {"name": "lambda_env", "values": [0.05, 0.12]},
        {"name": "alpha", "values": [1.0, 5.0]},
    ],
    "seeds": 2, "duration_s": 1.0, "points_per_obstacle": 8, "ik_iters": 2, "chunk_size": 3,
    "scenario": "randomized",
}  # fmt: skip


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


@pytest.fixture(scope="module")
def spec():
    return SweepSpec(**SPEC)


@pytest.fixture(scope="module")
def full(spec, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "full"
    result = run_sweep(spec, out, progress=False)
    assert result["complete"] and result["n_rollouts"] == 8 and result["n_chunks"] == 3
    return out


def test_sweep_equals_rollouts_run_one_by_one(spec, full):
    from gms_jax.sim.scenario import randomized_scenario

    p = plan(spec)
    rows = _rows(full / "results.csv")
    header, body = rows[0], rows[1:]
    col = {k: i for i, k in enumerate(header)}
    robot = p.scene.robot
    rcfg = RolloutConfig(points_per_obstacle=8, ik_iters=2)

    @jax.jit
    def one(params, seed):
        key = jax.random.PRNGKey(seed)
        scn = randomized_scenario(jax.random.fold_in(key, 1), robot, duration_s=1.0)
        return summary(rollout(p.scene, p.controller, params, scn, key, p.n_steps, rcfg)[1])

    for r in (0, 5):
        row = body[r]
        params = p.base.replace(lambda_env=np.float32(row[col["lambda_env"]]),
                                alpha=np.float32(row[col["alpha"]]))  # fmt: skip
        m = one(params, np.uint32(int(row[col["seed"]])))
        for k in ("min_d_env", "min_d_self", "mean_pos_error", "max_accel", "under_lambda_s"):
            np.testing.assert_allclose(float(row[col[k]]), float(m[k]), rtol=1e-5, atol=1e-6)
    agg = _rows(full / "aggregate.csv")
    assert len(agg) == 1 + 4 and agg[0][:3] == ["set", "lambda_env", "alpha"]
    # The unused variant's paper scenario is never built for `randomized`; paper shape holds.
    assert paper_scenario(robot).q0.shape == (14,)


def test_interrupted_sweep_resumes_with_exactly_the_same_rows(spec, full, tmp_path):
    out = tmp_path / "resumed"
    first = run_sweep(spec, out, progress=False, max_chunks=1)  # killed after one chunk
    assert not first["complete"] and first["computed"] == 1
    again = run_sweep(spec, out, progress=False)
    assert again["complete"] and again["skipped"] == 1 and again["computed"] == 2
    assert _rows(out / "results.csv") == _rows(full / "results.csv")
    with pytest.raises(ValueError, match="another sweep"):
        run_sweep(SweepSpec(**{**SPEC, "seeds": 3}), out, progress=False)


def test_shards_together_give_exactly_the_rows_of_one_run(spec, full, tmp_path):
    out = tmp_path / "sharded"
    a = run_sweep(spec, out, progress=False, shard=(1, 2))  # chunk 1 of 0, 1, 2
    assert not a["complete"] and a["computed"] == 1
    b = run_sweep(spec, out, progress=False, shard=(0, 2))  # chunks 0 and 2: now complete
    assert b["complete"] and b["computed"] == 2
    assert _rows(out / "results.csv") == _rows(full / "results.csv")
    with pytest.raises(ValueError, match="i/n"):
        parse_shard("2")
    with pytest.raises(ValueError, match="0 <= i < n"):
        parse_shard("2/2")


def test_another_sweep_of_the_same_program_reuses_the_compiled_runner(spec, full, tmp_path):
    """Other values, seeds and design (e.g. the held-out rerun) share the executable and give
    the same rows for the same (set, seed); a change of duration is another program."""
    from gms_jax.sweep.run import make_runner

    other = SweepSpec(**{**SPEC, "axes": [{"name": "lambda_env", "values": [0.12]},
                                          {"name": "alpha", "values": [5.0]}]})  # fmt: skip
    assert other.digest() != spec.digest() and other.program_digest() == spec.program_digest()
    assert make_runner(plan(other)) is make_runner(plan(spec))
    longer = SweepSpec(**{**SPEC, "duration_s": 2.0})
    assert longer.program_digest() != spec.program_digest()
    run_sweep(other, tmp_path / "other", progress=False)
    got = {(r[3], r[4], r[2]): r[5:] for r in _rows(tmp_path / "other" / "results.csv")[1:]}
    want = {(r[3], r[4], r[2]): r[5:] for r in _rows(full / "results.csv")[1:]}
    assert len(got) == 2 and all(got[k] == want[k] for k in got)


def test_held_out_rerun_reuses_the_sweeps_executable(spec, full, tmp_path):
    """With reuse_chunk (an accelerator's default) the held-out rerun of the best set runs in
    padded chunks of the sweep's size: no compile; its rows are the rollouts of fresh seeds."""
    import shutil

    from gms_jax.sweep import run
    from gms_jax.sweep.analysis import analyze

    out = tmp_path / "sweep"
    shutil.copytree(full, out)
    runner = run.make_runner(plan(spec))
    compiled = lambda: (runner._cache_size(), len(run._COMPILED))  # noqa: E731  jit, sizing
    before = compiled()
    analyze(out, held_out=2, reuse_chunk=True)
    assert compiled() == before
    held = json.loads((out / "held_out" / "manifest.json").read_text())
    assert held["chunk_size"] == 3 and held["seeds"] == 2
    rows = _rows(out / "held_out" / "results.csv")[1:]
    assert len(rows) == 2 * held["n_sets"] and {r[2] for r in rows} == {
        str(spec.seed0 + 1_000_000), str(spec.seed0 + 1_000_001)}  # fmt: skip
    analyze(out, held_out=2)  # a rerun without reuse resumes the held-out sweep on disk
    assert _rows(out / "held_out" / "results.csv")[1:] == rows


@pytest.mark.slow  # two submitit jobs each compile the rollout (~2 min on 2 cores)
def test_submitit_local_launcher_runs_the_shards(spec, full, tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    out = tmp_path / "submitit"
    axes = "[{name:lambda_env,values:[0.05,0.12]},{name:alpha,values:[1.0,5.0]}]"
    overrides = [f"sweep.axes={axes}", "sweep.seeds=2", "sweep.duration_s=1.0",
                 "sweep.points_per_obstacle=8", "sweep.ik_iters=2", "sweep.chunk_size=3",
                 "sweep.scenario=randomized", "sweep.noise_std=0.0"]  # fmt: skip
    cmd = [sys.executable, "experiments/sweep.py", "-m", "hydra/launcher=submitit_local",
           f"hydra.sweep.dir={tmp_path / 'multirun'}", f"out={out}", "progress=false",
           "analyze=false", "shard=0/2,1/2", *overrides]  # fmt: skip
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_ENABLE_X64": "1"}  # x64 as conftest
    subprocess.run(cmd, check=True, timeout=1200, cwd=Path(__file__).parents[1], env=env)
    assert _rows(out / "results.csv") == _rows(full / "results.csv")


def test_the_slurm_launcher_config_composes():
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    from hydra import compose, initialize_config_dir

    configs = Path(__file__).parents[1] / "configs"
    with initialize_config_dir(config_dir=str(configs), version_base="1.3"):
        cfg = compose("sweep", ["hydra/launcher=slurm_gpu", "shard=1/4", "out=/tmp/shared"],
                      return_hydra_config=True)  # fmt: skip
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("SlurmLauncher") and launcher.gpus_per_node == 1
    assert parse_shard(cfg.shard) == (1, 4)


def test_two_fake_devices_give_the_same_rows(full, tmp_path):
    code = (
        "import json, sys, jax; jax.config.update('jax_enable_x64', True); "  # as conftest
        "from gms_jax.sweep import SweepSpec, run_sweep; "
        "assert jax.device_count() == 2; "
        "r = run_sweep(SweepSpec(**json.loads(sys.argv[1])), sys.argv[2], progress=False); "
        "assert r['complete']"
    )
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"
    env = {**os.environ, "XLA_FLAGS": flags.strip(), "JAX_PLATFORMS": "cpu"}  # conftest's too
    subprocess.run([sys.executable, "-c", code, json.dumps(SPEC), str(tmp_path / "two")],
                   check=True, env=env, timeout=900)  # fmt: skip
    manifest = json.loads((tmp_path / "two" / "manifest.json").read_text())
    assert manifest["devices"] == 2 and manifest["chunk_size"] == 4  # padded to 2 devices
    ours, theirs = _rows(full / "results.csv"), _rows(tmp_path / "two" / "results.csv")
    assert ours[0] == theirs[0]
    np.testing.assert_allclose(np.asarray(ours[1:], float), np.asarray(theirs[1:], float),
                               rtol=1e-5, atol=1e-6)  # fmt: skip


def test_bad_specs_give_clear_errors():
    ax = [{"name": "lambda_env", "values": [0.1]}]
    with pytest.raises(ValueError, match="not a QPParams field"):
        SweepSpec(axes=[{"name": "lamda", "values": [0.1]}])
    with pytest.raises(ValueError, match="empty list"):
        SweepSpec(axes=[{"name": "alpha", "values": []}])
    with pytest.raises(ValueError, match=r"sweep\.axes\.lambda_env = -0\.1"):
        SweepSpec(axes=[{"name": "lambda_env", "values": [0.1, -0.1]}])
    with pytest.raises(ValueError, match="log axis needs low > 0"):
        SweepSpec(axes=[{"name": "beta", "low": 0.0, "high": 1.0, "log": True}], design="sobol",
                  n_samples=4)  # fmt: skip
    with pytest.raises(ValueError, match="n_samples"):
        SweepSpec(axes=[{"name": "beta", "low": 0.1, "high": 1.0}], design="lhs")
    with pytest.raises(ValueError, match="needs `values` or `num`"):
        SweepSpec(axes=[{"name": "beta", "low": 0.1, "high": 1.0}])
    with pytest.raises(ValueError, match=r"sweep\.design"):
        SweepSpec(axes=ax, design="bayes")
    with pytest.raises(ValueError, match="at least one axis"):
        SweepSpec(axes=[])
    s = SweepSpec(axes=[{"name": "mu_self", "low": 0.01, "high": 0.2, "log": True}],
                  design="sobol", n_samples=8)  # fmt: skip
    v = s.parameter_sets()["mu_self"]
    assert v.shape == (8,) and v.min() >= 0.01 and v.max() <= 0.2
    g = SweepSpec(axes=[{"name": "alpha", "low": 1, "high": 100, "num": 3, "log": True}])
    np.testing.assert_allclose(g.parameter_sets()["alpha"], [1, 10, 100])
    pts = SweepSpec(axes=[{"name": "alpha", "values": [5, 2]}, {"name": "beta", "values": [1, 3]}],
                    design="points")  # fmt: skip
    assert {k: v.tolist() for k, v in pts.parameter_sets().items()} == {
        "alpha": [5.0, 2.0], "beta": [1.0, 3.0]}  # fmt: skip
    with pytest.raises(ValueError, match="one length"):
        SweepSpec(axes=[{"name": "alpha", "values": [5, 2]}, {"name": "beta", "values": [1]}],
                  design="points")  # fmt: skip
    with pytest.raises(ValueError, match="one length"):
        SweepSpec(axes=[{"name": "alpha", "low": 1, "high": 2}], design="points")


def test_configs_validate_without_starting_a_jax_backend():
    # A job's `--help` and its config checks must not start JAX (on a GPU machine: CUDA and
    # its memory preallocation), and XLA_FLAGS set in a job's main() must still take effect.
    code = (
        "from jax._src import xla_bridge; from gms_jax.config import PipelineConfig, "
        "register_configs; from gms_jax.sweep.tune import TuneConfig; register_configs(); "
        "PipelineConfig(); TuneConfig(); assert not xla_bridge.backends_are_initialized()"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300)
    with pytest.raises(ValueError, match=r"QPParams\.cbf_k must be in \(0, 1\]"):
        QPParams.values(cbf_k=1.5)
    np.testing.assert_array_equal(QPParams.values(q_diag=2.0)["q_diag"], np.full(14, 2.0))


@pytest.mark.slow  # the gradient through a whole rollout compiles for ~3 min on 2 cores
def test_gradient_tuning_lowers_the_smooth_objective():
    from gms_jax.sweep.tune import TuneConfig, tune

    r = tune(TuneConfig(steps=3, scenarios=1, duration_s=1.0, points_per_obstacle=8,
                        ik_iters=2), progress=False)  # fmt: skip
    first, last = r["history"][0]["objective"], r["history"][-1]["objective"]
    assert np.isfinite(last) and last < first
    assert r["tuned"]["alpha"] != 5.0  # the parameters moved
