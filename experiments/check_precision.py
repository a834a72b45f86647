"""How exact is the float32 geometry on this device? Each matmul precision against float64.

    python experiments/check_precision.py                       # -> results/precision.json
    python experiments/check_precision.py --out $OUT/precision.json   # e.g. on a GPU

For 4,096 random configurations (uniform over the joint limits) and 64 points each, the world
capsule endpoints, the TCP positions and the exact d_env labels (min over both arms' capsules)
are computed in float32 on the default device under each `jax.default_matmul_precision`
(`default`, `tensorfloat32`, `highest`) and compared with the same functions in float64 on the
host CPU. Prints one JSON object: the largest and the mean absolute error [mm] per quantity and
precision, and `library_default`, the precision gms_jax's JAX layers set at import
(`gms_jax.numerics`).
On an NVIDIA GPU from Ampere on, `default` multiplies float32 in TF32 (a 10-bit mantissa).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from gms_jax.bench import merge_results, platform_info
from gms_jax.geometry.oracle import env_labels
from gms_jax.robot import load_dual_arm
from gms_jax.robot.kinematics import capsules_world, tcp_pose

PRECISIONS = ("default", "tensorfloat32", "highest")
QUANTITIES = ("capsule_endpoints", "tcp_position", "env_labels")


def geometry(robot):
    return jax.jit(jax.vmap(lambda q, p: (
        capsules_world(robot, q).a, tcp_pose(robot, q)[0], env_labels(robot, q, p)
    )))  # fmt: skip


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", type=int, default=4096)
    parser.add_argument("--points", type=int, default=64)
    parser.add_argument("--out", type=Path, default=Path("results/precision.json"))
    args = parser.parse_args()
    library_default = jax.config.jax_default_matmul_precision
    rng = np.random.default_rng(0)
    robot = load_dual_arm(dtype=jnp.float32)
    lo, hi = np.asarray(robot.q_min, np.float64), np.asarray(robot.q_max, np.float64)
    q = lo + rng.random((args.configs, 14)) * (hi - lo)
    pts = rng.uniform([-0.5, -1.2, -0.2], [1.2, 0.6, 1.2], (args.configs, args.points, 3))
    runs = {}
    for precision in PRECISIONS:
        with jax.default_matmul_precision(precision):
            out = geometry(robot)(jnp.asarray(q, jnp.float32), jnp.asarray(pts, jnp.float32))
            runs[precision] = [np.asarray(x, np.float64) for x in out]
    jax.config.update("jax_enable_x64", True)
    with jax.default_device(jax.devices("cpu")[0]):
        ref = [np.asarray(x) for x in geometry(load_dual_arm(dtype=jnp.float64))(q, pts)]
    result = platform_info() | {
        "configs": args.configs, "points": args.points, "reference": "float64, host CPU",
        "library_default": library_default,
        "max_abs_mm": {p: {n: float(np.abs(a - b).max() * 1e3)
                           for n, a, b in zip(QUANTITIES, r, ref, strict=True)}
                       for p, r in runs.items()},
        "mean_abs_mm": {p: {n: float(np.abs(a - b).mean() * 1e3)
                            for n, a, b in zip(QUANTITIES, r, ref, strict=True)}
                        for p, r in runs.items()},
    }  # fmt: skip
    merge_results(args.out, result["platform"], result)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
