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

MATMUL_PRECISION = "highest"

jax.config.update("jax_default_matmul_precision", MATMUL_PRECISION)
