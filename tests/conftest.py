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
