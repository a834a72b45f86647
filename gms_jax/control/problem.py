"""Assembly of the paper's safety-filter QP (Eq. 4-5) for one robot and one control step.

    minimise   1/2 alpha |dq - J+ v_de|^2 + 1/2 beta |dq + q_c - q_de|^2 + dq^T Q dq
    subject to ln(d_env,a / lambda) + grad d_env,a . dq >= 0     (one row per arm a)
               ln(d_self / mu)      + grad d_self   . dq >= 0
               q_min <= q_c + dq <= q_max,   zeta_min <= dq <= zeta_max

With Q diagonal the Hessian is diag(alpha + beta + 2 q_diag) and the problem is exactly the
structure `solver.solve_box_qp` is built for. Rows sit in a fixed order: (env left, env right,
self), so shapes never change; a switched-off row is masked, not removed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from gms_jax import constants as C
from gms_jax.control.params import QPParams
from gms_jax.robot import DualArm, arm_fk, arm_point_jacobian, arm_tcp
from gms_jax.robot.spatial import damped_pinv, rotation_error

N_ROWS = 3  # the paper's rows: env left, env right, self


def n_rows(env_rows: int = 1, self_rows: int = 1, opposed: bool = False) -> int:
    """Constraint rows of a controller with env_rows per arm (twice that with `opposed`
    rows) and self_rows arm-arm rows."""
    return 2 * env_rows * (2 if opposed else 1) + self_rows


@struct.dataclass
class Distances:
    """Distances and gradients at q_c, as a `DistanceModel` gives them.

    Attributes:
        d_env: (2, k_env) per-arm distances to the cloud [m], ascending (+inf: no point);
            k_env = 1 is the paper's per-arm minimum.
        grad_env: (2, k_env, 14) gradients w.r.t. q.
        d_self: (k_self,) arm-arm distances [m], ascending; k_self = 1 is the minimum.
        grad_self: (k_self, 14) their gradients.
    """

    d_env: jax.Array
    grad_env: jax.Array
    d_self: jax.Array
    grad_self: jax.Array

    @property
    def d(self) -> jax.Array:
        """(R,) distances in row order (env left, env right, self)."""
        return jnp.concatenate([self.d_env.reshape(-1), self.d_self])

    @property
    def grad(self) -> jax.Array:
        """(R, 14) gradients in row order."""
        return jnp.concatenate([self.grad_env.reshape(-1, self.grad_env.shape[-1]), self.grad_self])

    def per_row(self, env, self_) -> jax.Array:
        """(R,) row-order vector with `env` on the env rows and `self_` on the self rows."""
        k_env, k_self = self.d_env.shape[1], self.d_self.shape[0]
        dtype = self.d_self.dtype
        return jnp.concatenate([jnp.full(2 * k_env, env, dtype), jnp.full(k_self, self_, dtype)])


def evaluate_distances(
    model,
    q: jax.Array,
    points: jax.Array,
    mask: jax.Array,
    env_rows: int = 1,
    self_rows: int = 1,
    opposed: bool = False,
) -> Distances:
    """Runs a `DistanceModel` at q: (14,) on a masked cloud (N, 3).

    env_rows / self_rows > 1 ask the model for its nearest parts as separate rows
    (`DistanceModel.env_rows` / `self_rows`); 1 is the paper's single minimum per constraint.
    `opposed` adds each env row's capsule's nearest point on its other side
    (`geometry.d_env_rows`; models whose `env_rows` take `opposed`).
    """
    if opposed:
        try:
            d_env, grad_env = model.env_rows(q, points, mask, env_rows, opposed=True)
        except (AttributeError, TypeError):
            raise ValueError(f"{type(model).__name__} gives no opposed env rows") from None
    elif env_rows == 1:
        d_env, grad_env = model.d_env(q, points, mask)
        d_env, grad_env = d_env[:, None], grad_env[:, None]
    elif hasattr(model, "env_rows"):
        d_env, grad_env = model.env_rows(q, points, mask, env_rows)
    else:
        raise ValueError(f"{type(model).__name__} gives one d_env row per arm (env_rows=1)")
    if self_rows == 1:
        d_self, grad_self = model.d_self(q)
        d_self, grad_self = d_self[None], grad_self[None]
    elif hasattr(model, "self_rows"):
        d_self, grad_self = model.self_rows(q, self_rows)
    else:
        raise ValueError(f"{type(model).__name__} gives one d_self row (self_rows=1)")
    return Distances(d_env=d_env, grad_env=grad_env, d_self=d_self, grad_self=grad_self)


@struct.dataclass
class QPProblem:
    """min 1/2 x^T diag(h) x + g^T x  s.t.  A x >= b (rows where row_mask),  lo <= x <= hi."""

    h: jax.Array
    g: jax.Array
    A: jax.Array
    b: jax.Array
    lo: jax.Array
    hi: jax.Array
    row_mask: jax.Array


def task_increment(
    robot: DualArm,
    params: QPParams,
    q: jax.Array,
    target_pos: jax.Array,
    target_rot: jax.Array,
) -> jax.Array:
    """The task term's joint increment J+ v_de (14,) [rad], clipped elementwise by task_clip.

    Args:
        q: (14,) current joints q_c [rad].
        target_pos: (2, 3) TCP targets, world [m].
        target_rot: (2, 3, 3) TCP target rotations world <- TCP.
    """

    def arm(arm_model, q_arm, p_star, r_star):
        frames = arm_fk(arm_model, q_arm)
        p, r = arm_tcp(arm_model, frames)
        jac = arm_point_jacobian(arm_model, frames, p, C.HAND_FRAME)
        v_de = params.task_gain * jnp.concatenate([p_star - p, rotation_error(r_star, r)])
        return damped_pinv(jac, params.pinv_damping) @ v_de

    dq = jax.vmap(arm)(robot.arms, q.reshape(2, -1), target_pos, target_rot).reshape(-1)
    return jnp.clip(dq, -params.task_clip, params.task_clip)


def joint_box(robot: DualArm, params: QPParams, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Bounds on dq from joint and per-period velocity limits, (14,) each.

    If q is already outside its limits the joint bound would exclude every zeta-feasible dq;
    the box then shrinks to the fastest move back (dq = zeta towards the limit).
    """
    lo = jnp.maximum(robot.q_min - q, params.dq_min)
    hi = jnp.minimum(robot.q_max - q, params.dq_max)
    return jnp.minimum(lo, params.dq_max), jnp.maximum(hi, params.dq_min)


