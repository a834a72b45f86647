"""The distance networks (Flax): d_env per arm and link, d_self between the arms.

`EnvDistanceNet`: one arm's 7 joint angles and a point in that arm's base frame -> one signed
distance per link (FACTS 8: per-link outputs, as Koptev et al., give better gradients than one
minimum); the arm-to-point distance is their minimum. Both FR3 arms are the same robot in their
own base frames, so one network serves both (the base transforms live in the `DualArm`).
`SelfDistanceNet`: the 14 joint angles -> the minimum arm-arm distance, specific to the robot's
base transform (its geometry hash is in every checkpoint manifest). With `pair_heads`, one
output per (left capsule, right capsule) pair (12 x 12, row-major) whose minimum is d_self: the
per-pair analogue of the per-link env outputs, each a smoother function of fewer joints than
the minimum. Consumers take the minimum over the outputs (`min_distance`) for either head.
With `capsule_heads` (env), one head per capsule (12: links 5, 7 and the hand are two capsules
each) and the per-link output is the minimum of its link's heads, computed inside the network:
a link of two capsules has a crease where the two capsules' distances cross (inside the
robot above all), which one smooth output cannot follow but the minimum of two smooth heads
can; the network still returns 9 per-link outputs, and `per_capsule=True` gives the heads
(trained on per-capsule labels).
With `pairwise` (self, kinematic features, pair heads), each pair's output comes from one MLP
of `hidden`, its weights shared by the 144 pairs, on that pair's own inputs only: the four
distances between its capsules' endpoints (left a, b to right a, b) and a learned embedding of
the pair (its radii and lengths, which the four distances do not say). Two segments of fixed
lengths are fixed up to a rigid motion by those four distances, so their distance is a
function of them alone: the shared MLP learns one 4-input function per pair instead of one
network mapping 576 inputs to 144 outputs through 256 units.

Joint inputs are normalised by the limits to [-1, 1] (x = 2 (q - lo) / (hi - lo) - 1) and, with
`features="sincos"`, expanded to [x, sin q, cos q] (FACTS 8). Points enter in metres. With
`features="kinematic"` the network also runs the arm's forward kinematics on its input and sees
[x, sin q, cos q] plus the point in every link frame (env) or the distances between the arms'
keypoints (self); see `kinematic.py`. Such a network carries its `KinematicChain`.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from gms_jax import constants as C
from gms_jax.distance.kinematic import KinematicChain, env_point_features, self_features

ACTIVATIONS = {
    "relu": nn.relu,
    "leaky_relu": nn.leaky_relu,
    "silu": nn.silu,
    "gelu": nn.gelu,
    "softplus": nn.softplus,
    "tanh": nn.tanh,
}
FEATURES = ("raw", "sincos", "kinematic")
KINDS = ("env", "self")


@dataclass(frozen=True)
class NetConfig:
    """Architecture of a distance network (static; stored in every manifest).

    Attributes:
        kind: `env` (per-link d_env of one arm) or `self` (arm-arm d_self).
        hidden: widths of the hidden layers (the paper: 4 x 256).
        activation: one of ACTIVATIONS. `silu` by default: smooth, so the gradient the QP uses
            is continuous (ReLU networks have piecewise-constant input gradients).
        features: `raw` (normalised joints), `sincos` ([x, sin q, cos q], FACTS 8) or
            `kinematic` (sincos plus forward-kinematics features, `kinematic.py`).
        pair_heads: `self` only: one output per capsule pair instead of the minimum alone.
        capsule_heads: `env` only: one head per capsule, each link's output the minimum of
            its heads (module docstring).
        pairwise: `self` only (with `kinematic` features and `pair_heads`): `hidden` is one
            MLP shared by the capsule pairs, each on its four endpoint distances and a learned
            pair embedding (module docstring).
    """

    kind: str = "env"
    hidden: Sequence[int] = field(default_factory=lambda: (256, 256, 256, 256))
    activation: str = "silu"
    features: str = "sincos"
    pair_heads: bool = False
    capsule_heads: bool = False
    pairwise: bool = False

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"net.kind must be one of {KINDS}, got {self.kind!r}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(
                f"net.activation must be one of {tuple(ACTIVATIONS)}, got {self.activation!r}"
            )
        if self.features not in FEATURES:
            raise ValueError(f"net.features must be one of {FEATURES}, got {self.features!r}")
        hidden = tuple(int(h) for h in self.hidden)
        if not hidden or min(hidden) < 1:
            raise ValueError(f"net.hidden must be a non-empty list of widths >= 1, got {hidden}")
        object.__setattr__(self, "hidden", hidden)
        if self.pair_heads and self.kind != "self":
            raise ValueError("net.pair_heads is for the self network (env has per-link outputs)")
        if self.capsule_heads and self.kind != "env":
            raise ValueError("net.capsule_heads is for the env network (self has pair_heads)")
        if self.pairwise and not (self.kind == "self" and self.pair_heads
                                  and self.features == "kinematic"):  # fmt: skip
            raise ValueError(
                "net.pairwise is for a self network with net.pair_heads and "
                "net.features=kinematic (it reads each pair's keypoint distances)"
            )

    @property
    def n_joints(self) -> int:
        return 7 if self.kind == "env" else C.N_JOINTS

    @property
    def n_outputs(self) -> int:
        """Outputs of the network's function (env: one per link)."""
        if self.kind == "env":
            return C.N_FRAMES
        return C.N_CAPSULES**2 if self.pair_heads else 1

    @property
    def n_heads(self) -> int:
        """Width of the output layer (`n_outputs` unless `capsule_heads`)."""
        return C.N_CAPSULES if self.capsule_heads else self.n_outputs

    def to_dict(self) -> dict:
        return {**asdict(self), "hidden": list(self.hidden)}


