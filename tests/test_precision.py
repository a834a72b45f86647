"""Matmul precision: the geometry at full float32 precision, the networks at the fast default.

On a recent NVIDIA GPU, XLA's default float32 matmul is TF32 (10-bit mantissa: 0.68 mm off on
an H100 for the capsule endpoints, results/precision.json), so every JAX layer sets `highest`
at import (`gms_jax.numerics`) and the distance networks ask for the default themselves.
Checked on the traced programs, so it holds on any backend.
"""

import jax
import jax.numpy as jnp

from gms_jax import numerics
from gms_jax.distance.nets import NetConfig, make_net
from gms_jax.geometry.oracle import env_labels
from gms_jax.robot import load_dual_arm
from gms_jax.robot.kinematics import tcp_pose

H, D = jax.lax.Precision.HIGHEST, jax.lax.Precision.DEFAULT


def _dot_precisions(closed) -> set:
    """The precision of every dot_general in a (closed) jaxpr, sub-jaxprs included."""
    found = set()
    for eqn in closed.jaxpr.eqns if hasattr(closed, "jaxpr") else closed.eqns:
        if eqn.primitive.name == "dot_general":
            found.add(tuple(eqn.params["precision"]))
        for v in eqn.params.values():
            if hasattr(v, "eqns") or hasattr(v, "jaxpr"):
                found |= _dot_precisions(v)
    return found


def test_library_default_is_highest():
    assert jax.config.jax_default_matmul_precision == numerics.MATMUL_PRECISION == "highest"


def test_geometry_dots_are_highest_and_network_dots_default():
    robot = load_dual_arm()
    q = jnp.zeros(14)
    geo = jax.make_jaxpr(lambda q: (tcp_pose(robot, q), env_labels(robot, q, jnp.ones((4, 3)))))(q)
    assert _dot_precisions(geo) == {(H, H)}
    net = make_net(NetConfig(kind="env", hidden=(8, 8)), robot.q_min[:7], robot.q_max[:7])
    params = net.init(jax.random.PRNGKey(0), jnp.zeros(7), jnp.zeros(3))
    assert _dot_precisions(jax.make_jaxpr(lambda x: net.apply(params, x, jnp.ones(3)))(q[:7])) == {
        (D, D)
    }


def test_tf32_round_keeps_ten_mantissa_bits():
    import numpy as np

    x = np.array([1.0, 1.0 + 2.0**-10, 1.0 + 2.0**-11, 1.0 + 2.0**-12, -3.0 - 2.0**-12, 0.0],
                 np.float32)  # fmt: skip
    # 1 + 2^-11 is a tie: rounded away from zero; 1 + 2^-12 rounds down.
    want = np.array([1.0, 1.0 + 2.0**-10, 1.0 + 2.0**-10, 1.0, -3.0, 0.0], np.float32)
    np.testing.assert_array_equal(np.asarray(numerics.tf32_round(jnp.asarray(x))), want)
    r = np.random.default_rng(0).normal(size=1000).astype(np.float32)
    err = np.abs(np.asarray(numerics.tf32_round(jnp.asarray(r))) - r) / np.abs(r)
    assert err.max() <= 2.0**-11 and err.max() > 2.0**-13  # half an ulp of a 10-bit mantissa
    assert numerics.tf32_round(jnp.ones(3, jnp.float64)).dtype == jnp.float64
