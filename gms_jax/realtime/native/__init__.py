"""The real-time controller's C kernels, built with the package (setup.py; plain C11 against
Python.h, arrays through the buffer protocol: `common.h`; step.c's step also through numpy's C
API).

Each kernel is an optional extension module: `None` here where it was not built (e.g. the
source tree on a machine that only sets PYTHONPATH), and the controller then takes the numpy
path of the same stage (`Controller(kernels="numpy")` forces it). The numpy modules of
gms_jax.realtime stay the reference the kernels are tested against (tests/test_native_*.py).
"""

from __future__ import annotations

import importlib
from types import ModuleType


def _load(name: str) -> ModuleType | None:
    try:
        return importlib.import_module(f"gms_jax.realtime.native._{name}")
    except ImportError:
        return None


qp = _load("qp")  # the dual Newton QP (realtime.qp.solve_box_qp)
kin = _load("kin")  # joint frames and the IK (realtime.kinematics)
filter = _load("filter")  # the point filter and the env candidates
selfdist = _load("selfdist")  # the arm-arm rows of a pairwise self network
envnet = _load("envnet")  # the env rows around the env network's matrix products
problem = _load("problem")  # the step's QP: the task term's clip, g, the box, the rows
step = _load("step")  # the whole step in one call, two around the env rows (the five above's code)

KERNELS = {"qp": qp, "kin": kin, "filter": filter, "selfdist": selfdist, "envnet": envnet,
           "problem": problem, "step": step}  # fmt: skip


def available() -> dict[str, bool]:
    """Which kernels were built."""
    return {name: module is not None for name, module in KERNELS.items()}


def simd() -> str | None:
    """The SIMD loops the kernels take on this CPU: "avx512", "avx2" or "portable" (what the
    CPU has, capped by the environment variable GMS_NATIVE_ISA: "avx2" or "portable"; the
    paths give the same numbers, AVX-512 and AVX2 bit for bit), None without the kernels."""
    return None if step is None else step.simd()