def min_distance(outputs: jax.Array) -> jax.Array:
    """(..., n_outputs) network outputs -> (...) the distance they stand for (their minimum:
    env over links, self over capsule pairs or the single output)."""
    return outputs.min(axis=-1)


def capsule_to_link(heads: jax.Array) -> jax.Array:
    """(..., 12) per-capsule distances -> (..., 9) per link (the minimum over its capsules)."""
    first, second = C.LINK_CAPSULES
    return jnp.minimum(heads[..., list(first)], heads[..., list(second)])


PAIR_EMBED_STD = 0.5  # initial spread of the pairwise network's pair embedding


def pair_inputs(distances: jax.Array) -> jax.Array:
    """(..., 576) keypoint distances (`kinematic.self_features`) -> (..., 144, 4): per pair
    (left capsule i, right capsule j), row-major, its four endpoint distances
    (`constants.PAIR_KEYPOINTS`)."""
    return distances[..., np.asarray(C.PAIR_KEYPOINTS)]


def joint_features(q: jax.Array, q_lo: jax.Array, q_hi: jax.Array, features: str) -> jax.Array:
    """(..., n) joint angles -> network input features (..., n or 3n)."""
    x = 2.0 * (q - q_lo) / (q_hi - q_lo) - 1.0
    if features in ("sincos", "kinematic"):
        return jnp.concatenate([x, jnp.sin(q), jnp.cos(q)], axis=-1)
    return x


