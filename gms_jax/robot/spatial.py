"""Small spatial-algebra helpers shared by IK and the controllers' task term."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def rotation_error(r_target: jax.Array, r: jax.Array) -> jax.Array:
    """Axis-angle vector (3,) [rad] of r_target r^T (world frame); its norm is the angle.

    Finite everywhere. Near angle 0 the axis comes from the skew part (angle / sin -> 1);
    past pi/2 from the symmetric part, (E + E^T) / 2 - cos I = (1 - cos) a a^T, which keeps the
    axis well conditioned up to and at pi, where the skew part vanishes.
    """
    e = r_target @ r.T
    vee = 0.5 * jnp.array([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]])
    s = jnp.linalg.norm(vee)
    c = jnp.clip(0.5 * (jnp.trace(e) - 1.0), -1.0, 1.0)
    angle = jnp.arctan2(s, c)
    small = s > 1e-9
    near_zero = vee * jnp.where(small, angle / jnp.where(small, s, 1.0), 1.0)
    outer = 0.5 * (e + e.T) - c * jnp.eye(3, dtype=e.dtype)
    i = jnp.argmax(jnp.diag(outer))
    col = outer[:, i] / jnp.sqrt(jnp.maximum(outer[i, i] * (1.0 - c), jnp.finfo(e.dtype).tiny))
    col = jnp.where(jnp.dot(col, vee) < 0, -col, col)  # the sign the skew part fixes (if any)
    return jnp.where(c < 0, angle * col, near_zero)


def damped_pinv(jac: jax.Array, damping: jax.Array) -> jax.Array:
    """J+ = J^T (J J^T + damping^2 I)^-1 for a (6, 7) Jacobian -> (7, 6)."""
    gram = jac @ jac.T + damping**2 * jnp.eye(jac.shape[0], dtype=jac.dtype)
    return jnp.linalg.solve(gram, jac).T
