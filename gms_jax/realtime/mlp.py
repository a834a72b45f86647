"""The distance networks in numpy: forward over many points, backward to the joints.

Same function as `gms_jax.distance.nets.DistanceMLP`: joint features x = 2 (q - lo) / (hi - lo)
- 1 (and, with `sincos` or `kinematic`, [x, sin q, cos q]), concatenated with the `extra`
inputs: for the env network a point in the arm's base frame (or, `kinematic`, the point in the
9 link frames), for a `kinematic` self network the 576 keypoint distances (the caller computes
these: `realtime.features`); then Dense layers with the activation and a linear output layer.

The first layer is split into its joint rows and its extra rows: the joint part
(features @ W_q + b) is one vector per arm and step, the extra part one (P, n_extra) x
(n_extra, H) product, so a step costs what P points through the hidden layers cost. `grad_q`
backpropagates chosen outputs at chosen points to the joint angles (the QP's row gradients);
for a `kinematic` network `input_grad` also returns the gradient w.r.t. the extra inputs, which
the caller takes through the forward kinematics.

A `pairwise` self network (`NetConfig.pairwise`) reads no joint features: its one MLP runs on
the 144 rows [the pair's four keypoint distances] (+ the pair's embedding in the first layer),
and the backward pass runs only for the pairs asked for.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any

import numpy as np

from gms_jax import constants as C

_SQRT_2_OVER_PI = np.sqrt(2.0 / np.pi)
_PAIR_KEYPOINTS = np.asarray(C.PAIR_KEYPOINTS)  # (144, 4)


def _sigmoid(x):
    """1 / (1 + exp(-x)) in x's dtype, in place on one buffer: ~30 % faster than the tanh form
    in float32, whose tanh is ~1.5x exp here; exp's argument is capped at 80 (no overflow
    warning in float32, and sigmoid(-80) ~ 2e-35 is 0 to float32's resolution of the output)."""
    s = np.negative(x)
    np.minimum(s, 80.0, out=s)
    np.exp(s, out=s)
    s += 1.0
    return np.reciprocal(s, out=s)


