"""The distance networks as ONNX graphs (built node by node with `onnx.helper`).

Inputs and outputs, float32, batch axis `B`:
  env:  q (B, 7) [rad], point (B, 3) [m, arm base frame]  ->  d (B, 9) [m] per link
  self: q (B, 14) [rad]                                     ->  d (B, 1) [m]
The graph contains the whole `DistanceMLP`: joint normalisation, sin/cos features, the Dense
layers and the activation, so a consumer needs nothing but the model file.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from gms_jax.distance.nets import NetConfig

OPSET = 17


class _Graph:
    def __init__(self):
        self.nodes, self.inits, self._n = [], [], 0

    def const(self, value, name=None) -> str:
        name = name or f"c{len(self.inits)}"
        self.inits.append(numpy_helper.from_array(np.asarray(value, np.float32), name))
        return name

    def op(self, kind: str, *inputs: str, **attrs) -> str:
        self._n += 1
        out = f"{kind.lower()}_{self._n}"
        self.nodes.append(helper.make_node(kind, list(inputs), [out], **attrs))
        return out


def _activation(gr: _Graph, name: str, x: str) -> str:
    if name == "silu":
        return gr.op("Mul", x, gr.op("Sigmoid", x))
    if name == "relu":
        return gr.op("Relu", x)
    if name == "leaky_relu":
        return gr.op("LeakyRelu", x, alpha=0.01)
    if name == "tanh":
        return gr.op("Tanh", x)
    if name == "softplus":
        return gr.op("Softplus", x)
    if name == "gelu":  # tanh approximation, as flax
        cube = gr.op("Mul", gr.op("Mul", x, x), x)
        inner = gr.op("Add", x, gr.op("Mul", cube, gr.const(0.044715)))
        t = gr.op("Tanh", gr.op("Mul", inner, gr.const(np.sqrt(2.0 / np.pi))))
        return gr.op("Mul", gr.op("Mul", x, gr.const(0.5)), gr.op("Add", t, gr.const(1.0)))
    raise ValueError(f"no ONNX form for activation {name!r}")


def mlp_to_onnx(cfg: NetConfig, q_lo, q_hi, weights: dict[str, np.ndarray]) -> onnx.ModelProto:
    """ONNX model of a distance network; weights as flattened `params/Dense_i/{kernel,bias}`."""
    gr = _Graph()
    n = cfg.n_joints
    q_lo, q_hi = np.asarray(q_lo, np.float64), np.asarray(q_hi, np.float64)
    scale = gr.const(2.0 / (q_hi - q_lo))
    x = gr.op("Sub", gr.op("Mul", gr.op("Sub", "q", gr.const(q_lo)), scale), gr.const(1.0))
    parts = [x]
    if cfg.features == "sincos":
        parts += [gr.op("Sin", "q"), gr.op("Cos", "q")]
    if cfg.kind == "env":
        parts.append("point")
    h = gr.op("Concat", *parts, axis=1) if len(parts) > 1 else parts[0]
    n_layers = len(cfg.hidden) + 1
    for i in range(n_layers):
        w = gr.const(weights[f"params/Dense_{i}/kernel"], f"Dense_{i}.kernel")
        b = gr.const(weights[f"params/Dense_{i}/bias"], f"Dense_{i}.bias")
        h = gr.op("Add", gr.op("MatMul", h, w), b)
        if i < n_layers - 1:
            h = _activation(gr, cfg.activation, h)
    gr.nodes.append(helper.make_node("Identity", [h], ["d"]))
    inputs = [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["B", n])]
    if cfg.kind == "env":
        inputs.append(helper.make_tensor_value_info("point", TensorProto.FLOAT, ["B", 3]))
    outputs = [helper.make_tensor_value_info("d", TensorProto.FLOAT, ["B", cfg.n_outputs])]
    graph = helper.make_graph(gr.nodes, f"gms_jax_{cfg.kind}_distance", inputs, outputs,
                              initializer=gr.inits)  # fmt: skip
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="gms_jax")  # fmt: skip
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def onnx_parity(model: onnx.ModelProto, apply_fn, cfg: NetConfig, n: int = 1000,
                seed: int = 0) -> float | None:  # fmt: skip
    """Largest |ONNX - Flax| [m] on n random inputs (joints uniform in +-3 rad, points in a
    1.5 m box), or None where onnxruntime is not installed. apply_fn(q, point|None) -> (n, out)."""
    try:
        import onnxruntime as ort
    except ImportError:
        return None
    rng = np.random.default_rng(seed)
    q = rng.uniform(-3.0, 3.0, (n, cfg.n_joints)).astype(np.float32)
    feeds = {"q": q}
    point = None
    if cfg.kind == "env":
        point = rng.uniform(-1.5, 1.5, (n, 3)).astype(np.float32)
        feeds["point"] = point
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    got = sess.run(["d"], feeds)[0]
    want = np.asarray(apply_fn(q, point))
    return float(np.max(np.abs(got - want)))
