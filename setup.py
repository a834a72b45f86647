"""The real-time controller's C kernels (gms_jax/realtime/native): plain C11 against Python.h,
no numpy headers (the arrays come through the buffer protocol). The rest of the build is
pyproject.toml's."""

from setuptools import Extension, setup

KERNELS: tuple[str, ...] = ()  # grows as the kernels land: ("qp", "kin", "filter", "selfdist")

setup(
    ext_modules=[
        Extension(
            f"gms_jax.realtime.native._{name}",
            sources=[f"gms_jax/realtime/native/{name}.c"],
            depends=["gms_jax/realtime/native/common.h"],
            extra_compile_args=["-O3", "-std=c11", "-fno-math-errno", "-Wall"],
        )
        for name in KERNELS
    ]
)
