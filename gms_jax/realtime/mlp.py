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
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np

_SQRT_2_OVER_PI = np.sqrt(2.0 / np.pi)


def _sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def _act(name: str, x: np.ndarray) -> np.ndarray:
    """Activation (flax.linen's definitions)."""
    if name == "silu":
        return x * _sigmoid(x)
    if name == "relu":
        return np.maximum(x, 0.0)
    if name == "leaky_relu":
        return np.where(x >= 0, x, 0.01 * x)
    if name == "tanh":
        return np.tanh(x)
    if name == "softplus":
        return np.logaddexp(x, 0.0)
    if name == "gelu":  # the tanh approximation (flax's default)
        return 0.5 * x * (1.0 + np.tanh(_SQRT_2_OVER_PI * (x + 0.044715 * x**3)))
    raise ValueError(f"unknown activation {name!r}")


def _act_grad(name: str, x: np.ndarray) -> np.ndarray:
    """Derivative of `_act` at x."""
    if name == "silu":
        s = _sigmoid(x)
        return s * (1.0 + x * (1.0 - s))
    if name == "relu":
        return (x > 0).astype(x.dtype)
    if name == "leaky_relu":
        return np.where(x >= 0, 1.0, 0.01)
    if name == "tanh":
        t = np.tanh(x)
        return 1.0 - t * t
    if name == "softplus":
        return _sigmoid(x)
    if name == "gelu":
        t = np.tanh(_SQRT_2_OVER_PI * (x + 0.044715 * x**3))
        du = _SQRT_2_OVER_PI * (1.0 + 3 * 0.044715 * x * x)
        return 0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * du
    raise ValueError(f"unknown activation {name!r}")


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
    """

    kind: str
    features: str
    activation: str
    q_lo: np.ndarray
    q_hi: np.ndarray
    kernels: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    link_heads: tuple[tuple[int, ...], tuple[int, ...]] | None = None

    @property
    def n_joints(self) -> int:
        return self.q_lo.shape[0]

    @property
    def n_outputs(self) -> int:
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
        return dataclasses.replace(self, kernels=cast(self.kernels), biases=cast(self.biases))

    @functools.cached_property
    def _backward_kernels(self) -> tuple[np.ndarray, ...]:
        """Transposed views of the kernels (the first one cut to the joint-feature rows unless
        the extra inputs depend on q, `kinematic`): the backward pass reads the forward pass's
        arrays (BLAS transposes them), so a step keeps one copy of the weights in cache, not
        two (a transposed copy cost ~2x per step). A kinematic network's first kernel is the
        exception, a contiguous transposed copy: OpenBLAS's transposed path is slow for its
        wide (576 + 42)-row kernel (60 vs 10 us at 4 rows x 128)."""
        if self.kinematic:
            first = np.ascontiguousarray(self.kernels[0].T)
        else:
            first = self.kernels[0][: self.n_features].T
        return (first, *(k.T for k in self.kernels[1:]))

    @property
    def dtype(self):
        return self.kernels[0].dtype

    def forward(self, q: np.ndarray, extra: np.ndarray | None = None, owner=None):
        """Outputs and the cache for `grad_q`.

        Args:
            q: (B, n_joints) joint angles [rad] (B = 2 arms for env, 1 for self).
            extra: the inputs after the joint features (module docstring): env (P, 3) points
                in the base frame of arm owner[j] [m] or (P, 27) link-frame coordinates; a
                kinematic self network (B, 576).
            owner: env only, (P,) int index into q of each point.

        Returns:
            (P, 9) for env or (B, 1 or 144) for self, and the cache (pre-activations).
        """
        f = self._features(q).astype(self.dtype)
        w0, b0 = self.kernels[0], self.biases[0]
        nf = self.n_features
        pre = f @ w0[:nf] + b0
        if extra is not None:
            pre = (pre if owner is None else pre[owner]) + extra.astype(self.dtype) @ w0[nf:]
        pres = [pre]
        h = _act(self.activation, pre)
        for w, b in zip(self.kernels[1:-1], self.biases[1:-1], strict=True):
            pre = h @ w + b
            pres.append(pre)
            h = _act(self.activation, pre)
        q_rows = q if owner is None else q[owner]
        return h @ self.kernels[-1] + self.biases[-1], (q_rows, pres)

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
        (k, n_extra)."""
        q_rows, pres = cache
        back = self._backward_kernels
        g = back[-1][outputs]  # (k, H)
        for i in range(len(pres) - 1, -1, -1):
            g = g * _act_grad(self.activation, pres[i][rows])
            g = g @ back[i]
        g = g.astype(np.float64)
        nf = self.n_features
        dq = self._feature_grad(q_rows[rows], g[:, :nf])
        return dq, (g[:, nf:] if self.kinematic else None)

    def grad_q(self, cache, rows: np.ndarray, outputs: np.ndarray) -> np.ndarray:
        """d output[rows[j], outputs[j]] / dq (of the row's own joints) for each j: (k, n);
        for a network whose extra inputs do not depend on q (not `kinematic`)."""
        if self.kinematic:
            raise ValueError("a kinematic network's q-gradient needs the chain: input_grad")
        return self.input_grad(cache, rows, outputs)[0]

    def smallest(self, q: np.ndarray, k: int = 1, extra=None, extra_grad=None):
        """The k smallest outputs (k,) ascending (ties: the lower index first, as
        `jax.lax.top_k`) and their gradients (k, n_joints) at q (n_joints,): d_self rows, the
        k nearest capsule pairs of a pair-head network (as `LearnedDistance.self_rows`).
        A kinematic network takes its `extra` (n_extra,) at q and `extra_grad`, the map of
        extra-input gradients (k, n_extra) to joint gradients (k, n_joints)."""
        out, cache = self.forward(q[None], None if extra is None else extra[None])
        j = np.argsort(out[0], kind="stable")[:k]
        dq, dx = self.input_grad(cache, np.zeros(j.size, int), j)
        if dx is not None:
            dq = dq + extra_grad(dx)
        return out[0, j].astype(np.float64), dq

    def value_and_grad(self, q: np.ndarray) -> tuple[float, np.ndarray]:
        """The smallest output (d_self: the single output, or the nearest capsule pair of a
        pair-head network) and its gradient (n_joints,) at q (n_joints,)."""
        d, g = self.smallest(q, 1)
        return float(d[0]), g[0]
