"""The experiments' persistent compilation cache: where it goes, and `off`.

Each case runs in a fresh interpreter: the cache directory is process-wide state that this
test process (tests/conftest.py) already uses."""

import json
import os
import subprocess
import sys

import pytest

from gms_jax import xla_cache

SCRIPT = """
import json, os, jax, jax.numpy as jnp
from gms_jax import xla_cache
xla_cache.MIN_COMPILE_S = 0.0  # write even this small program
path = xla_cache.enable()
jax.jit(lambda x: jnp.sin(x) @ x)(jnp.ones((3, 3))).block_until_ready()
print(json.dumps({"returned": None if path is None else str(path),
                  "jax_dir": jax.config.jax_compilation_cache_dir,
                  "exported": [os.environ.get(k) for k in ("JAX_COMPILATION_CACHE_DIR",
                                                           "JAX_COMPILATION_CACHE_MAX_SIZE")]}))
"""


def run(env_update: dict) -> dict:
    ours = ("JAX_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE", "GMS_JAX_XLA_CACHE", "XDG_CACHE_HOME")
    env = {k: v for k, v in os.environ.items() if not k.startswith(ours)}
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env | env_update,
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("case", ["default", "named", "jax_variable", "off"])
def test_cache_directory_choice_and_off(tmp_path, case):
    home = tmp_path / "xdg"
    env = {"XDG_CACHE_HOME": str(home)}
    expected = home / "gms_jax" / "xla"
    if case == "named":
        expected = tmp_path / "mine"
        env["GMS_JAX_XLA_CACHE"] = str(expected)
    elif case == "jax_variable":  # JAX's own variable wins over ours
        expected = tmp_path / "jax"
        env |= {"JAX_COMPILATION_CACHE_DIR": str(expected), "GMS_JAX_XLA_CACHE": "off"}
    elif case == "off":
        env["GMS_JAX_XLA_CACHE"] = "OFF"
    result = run(env)
    if case == "off":
        assert result == {"returned": None, "jax_dir": None, "exported": [None, None]}
        assert not home.exists()
        return
    # ... and exported, so that processes started from this one share it, bounded and locked
    exported = [str(expected), str(xla_cache.MAX_BYTES)]
    assert result == {"returned": str(expected), "jax_dir": str(expected), "exported": exported}
    assert any(p.name.endswith("-cache") for p in expected.iterdir())  # the program was written