def objective_terms(params: QPParams, q: jax.Array, q_de: jax.Array, dq_task: jax.Array):
    """Diagonal Hessian h (14,) and linear term g (14,) of the paper's objective."""
    h = params.alpha + params.beta + 2.0 * params.q_diag
    g = -params.alpha * dq_task + params.beta * (q - q_de)
    return h, g


BARRIERS = ("paper", "log")


def barrier_rows(
    params: QPParams, dist: Distances, barrier: str = "paper"
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Log-barrier rows (Eq. 5): A (R, 14), b (R,), on (R,) bool, in row order.

    `paper`: ln(d / lambda) + grad d . dq >= 0, as the paper writes it. The log is
    dimensionless and grad d . dq is in metres, so the row lets d fall to about
    d - ln(d / lambda) [m]: near lambda = 0.1 m that is ~10x the margin (d - lambda) past it,
    and below ~0.93 lambda no 0.01 rad step can satisfy it.
    `log`: ln(d / lambda) + (grad d / d) . dq >= 0, the first-order expansion of
    ln(d(q + dq) / lambda) >= 0 (d falls at most to ~lambda); this is also the row whose
    re-linearisation (`sqp` mode) is Newton's method on the nonlinear constraint.

    Distances below d_floor (penetration) are clamped, so the row demands the largest escape
    the box allows.
    """
    if barrier not in BARRIERS:
        raise ValueError(f"barrier must be one of {BARRIERS}, got {barrier!r}")
    threshold = dist.per_row(params.lambda_env, params.mu_self)
    activation = dist.per_row(params.activation_env, params.activation_self)
    d = dist.d
    d_safe = jnp.maximum(jnp.where(jnp.isfinite(d), d, 1.0), params.d_floor)
    b = -jnp.log(d_safe / threshold)
    on = jnp.isfinite(d) & (d < activation)
    A = dist.grad / d_safe[:, None] if barrier == "log" else dist.grad
    return A, jnp.where(on, b, 0.0), on


def cbf_rows(params: QPParams, dist: Distances) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Discrete CBF rows of the CBF-QP baseline: b = d - lambda, b(k+1) >= (1 - K) b(k),
    linearised: grad . dq >= -K (d - lambda). A (R, 14), b (R,), on (R,)."""
    threshold = dist.per_row(params.lambda_env, params.mu_self)
    activation = dist.per_row(params.activation_env, params.activation_self)
    d = dist.d
    on = jnp.isfinite(d) & (d < activation)
    return dist.grad, jnp.where(on, -params.cbf_k * (d - threshold), 0.0), on


def assemble(
    robot: DualArm,
    params: QPParams,
    q: jax.Array,
    q_de: jax.Array,
    dq_task: jax.Array,
    rows: tuple[jax.Array, jax.Array, jax.Array],
) -> QPProblem:
    """The QP of one step from the objective pieces and a set of rows (A, b, on)."""
    h, g = objective_terms(params, q, q_de, dq_task)
    lo, hi = joint_box(robot, params, q)
    A, b, on = rows
    return QPProblem(h=h, g=g, A=A, b=b, lo=lo, hi=hi, row_mask=on)
