"""The real-time controller's C kernels (gms_jax/realtime/native): plain C11 against Python.h,
the arrays through the buffer protocol; step.c also against numpy's headers (its step's inputs
and results as numpy arrays: `NUMPY_API`). The rest of the build is pyproject.toml's.

Flags: -O3 (the loops over points, capsules and hidden units vectorise), -fno-math-errno and
-fno-trapping-math (the compiler may treat math functions and comparisons as free of side
effects: if-converted and vectorised; no value changes, and the kernels never enable floating-
point traps). No -ffast-math (NaN tests must hold) and no -march (the wheel runs on any
x86-64; envnet.c compiles its hot loops a second time for x86-64-v3 and picks at load)."""

import numpy
from setuptools import Extension, setup

KERNELS = ("qp", "kin", "filter", "selfdist", "envnet", "problem", "step")
DEPENDS = {"step": ["kin", "filter", "selfdist", "qp", "problem"]}  # step.c includes them
NUMPY_API = ("step",)  # the kernels built against numpy's headers too
FLAGS = ["-O3", "-std=c11", "-fno-math-errno", "-fno-trapping-math", "-Wall", "-Wextra"]

setup(
    ext_modules=[
        Extension(
            f"gms_jax.realtime.native._{name}",
            sources=[f"gms_jax/realtime/native/{name}.c"],
            depends=["gms_jax/realtime/native/common.h", "gms_jax/realtime/native/dense.h"]
            + [f"gms_jax/realtime/native/{other}.c" for other in DEPENDS.get(name, [])],
            extra_compile_args=FLAGS,
            include_dirs=[numpy.get_include()] if name in NUMPY_API else [],
            # without a C compiler the install still succeeds, and each stage takes its numpy
            # code (`native.available()` says which; CI requires them all)
            optional=True,
        )
        for name in KERNELS
    ]
)
