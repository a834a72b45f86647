"""`LearnedDistance`: the `DistanceModel` of the trained networks, used unchanged by the QP,
the baselines and the rollouts.

d_env: the cloud is moved into each arm's base frame, the env network runs on every point
(batched), invalid points are masked, and each link's minimum over the points is taken; the
arm's d_env is the smallest link minimum. Gradients w.r.t. q by autodiff at the minimising
point (envelope theorem: the gradient of a minimum is that of its minimiser), so a row costs
one network backward pass, not one per point. `env_rows(k)` gives the k nearest links, each
from the network's own per-link output. d_self: the smallest output of the self network and its
autodiff gradient; a pair-head network (one output per capsule pair) also gives `self_rows(k)`,
the k nearest pairs as separate rows, as the exact model does (`max_self_rows`: 144, else 1).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
from flax import struct

from gms_jax import constants as C
from gms_jax.distance.checkpoint import Checkpoint, load_checkpoint
from gms_jax.distance.nets import DistanceMLP, min_distance
from gms_jax.geometry.oracle import check_cloud
from gms_jax.robot import geometry_hash
from gms_jax.robot.kinematics import check_q
from gms_jax.robot.model import DualArm


@struct.dataclass
class LearnedDistance:
    """`DistanceModel` from an env and a self network (see the module docstring).

    Attributes:
        robot: the `DualArm` (base transforms for the cloud).
        env_net, self_net: the Flax modules (static).
        env_params, self_params: their weights.
    """

    robot: DualArm
    env_params: object
    self_params: object
    env_net: DistanceMLP = struct.field(pytree_node=False)
    self_net: DistanceMLP = struct.field(pytree_node=False)

    @classmethod
    def from_checkpoints(cls, robot: DualArm, env: Path | Checkpoint, self_: Path | Checkpoint):
        """Loads (or takes) both checkpoints, refusing any made for another robot geometry."""
        ghash = geometry_hash(robot)
        e = env if isinstance(env, Checkpoint) else load_checkpoint(env, "env", ghash)
        s = self_ if isinstance(self_, Checkpoint) else load_checkpoint(self_, "self", ghash)
        if e.manifest["geometry_hash"] != ghash or s.manifest["geometry_hash"] != ghash:
            raise ValueError("a checkpoint was trained for another robot geometry")
        cast = lambda p: jax.tree.map(lambda x: x.astype(robot.dtype), p)  # noqa: E731
        return cls(robot=robot, env_params=cast(e.params), self_params=cast(s.params),
                   env_net=e.net, self_net=s.net)  # fmt: skip

    # ---- env --------------------------------------------------------------------------------

    def _link_minima(self, q, points, mask):
        """Per arm and link: minimum over valid points (2, 9), the minimising point index."""
        q = check_q(q).astype(self.robot.dtype)
        points, valid = check_cloud(points, mask)
        points = points.astype(self.robot.dtype)
        arms = self.robot.arms

        def arm(q_arm, base_pos, base_rot):
            local = (points - base_pos) @ base_rot  # world -> base: R^T (p - t)
            out = self.env_net.apply(self.env_params, q_arm, local)  # (N, 9)
            out = jnp.where(valid[:, None], out, jnp.inf)
            idx = jnp.argmin(out, axis=0)  # (9,)
            return out[idx, jnp.arange(C.N_FRAMES)], local[idx]

        d, p_star = jax.vmap(arm)(q.reshape(2, -1), arms.base_pos, arms.base_rot)
        return q, d, p_star

    def _link_grads(self, q_arms, p_star, links):
        """Gradient (2, k, 7) of link `links[a, j]`'s output at its minimising point."""

        def one(q_arm, p, link):
            return jax.grad(lambda x: self.env_net.apply(self.env_params, x, p)[link])(q_arm)

        per_arm = jax.vmap(one, in_axes=(None, 0, 0))
        return jax.vmap(per_arm)(q_arms, jnp.take_along_axis(p_star, links[..., None], 1), links)

    def env_rows(self, q, points, mask, k):
        """The k nearest links per arm: d (2, k) ascending, gradients (2, k, 14)."""
        if not 1 <= k <= C.N_FRAMES:
            raise ValueError(f"k must be in [1, {C.N_FRAMES}] links, got {k}")
        q, d, p_star = self._link_minima(q, points, mask)
        neg, links = jax.lax.top_k(-d, k)  # (2, k)
        g = self._link_grads(q.reshape(2, -1), p_star, links)
        g = jnp.where(jnp.isfinite(neg)[..., None], g, 0.0)
        zero = jnp.zeros_like(g)
        grad = jnp.stack(
            [jnp.concatenate([g[0], zero[0]], -1), jnp.concatenate([zero[1], g[1]], -1)]
        )
        return -neg, grad

    def d_env(self, q, points, mask):
        d, grad = self.env_rows(q, points, mask, 1)
        return d[:, 0], grad[:, 0]

    # ---- self -------------------------------------------------------------------------------

    @property
    def max_self_rows(self) -> int:
        """Arm-arm rows the self network can give: one per output."""
        return self.self_net.cfg.n_outputs

    def d_self(self, q):
        q = check_q(q).astype(self.robot.dtype)
        net, params = self.self_net, self.self_params
        return jax.value_and_grad(lambda x: min_distance(net.apply(params, x)))(q)

    def self_rows(self, q, k):
        """The k smallest outputs (k,) ascending [m] and their gradients (k, 14): the k nearest
        capsule pairs of a pair-head network."""
        if not 1 <= k <= self.max_self_rows:
            raise ValueError(f"k must be in [1, {self.max_self_rows}] for this self network "
                             f"(pair_heads={self.self_net.cfg.pair_heads}), got {k}")  # fmt: skip
        q = check_q(q).astype(self.robot.dtype)
        net, params = self.self_net, self.self_params
        neg, idx = jax.lax.top_k(-net.apply(params, q), k)
        grads = jax.vmap(lambda i: jax.grad(lambda x: net.apply(params, x)[i])(q))(idx)
        return -neg, grads
