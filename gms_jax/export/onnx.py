"""The distance networks as ONNX graphs (built node by node with `onnx.helper`).

Inputs and outputs, float32, batch axis `B`:
  env:  q (B, 7) [rad], point (B, 3) [m, arm base frame]  ->  d (B, 9) [m] per link
  self: q (B, 14) [rad]                                     ->  d (B, 1) [m]
The graph contains the whole `DistanceMLP`: joint normalisation, sin/cos features (and, for
`features="kinematic"`, the forward kinematics of `gms_jax.distance.kinematic`: the point in
the 9 link frames, or the 576 keypoint distances), the Dense layers and the activation, so a
consumer needs nothing but the model file.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from gms_jax import constants as C
from gms_jax.distance.kinematic import KEYPOINT_EPS, KinematicChain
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


def _ints(gr: _Graph, values) -> str:
    name = f"i{len(gr.inits)}"
    gr.inits.append(numpy_helper.from_array(np.asarray(values, np.int64), name))
    return name


def _fk(gr: _Graph, q: str, chain: KinematicChain, arm: int | None, offset: int):
    """Frames (pos (B, 3, 1), rot (B, 3, 3)) of one arm, joints q[:, offset : offset + 7],
    base `arm` of the chain or the identity (None), as `gms_jax.robot.kinematics.arm_fk`."""
    k = chain.arrays(np.float64)
    zero = gr.op(
        "Unsqueeze",
        gr.op("Mul", gr.op("Gather", q, _ints(gr, offset), axis=1), gr.const(0.0)),
        _ints(gr, [1, 2]),
    )  # (B, 1, 1) zeros
    base_p = np.zeros(3) if arm is None else k["base_pos"][arm]
    base_r = np.eye(3) if arm is None else k["base_rot"][arm]
    pos = [gr.op("Add", gr.const(base_p[:, None]), zero)]
    rot = [gr.op("Add", gr.const(base_r), zero)]
    for i in range(C.N_FRAMES - 1):
        p = gr.op("Add", pos[-1], gr.op("MatMul", rot[-1], gr.const(k["body_pos"][i][:, None])))
        r = gr.op("MatMul", rot[-1], gr.const(k["body_rot"][i]))
        if i < C.N_ARM_JOINTS:
            anchor_i = gr.const(k["joint_anchor"][i][:, None])
            anchor = gr.op("Add", p, gr.op("MatMul", r, anchor_i))
            x, y, z = k["joint_axis"][i]
            K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
            theta = gr.op("Sub", gr.op("Gather", q, _ints(gr, offset + i), axis=1),
                          gr.const(k["q_ref"][i]))  # fmt: skip
            theta = gr.op("Unsqueeze", theta, _ints(gr, [1, 2]))
            turn = gr.op("Add", gr.op("Add", gr.const(np.eye(3)),
                                      gr.op("Mul", gr.op("Sin", theta), gr.const(K))),
                         gr.op("Mul", gr.op("Sub", gr.const(1.0), gr.op("Cos", theta)),
                               gr.const(K @ K)))  # fmt: skip
            r = gr.op("MatMul", r, turn)
            p = gr.op("Sub", anchor, gr.op("MatMul", r, anchor_i))
        pos.append(p)
        rot.append(r)
    return pos, rot


def _env_kinematic(gr: _Graph, chain: KinematicChain) -> str:
    """(B, 27): the point in the 9 link frames, R_i^T (p - o_i)."""
    pos, rot = _fk(gr, "q", chain, None, 0)
    point = gr.op("Unsqueeze", "point", _ints(gr, [2]))  # (B, 3, 1)
    parts = []
    for p, r in zip(pos, rot, strict=True):
        diff = gr.op("Transpose", gr.op("Sub", point, p), perm=[0, 2, 1])  # (B, 1, 3)
        parts.append(gr.op("Reshape", gr.op("MatMul", diff, r), _ints(gr, [-1, 3])))
    return gr.op("Concat", *parts, axis=1)


def _self_kinematic(gr: _Graph, chain: KinematicChain) -> str:
    """(B, 576): smoothed distances between the left (rows) and right (columns) keypoints."""
    k = chain.arrays(np.float64)
    arms = []
    for arm in (0, 1):
        pos, rot = _fk(gr, "q", chain, arm, arm * C.N_ARM_JOINTS)
        kps = [gr.op("Add", pos[f], gr.op("MatMul", rot[f], gr.const(end[c][:, None])))
               for end in (k["capsule_a"], k["capsule_b"])
               for c, f in enumerate(chain.capsule_frame)]  # fmt: skip
        arms.append(gr.op("Concat", *kps, axis=2))  # (B, 3, 24)
    diff = gr.op("Sub", gr.op("Unsqueeze", arms[0], _ints(gr, [3])),
                 gr.op("Unsqueeze", arms[1], _ints(gr, [2])))  # (B, 3, 24, 24)  # fmt: skip
    sq = gr.op("ReduceSumSquare", diff, axes=[1], keepdims=0)
    dist = gr.op("Sqrt", gr.op("Add", sq, gr.const(KEYPOINT_EPS**2)))
    return gr.op("Reshape", dist, _ints(gr, [-1, (2 * C.N_CAPSULES) ** 2]))


def _mlp_inputs(gr: _Graph, cfg: NetConfig, q_lo, q_hi, chain: KinematicChain | None) -> str:
    """(B, n_in): the joint features, then the point or the kinematic features."""
    q_lo, q_hi = np.asarray(q_lo, np.float64), np.asarray(q_hi, np.float64)
    scale = gr.const(2.0 / (q_hi - q_lo))
    x = gr.op("Sub", gr.op("Mul", gr.op("Sub", "q", gr.const(q_lo)), scale), gr.const(1.0))
    parts = [x]
    if cfg.features != "raw":
        parts += [gr.op("Sin", "q"), gr.op("Cos", "q")]
    if cfg.features == "kinematic":
        assert chain is not None
        parts.append(_env_kinematic(gr, chain) if cfg.kind == "env" else _self_kinematic(gr, chain))
    elif cfg.kind == "env":
        parts.append("point")
    return gr.op("Concat", *parts, axis=1) if len(parts) > 1 else parts[0]


def mlp_to_onnx(cfg: NetConfig, q_lo, q_hi, weights: dict[str, np.ndarray],
                chain: KinematicChain | None = None) -> onnx.ModelProto:  # fmt: skip
    """ONNX model of a distance network; weights as flattened `params/Dense_i/{kernel,bias}`
    (and a pairwise network's `params/pair_embedding`);
    `chain` for a kinematic-feature network."""
    if cfg.features == "kinematic" and chain is None:
        raise ValueError("a kinematic-feature network needs its KinematicChain for ONNX")
    gr = _Graph()
    n = cfg.n_joints
    if cfg.pairwise:  # no joint features: each pair's 4 keypoint distances (B, 144, 4)
        assert chain is not None
        h = gr.op("Gather", _self_kinematic(gr, chain), _ints(gr, C.PAIR_KEYPOINTS), axis=1)
    else:
        h = _mlp_inputs(gr, cfg, q_lo, q_hi, chain)
    n_layers = len(cfg.hidden) + 1
    for i in range(n_layers):
        w = gr.const(weights[f"params/Dense_{i}/kernel"], f"Dense_{i}.kernel")
        b = gr.const(weights[f"params/Dense_{i}/bias"], f"Dense_{i}.bias")
        h = gr.op("Add", gr.op("MatMul", h, w), b)
        if i == 0 and cfg.pairwise:
            h = gr.op("Add", h, gr.const(weights["params/pair_embedding"], "pair_embedding"))
        if i < n_layers - 1:
            h = _activation(gr, cfg.activation, h)
    if cfg.pairwise:  # (B, 144, 1) -> (B, 144)
        h = gr.op("Squeeze", h, _ints(gr, [2]))
    if cfg.capsule_heads:  # each link the minimum of its capsules' heads (nets.capsule_to_link)
        first, second = C.LINK_CAPSULES
        h = gr.op("Min", gr.op("Gather", h, _ints(gr, first), axis=1),
                  gr.op("Gather", h, _ints(gr, second), axis=1))  # fmt: skip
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