def _act(name: str, x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Activation (flax.linen's definitions) at x, and the transcendental part that
    `_act_grad` reuses (silu, softplus: the sigmoid; tanh, gelu: the tanh; else None), so the
    backward pass evaluates no transcendental function (~2-3 ns per float32 element here)."""
    if name == "silu":
        s = _sigmoid(x)
        return x * s, s
    if name == "relu":
        return np.maximum(x, 0.0), None
    if name == "leaky_relu":
        return np.where(x >= 0, x, 0.01 * x), None
    if name == "tanh":
        t = np.tanh(x)
        return t, t
    if name == "softplus":
        return np.logaddexp(x, 0.0), _sigmoid(x)
    if name == "gelu":  # the tanh approximation (flax's default)
        t = np.tanh(_SQRT_2_OVER_PI * (x + 0.044715 * x**3))
        return 0.5 * x * (1.0 + t), t
    raise ValueError(f"unknown activation {name!r}")


def _act_grad(name: str, x: np.ndarray, aux: Any) -> np.ndarray:
    """Derivative of `_act` at x, from its `aux` there."""
    if name == "silu":
        return aux * (1.0 + x * (1.0 - aux))
    if name == "relu":
        return (x > 0).astype(x.dtype)
    if name == "leaky_relu":
        return np.where(x >= 0, 1.0, 0.01)
    if name == "tanh":
        return 1.0 - aux * aux
    if name == "softplus":
        return aux
    if name == "gelu":
        du = _SQRT_2_OVER_PI * (1.0 + 3 * 0.044715 * x * x)
        return 0.5 * (1.0 + aux) + 0.5 * x * (1.0 - aux * aux) * du
    raise ValueError(f"unknown activation {name!r}")


@functools.cache
def _padded(k: int, multiple: int = 8) -> np.ndarray:
    """Indices 0 .. k - 1, then k - 1 repeated up to the next multiple of `multiple`."""
    return np.minimum(np.arange(-(-k // multiple) * multiple), k - 1)


@dataclass(frozen=True, eq=False)
class NumpyMLP:
    """A distance network from its bundle entry.

    Attributes:
        kind: `env` or `self`.
        features: `raw`, `sincos` or `kinematic`.
        activation: activation name.
        q_lo, q_hi: (n,) joint normalisation bounds [rad].
        kernels, biases: per Dense layer, (in, out) and (out,).
        link_heads: an env network with capsule heads: per link, its first and second head
            (the link's output is their minimum, `per_link`); None: one output per link.
        pair_embedding: a `pairwise` self network's (144, H) pair embedding (module
            docstring); None for the others.
    """

    kind: str
    features: str
    activation: str
    q_lo: np.ndarray
    q_hi: np.ndarray
    kernels: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    link_heads: tuple[tuple[int, ...], tuple[int, ...]] | None = None
    pair_embedding: np.ndarray | None = None

    @property
    def n_joints(self) -> int:
        return self.q_lo.shape[0]

    @property
    def pairwise(self) -> bool:
        return self.pair_embedding is not None

    @property
    def n_outputs(self) -> int:
        if self.pair_embedding is not None:
            return self.pair_embedding.shape[0]
        return self.kernels[-1].shape[1]

    @property
    def kinematic(self) -> bool:
        return self.features == "kinematic"

    @property
    def n_features(self) -> int:
        return self.n_joints * (1 if self.features == "raw" else 3)

    def _features(self, q: np.ndarray) -> np.ndarray:
        """(B, n) joints -> (B, n_features)."""
        x = 2.0 * (q - self.q_lo) / (self.q_hi - self.q_lo) - 1.0
        if self.features != "raw":
            return np.concatenate([x, np.sin(q), np.cos(q)], axis=-1)
        return x

    def _feature_grad(self, q: np.ndarray, g: np.ndarray) -> np.ndarray:
        """Chain rule through the features: g (k, n_features) at q (k, n) -> (k, n)."""
        n = self.n_joints
        out = g[:, :n] * (2.0 / (self.q_hi - self.q_lo))
        if self.features != "raw":
            out += g[:, n : 2 * n] * np.cos(q) - g[:, 2 * n :] * np.sin(q)
        return out

    def astype(self, dtype) -> NumpyMLP:
        """The same network computing in `dtype` (float32 halves the cost of a step; the
        weights are trained in float32)."""
        cast = lambda xs: tuple(np.asarray(x, dtype) for x in xs)  # noqa: E731
        embedding = None if self.pair_embedding is None else self.pair_embedding.astype(dtype)
        return dataclasses.replace(self, kernels=cast(self.kernels), biases=cast(self.biases),
                                   pair_embedding=embedding)  # fmt: skip

    @property
    def dtype(self):
        return self.kernels[0].dtype

    def forward(self, q: np.ndarray, extra: np.ndarray | None = None, owner=None, pairs=None):
        """Outputs and the cache for `grad_q`.

        Args:
            q: (B, n_joints) joint angles [rad] (B = 2 arms for env, 1 for self).
            extra: the inputs after the joint features (module docstring): env (P, 3) points
                in the base frame of arm owner[j] [m] or (P, 27) link-frame coordinates; a
                kinematic self network (B, 576).
            owner: env only, (P,) int index into q of each point.
            pairs: a pairwise network only: the pair indices (m,) to evaluate (None: all 144).

        Returns:
            (P, 9) for env or (B, 1 or 144, or m of a pairwise network's `pairs`) for self,
            and the cache (pre-activations).
        """
        if self.pairwise:
            if extra is None:
                raise ValueError("a pairwise network needs the keypoint distances (extra)")
            return self._pairwise_forward(q, extra, pairs)
        f = self._features(q).astype(self.dtype)
        w0, b0 = self.kernels[0], self.biases[0]
        nf = self.n_features
        pre = f @ w0[:nf] + b0
        if extra is not None:
            pre = (pre if owner is None else pre[owner]) + extra.astype(self.dtype) @ w0[nf:]
        h, pres, auxes = self._hidden(pre)
        q_rows = q if owner is None else q[owner]
        return h @ self.kernels[-1] + self.biases[-1], (q_rows, pres, auxes)

    def _hidden(self, pre: np.ndarray):
        """The hidden layers from the first layer's pre-activation: the last hidden output,
        and every layer's pre-activation and `_act` aux (the backward pass's cache)."""
        h, aux = _act(self.activation, pre)
        pres, auxes = [pre], [aux]
        for w, b in zip(self.kernels[1:-1], self.biases[1:-1], strict=True):
            pre = h @ w + b
            h, aux = _act(self.activation, pre)
            pres.append(pre)
            auxes.append(aux)
        return h, pres, auxes

    def _pairwise_forward(self, q: np.ndarray, extra: np.ndarray, pairs=None):
        """`forward` of a pairwise network: (B, 144), or (B, m) for the m `pairs`, and the
        cache (which records the pairs)."""
        if pairs is None:
            keypoints, bias = _PAIR_KEYPOINTS, self._pair_bias
        else:
            keypoints, bias = _PAIR_KEYPOINTS[pairs], self._pair_bias[pairs]
        x = extra.astype(self.dtype)[:, keypoints]  # (B, 144 or m, 4)
        h, pres, auxes = self._hidden(x @ self.kernels[0] + bias)
        return h @ self.kernels[-1][:, 0] + self.biases[-1][0], (q, pres, auxes, pairs)

    @functools.cached_property
    def _pair_bias(self) -> np.ndarray:
        """(144, H): the first layer's bias plus each pair's embedding, built once."""
        assert self.pair_embedding is not None
        return self.biases[0] + self.pair_embedding

    def _pairwise_grad(self, cache, rows: np.ndarray, pairs: np.ndarray):
        """`input_grad` of a pairwise network: zeros (k, 14) (no joint features) and the
        gradients (k, 576) w.r.t. the keypoint distances, each row's four entries; `pairs`
        index the forward pass's outputs (its own `pairs`, if it had some)."""
        _, pres, auxes, evaluated = cache
        k = pairs.shape[0]
        g = np.broadcast_to(self.kernels[-1][:, 0], (k, self.kernels[-1].shape[0]))
        for i in range(len(pres) - 1, -1, -1):
            pre, aux = pres[i][rows, pairs], auxes[i]
            g = g * _act_grad(self.activation, pre, None if aux is None else aux[rows, pairs])
            g = g @ self.kernels[i].T
        dx = np.zeros((k, (2 * C.N_CAPSULES) ** 2))  # the keypoint distances
        which = pairs if evaluated is None else evaluated[pairs]
        np.put_along_axis(dx, _PAIR_KEYPOINTS[which], g, axis=1)
        return np.zeros((k, self.n_joints)), dx

    @functools.cached_property
    def _link_heads(self) -> tuple[np.ndarray, np.ndarray] | None:
        """`link_heads` as index arrays, built once (not on every step)."""
        if self.link_heads is None:
            return None
        return np.asarray(self.link_heads[0]), np.asarray(self.link_heads[1])

    def per_link(self, out: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Env outputs (P, n_outputs) -> per-link distances (P, 9) and, for capsule heads, the
        head (P, 9) each comes from (the output index `input_grad` takes; None otherwise)."""
        if self._link_heads is None:
            return out, None
        first, second = self._link_heads
        a, b = out[:, first], out[:, second]
        from_second = b < a
        return np.where(from_second, b, a), np.where(from_second, second, first)

    def input_grad(self, cache, rows: np.ndarray, outputs: np.ndarray):
        """For each j, d output[rows[j], outputs[j]] w.r.t. the row's own joints through the
        joint features (k, n), and (`kinematic` only, else None) w.r.t. the extra inputs
        (k, n_extra).

        The backward pass multiplies each (in, out) kernel as stored by the (out, k)
        cotangents, W @ G, k padded to a multiple of 8 with copies of the last row: OpenBLAS's
        small-matrix kernels take 8 columns faster than 3 to 6, and W @ G reads the forward
        pass's weights in their own layout (one copy in cache; G^T @ W^T costs ~1.7x)."""
        if self.pairwise:
            return self._pairwise_grad(cache, rows, outputs)
        q_rows, pres, auxes = cache
        k = rows.shape[0]
        if k % 8:
            padded = _padded(k)
            rows, outputs = rows[padded], outputs[padded]
        nf = self.n_features
        first = self.kernels[0] if self.kinematic else self.kernels[0][:nf]
        g = self.kernels[-1][:, outputs].T  # (k, H)
        one = pres[0].shape[0] == 1  # a single input (d_self): its derivatives broadcast
        for i in range(len(pres) - 1, -1, -1):
            pre, aux = pres[i], auxes[i]
            if not one:
                pre, aux = pre[rows], None if aux is None else aux[rows]
            g = g * _act_grad(self.activation, pre, aux)
            g = ((first if i == 0 else self.kernels[i]) @ g.T).T
        g = g[:k].astype(np.float64)
        dq = self._feature_grad(q_rows[rows[:k]], g[:, :nf])
        return dq, (g[:, nf:] if self.kinematic else None)

    def grad_q(self, cache, rows: np.ndarray, outputs: np.ndarray) -> np.ndarray:
        """d output[rows[j], outputs[j]] / dq (of the row's own joints) for each j: (k, n);
        for a network whose extra inputs do not depend on q (not `kinematic`)."""
        if self.kinematic:
            raise ValueError("a kinematic network's q-gradient needs the chain: input_grad")
        return self.input_grad(cache, rows, outputs)[0]

    def smallest(self, q: np.ndarray, k: int = 1, extra=None, extra_grad=None, gate=None,
                 pairs=None):  # fmt: skip
        """The k smallest outputs (k,) ascending (ties: the lower index first, as
        `jax.lax.top_k`) and their gradients (k, n_joints) at q (n_joints,): d_self rows, the
        k nearest capsule pairs of a pair-head network (as `LearnedDistance.self_rows`).
        A kinematic network takes its `extra` (n_extra,) at q and `extra_grad`, the map of
        extra-input gradients (k, n_extra) to joint gradients (k, n_joints). Outputs at or
        above `gate` come back as +inf with zero gradients, and cost no backward pass. A
        pairwise network evaluates only `pairs` (ascending pair indices; None: all), the
        others taken as +inf (the caller's bound says none of them is among the k smallest
        outputs below the gate); fewer than k give +inf rows."""
        if pairs is not None and not self.pairwise:
            raise ValueError("pairs are for a pairwise network")
        d = np.full(k, np.inf)
        dq = np.zeros((k, self.n_joints))
        if pairs is not None and pairs.size == 0:
            return d, dq
        out, cache = self.forward(q[None], None if extra is None else extra[None],
                                  pairs=pairs)  # fmt: skip
        j = np.argsort(out[0], kind="stable")[:k]
        d[: j.size] = out[0, j]
        if gate is not None:
            near = d[: j.size] < gate
            d[: j.size][~near] = np.inf
            j = j[near]
        if j.size:
            g, dx = self.input_grad(cache, np.zeros(j.size, int), j)
            dq[: j.size] = g if dx is None else g + extra_grad(dx)
        return d, dq

    def value_and_grad(self, q: np.ndarray) -> tuple[float, np.ndarray]:
        """The smallest output (d_self: the single output, or the nearest capsule pair of a
        pair-head network) and its gradient (n_joints,) at q (n_joints,)."""
        d, g = self.smallest(q, 1)
        return float(d[0]), g[0]
