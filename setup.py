"""The real-time controller's C kernels (gms_jax/realtime/native): plain C11 against Python.h,
no numpy headers (the arrays come through the buffer protocol). The rest of the build is
pyproject.toml's.

Flags: -O3 (the loops over points, capsules and hidden units vectorise), -fno-math-errno and
-fno-trapping-math (the compiler may treat math functions and comparisons as free of side
effects: if-converted and vectorised; no value changes, and the kernels never enable floating-
point traps). No -ffast-math (NaN tests must hold) and no -march (the wheel runs on any
x86-64; envnet.c compiles its hot loops a second time for x86-64-v3 and picks at load)."""

from setuptools import Extension, setup

KERNELS = ("qp", "kin", "filter", "selfdist", "envnet", "problem", "step")
DEPENDS = {"step": ["kin", "filter", "selfdist", "qp", "problem"]}  # step.c includes them
FLAGS = ["-O3", "-std=c11", "-fno-math-errno", "-fno-trapping-math", "-Wall", "-Wextra"]

setup(
    ext_modules=[
        Extension(
            f"gms_jax.realtime.native._{name}",
            sources=[f"gms_jax/realtime/native/{name}.c"],
            depends=["gms_jax/realtime/native/common.h", "gms_jax/realtime/native/dense.h"]
            + [f"gms_jax/realtime/native/{other}.c" for other in DEPENDS.get(name, [])],
            extra_compile_args=FLAGS,
            # without a C compiler the install still succeeds, and each stage takes its numpy
            # code (`native.available()` says which; CI requires them all)
            optional=True,
        )
        for name in KERNELS
    ]
)
