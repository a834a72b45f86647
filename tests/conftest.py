"""Shared fixtures. Compiled functions are session-scoped: XLA compiles slowly on 2 cores."""

import atexit
import os
import shutil
import tempfile

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# The suite's main cost is XLA compiling on 2 cores, so it compiles for compile time: at backend
# optimisation level 0 (~25 % less compile time: the whole suite 845 -> 627 s on this 2-core CPU)
# and with XLA's CPU loop emitters instead of its newer fusion emitters
# (--xla_cpu_use_fusion_emitters=false: the suite 505 s against 805-864 s in four runs the same
# day without it, every test passing either way; at the pipeline test's sizes 166 -> 97 s of
# backend compilation). Both compute the same numbers to float rounding (the tests' tolerances
# hold with and without them). Users' runs keep XLA's defaults; XLA_FLAGS naming either flag
# takes precedence.
TEST_XLA_FLAGS = {"xla_backend_optimization_level": "0", "xla_cpu_use_fusion_emitters": "false"}
for _name, _value in TEST_XLA_FLAGS.items():
    if _name not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --{_name}={_value}".strip()

# One persistent compilation cache for the run: a temporary directory that the workers and the
# tests' subprocesses (experiments that call gms_jax.xla_cache.enable()) inherit through the
# environment, removed at the end, so that no test writes to the users' cache. Tests that
# compile one program twice gain (test_chunked_table_equals_one_batch_and_resumes_after_a_stop
# 62 -> 47 s); the whole suite's time is within this VM's spread either way (761 s without,
# 775 s with, back to back on 2 cores). A JAX_COMPILATION_CACHE_DIR set by the caller is used as
# is; GMS_JAX_XLA_CACHE=off: no cache.
import jax  # noqa: E402

from gms_jax import xla_cache  # noqa: E402

CACHE_ENV = "JAX_COMPILATION_CACHE_DIR"
if not os.environ.get(CACHE_ENV) and os.environ.get(xla_cache.ENV, "").lower() != "off":
    # the process that makes it (the xdist controller, or the only one) removes it
    os.environ[CACHE_ENV] = tempfile.mkdtemp(prefix="gms_jax_test_xla_")
    atexit.register(shutil.rmtree, os.environ[CACHE_ENV], ignore_errors=True)
xla_cache.enable()  # size-bounded and file-locked, exported to the workers and subprocesses

# The parity tests need float64; float32 paths are tested with explicit dtypes.
jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from gms_jax import robot as R  # noqa: E402

# The longest files first, so that with pytest-xdist (`-n`, `--dist loadfile`) the end-to-end
# pipeline test does not start last and run alone. pyproject's addopts pass
# `--no-loadscope-reorder`: xdist's default re-sorts the files by their number of tests, which
# undid this order and started the two-test pipeline file last. On 2 cores the suite's length
# is its work over two workers either way (805 s with the pipeline last, 812 s with it first);
# with more workers than the pipeline's share of the work the order decides the length.
LONGEST_FIRST = ("test_pipeline.py", "test_distance.py", "test_sweep.py", "test_sim.py",
                 "test_controllers.py")  # fmt: skip


def pytest_collection_modifyitems(config, items):
    def rank(item):
        name = item.path.name
        return LONGEST_FIRST.index(name) if name in LONGEST_FIRST else len(LONGEST_FIRST)

    items.sort(key=rank)  # stable: the order within a file is kept
    has_gpu = any(d.platform == "gpu" for d in jax.devices())
    skip_gpu = pytest.mark.skip(reason="needs a CUDA device")
    run_slow = os.environ.get("GMS_SLOW") == "1"
    skip_slow = pytest.mark.skip(reason="slow: set GMS_SLOW=1 to run")
    for item in items:
        if "gpu" in item.keywords and not has_gpu:
            item.add_marker(skip_gpu)
        if "slow" in item.keywords and not run_slow:
            item.add_marker(skip_slow)


@pytest.fixture(scope="session")
def mj_model():
    return R.load_mj_model()


@pytest.fixture(scope="session")
def robot(mj_model):
    return R.dual_arm_from_mj(mj_model, dtype=np.float64)


@pytest.fixture(scope="session")
def robot32(robot):
    return robot.astype(np.float32)