class DistanceMLP(nn.Module):
    """MLP on [joint features, point]: `EnvDistanceNet` (point given) or `SelfDistanceNet`.

    Attributes:
        cfg: the `NetConfig`.
        q_lo, q_hi: joint normalisation bounds (tuples, static) [rad].
        chain: the robot's `KinematicChain` (`features="kinematic"` only, else None).
    """

    cfg: NetConfig
    q_lo: tuple[float, ...]
    q_hi: tuple[float, ...]
    chain: KinematicChain | None = None

    @nn.compact
    def __call__(
        self,
        q: jax.Array,
        point: jax.Array | None = None,
        per_capsule: bool = False,
        pairs: jax.Array | None = None,
    ) -> jax.Array:
        """q (..., n_joints) [rad], point (..., 3) [m] for `env` -> (..., n_outputs) [m], or
        with `per_capsule` (a `capsule_heads` network) the heads (..., 12) [m]; a `pairwise`
        network with `pairs` (..., m) (int, pair indices) only those pairs' outputs (..., m)."""
        if per_capsule and not self.cfg.capsule_heads:
            raise ValueError("per_capsule needs a network with net.capsule_heads")
        if pairs is not None and not self.cfg.pairwise:
            raise ValueError("pairs selects outputs of a net.pairwise network")
        lo = jnp.asarray(self.q_lo, q.dtype)
        hi = jnp.asarray(self.q_hi, q.dtype)
        x = joint_features(q, lo, hi, self.cfg.features)
        chain = self.chain
        kinematic = self.cfg.features == "kinematic"
        if kinematic and chain is None:
            raise ValueError("a kinematic-feature network needs its KinematicChain")
        if self.cfg.kind == "env":
            if point is None:
                raise ValueError("EnvDistanceNet needs a point (..., 3) in the arm's base frame")
            p = env_point_features(chain, q, point) if chain is not None else point
            batch = jnp.broadcast_shapes(x.shape[:-1], p.shape[:-1])
            x = jnp.concatenate(
                [jnp.broadcast_to(x, (*batch, x.shape[-1])),
                 jnp.broadcast_to(p, (*batch, p.shape[-1]))],
                axis=-1,
            )  # fmt: skip
        elif self.cfg.pairwise:
            assert chain is not None  # kinematic features (NetConfig checks)
            x = pair_inputs(self_features(chain, q))  # (..., 144, 4)
            if pairs is not None:
                x = jnp.take_along_axis(x, pairs[..., None], axis=-2)  # (..., m, 4)
        elif chain is not None:
            x = jnp.concatenate([x, self_features(chain, q)], axis=-1)
        act = ACTIVATIONS[self.cfg.activation]
        # The platform's fast matmul (TF32 on a recent NVIDIA GPU), not the library-wide
        # `highest` of gms_jax.numerics: the weights are fitted to ~mm, not to float32 bits.
        dense = functools.partial(nn.Dense, precision=jax.lax.Precision.DEFAULT)
        if self.cfg.pairwise:
            width, *rest = self.cfg.hidden
            embed = self.param("pair_embedding", nn.initializers.normal(PAIR_EMBED_STD),
                               (C.N_CAPSULES**2, width), x.dtype)  # fmt: skip
            x = act(dense(width)(x) + (embed if pairs is None else embed[pairs]))
            for width in rest:
                x = act(dense(width)(x))
            return dense(1)(x)[..., 0]
        for width in self.cfg.hidden:
            x = act(dense(width)(x))
        out = dense(self.cfg.n_heads)(x)
        return out if per_capsule or not self.cfg.capsule_heads else capsule_to_link(out)


def make_net(cfg: NetConfig, q_lo, q_hi, chain: KinematicChain | None = None) -> DistanceMLP:
    """The network of `cfg` with joint normalisation bounds q_lo, q_hi (sequences) [rad]; `chain`
    is required for (and kept only by) `features="kinematic"`."""
    lo = tuple(float(v) for v in q_lo)
    hi = tuple(float(v) for v in q_hi)
    if len(lo) != cfg.n_joints or len(hi) != cfg.n_joints:
        raise ValueError(f"q_lo / q_hi must have {cfg.n_joints} entries for a {cfg.kind} net")
    if cfg.features == "kinematic" and chain is None:
        raise ValueError("net.features=kinematic needs the robot's KinematicChain")
    return DistanceMLP(cfg=cfg, q_lo=lo, q_hi=hi,
                       chain=chain if cfg.features == "kinematic" else None)  # fmt: skip
