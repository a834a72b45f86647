"""Numerics every JAX layer shares: the float32 matmul precision.

With XLA's default precision an NVIDIA GPU (Ampere on) multiplies float32 matrices in TF32 (a
10-bit mantissa): on an H100 and an H200 alike that put the float32 capsule endpoints and TCP
positions up to 0.68 mm off (0.51 mm for the exact d_env labels; `highest`: 0.0003 mm;
`experiments/check_precision.py`, results/precision.json), and with them the exact distances,
the QP, MJX physics and the metrics. So importing any JAX layer of gms_jax (they all import
`gms_jax.robot`, which imports this module first) sets JAX's default matmul precision to
`highest`. The distance networks' layers ask for the fast default themselves
(`gms_jax.distance.nets`): training keeps the GPU's TF32 speed. The real-time controller
(`gms_jax.realtime`, numpy only) never imports this.
"""

import jax
import jax.numpy as jnp

MATMUL_PRECISION = "highest"

jax.config.update("jax_default_matmul_precision", MATMUL_PRECISION)


def tf32_round(x: jax.Array) -> jax.Array:
    """x rounded to TF32 (float32 with a 10-bit mantissa, to nearest, ties away from zero),
    in x's dtype: what a GPU's TF32 matmul makes of its float32 inputs, for emulating it on
    the CPU (experiments/tf32_baselines.py)."""
    b = jax.lax.bitcast_convert_type(jnp.asarray(x, jnp.float32), jnp.uint32)
    b = (b + jnp.uint32(0x1000)) & jnp.uint32(0xFFFFE000)
    return jax.lax.bitcast_convert_type(b, jnp.float32).astype(jnp.asarray(x).dtype)