@pytest.fixture(scope="session")
def random_q(robot):
    """(1000, 14) configurations uniform inside the joint limits (seeded)."""
    rng = np.random.default_rng(0)
    return rng.uniform(np.asarray(robot.q_min), np.asarray(robot.q_max), size=(1000, 14))


# ---- exported bundles of small random networks (the real-time controller's tests) ----------
import json  # noqa: E402

import jax.numpy as jnp  # noqa: E402

from gms_jax.control import QPParams  # noqa: E402
from gms_jax.distance import NetConfig, make_net, save_checkpoint  # noqa: E402
from gms_jax.distance.kinematic import KinematicChain  # noqa: E402
from gms_jax.export import ExportConfig, export_bundle  # noqa: E402
from gms_jax.robot import geometry_hash  # noqa: E402


def _checkpoint(path, robot, kind, hidden, activation, seed, features="sincos", pairwise=False):
    # The kinematic env network has capsule heads (each link the minimum of two heads).
    cfg = NetConfig(kind=kind, hidden=hidden, activation=activation, pair_heads=kind == "self",
                    features=features, pairwise=pairwise,
                    capsule_heads=kind == "env" and features == "kinematic")  # fmt: skip
    lo, hi = np.asarray(robot.q_min), np.asarray(robot.q_max)
    net = make_net(cfg, lo[:7] if kind == "env" else lo, hi[:7] if kind == "env" else hi,
                   KinematicChain.from_robot(robot))  # fmt: skip
    q = jnp.zeros(cfg.n_joints, jnp.float32)
    params = net.init(
        jax.random.PRNGKey(seed), q, jnp.zeros(3, jnp.float32) if kind == "env" else None
    )
    # Outputs of 0.3 m +- a few cm, as a trained network's near the robot (raw, the minimum
    # over many outputs is < 0: every row infeasible), so the parity states mix free, binding
    # and infeasible rows.
    last = params["params"][f"Dense_{len(hidden)}"]
    last["kernel"], last["bias"] = 0.25 * last["kernel"], last["bias"] + 0.3
    save_checkpoint(path, net, params, geometry_hash=geometry_hash(robot))
    return path


def _networks(root, robot, features, seed):
    env = _checkpoint(root / "env", robot, "env", (32, 32), "silu", seed, features)
    self_ = _checkpoint(root / "self", robot, "self", (32, 32), "silu", seed + 1, features)
    # An evaluation beside the env checkpoint: the export's `auto` gate is 0.2 m + its max error.
    (env / "eval.json").write_text(json.dumps({"metrics": {"max_abs_error": 0.1}}))
    return env, self_


def _export(tmp_path_factory, name, checkpoints):
    out = tmp_path_factory.mktemp(name) / "b"
    export_bundle(out, *checkpoints, QPParams.create(), ExportConfig())
    return out


@pytest.fixture(scope="session")
def checkpoints(tmp_path_factory, robot):
    return _networks(tmp_path_factory.mktemp("ckpt"), robot, "sincos", 1)


@pytest.fixture(scope="session")
def bundle(tmp_path_factory, checkpoints):
    return _export(tmp_path_factory, "bundle", checkpoints)


@pytest.fixture(scope="session")
def kin_checkpoints(tmp_path_factory, robot):
    """Both networks with `features="kinematic"` (forward kinematics inside the network)."""
    return _networks(tmp_path_factory.mktemp("kin"), robot, "kinematic", 3)


@pytest.fixture(scope="session")
def kin_bundle(tmp_path_factory, kin_checkpoints):
    return _export(tmp_path_factory, "kin_bundle", kin_checkpoints)


@pytest.fixture(scope="session")
def pairwise_bundle(tmp_path_factory, kin_checkpoints, robot):
    """The kinematic env network and a pairwise self network with an evaluation beside it
    (max error 0.02 m: the export's `auto` self margin)."""
    root = tmp_path_factory.mktemp("pairwise")
    self_ = _checkpoint(root / "self", robot, "self", (16, 16), "silu", 4, "kinematic", True)
    (self_ / "eval.json").write_text(json.dumps({"metrics": {"max_abs_error": 0.01999}}))
    return _export(tmp_path_factory, "pairwise_bundle", (kin_checkpoints[0], self_))
