"""The ONNX graph a robot runs, from an :class:`~xaiframe.agents.mlp.MlpNetwork`, and its check against the source.

:func:`network_onnx` writes the network's float32 forward pass (module docstring of :mod:`xaiframe.agents.mlp`)
with standard operators only (opset :data:`OPSET`): input ``obs`` ``[batch, n_obs]``; output ``action``
``[batch, n_actions]`` in physical units (the deterministic action) for a Box action space; for a Discrete one
``outputs`` ``[batch, n]`` (the Q-values, probabilities or log-probabilities xaiframe explains) and
``action`` ``[batch]`` (int64: their argmax, the action the agent takes). :func:`export_onnx` saves it with
its sidecar (:mod:`xaiframe.agents.deployed`) after checking, through onnxruntime, that it gives the
source's outputs on the states given (to float32 rounding: :data:`TOLERANCE`).
"""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from xaiframe.agents.deployed import sidecar_path, write_sidecar
from xaiframe.agents.mlp import MlpNetwork
from xaiframe.core.artifacts import write_bytes_atomic

__all__ = ["OPSET", "TOLERANCE", "ExportError", "export_onnx", "max_difference", "network_onnx", "output_scale",
           "run_onnx"]

#: the ONNX operator set the graph uses (ReduceLogSumExp takes its axes as an attribute up to 17)
OPSET = 17
#: largest difference allowed between the ONNX model's outputs and the source's, as a fraction of each output's
#: scale (:func:`output_scale`): float32 arithmetic summed in another order differs by ~1e-6 of it on a
#: 400-unit layer
TOLERANCE = 1e-5

_SELU_ALPHA, _SELU_GAMMA = 1.6732632423543772, 1.0507009873554805


class ExportError(ValueError):
    """A network that cannot be exported, or an export whose outputs are not the source's."""


class _Graph:
    """A growing ONNX graph: nodes, float32 constants, fresh names."""

    def __init__(self) -> None:
        from onnx import helper, numpy_helper

        self.helper, self.numpy_helper = helper, numpy_helper
        self.nodes: list[Any] = []
        self.inits: list[Any] = []
        self.n = 0

    def name(self, base: str) -> str:
        self.n += 1
        return f"{base}_{self.n}"

    def const(self, value: Any, base: str = "c", dtype: Any = np.float32) -> str:
        name = self.name(base)
        self.inits.append(self.numpy_helper.from_array(np.asarray(value, dtype=dtype), name))
        return name

    def op(self, op_type: str, inputs: list[str], base: str | None = None, out: str | None = None,
           **attrs: Any) -> str:
        out = out or self.name(base or op_type.lower())
        self.nodes.append(self.helper.make_node(op_type, inputs, [out], **attrs))
        return out


def _activation(g: _Graph, name: str, x: str) -> str:
    """``x`` through the torch activation ``name`` (torch's default parameters), in standard operators."""
    simple = {"Tanh": "Tanh", "ReLU": "Relu", "Sigmoid": "Sigmoid", "Softplus": "Softplus", "Softsign": "Softsign"}
    if name in simple:
        return g.op(simple[name], [x])
    if name == "Identity":
        return x
    if name == "ELU":
        return g.op("Elu", [x], alpha=1.0)
    if name == "CELU":
        return g.op("Celu", [x], alpha=1.0)
    if name == "LeakyReLU":
        return g.op("LeakyRelu", [x], alpha=0.01)
    if name == "SELU":
        return g.op("Selu", [x], alpha=_SELU_ALPHA, gamma=_SELU_GAMMA)
    if name == "SiLU":
        return g.op("Mul", [x, g.op("Sigmoid", [x])])
    if name == "Mish":
        return g.op("Mul", [x, g.op("Tanh", [g.op("Softplus", [x])])])
    if name == "GELU":  # 0.5 x (1 + erf(x / sqrt 2)), torch's exact GELU
        erf = g.op("Erf", [g.op("Mul", [x, g.const(1.0 / np.sqrt(2.0))])])
        return g.op("Mul", [g.op("Mul", [x, g.const(0.5)]), g.op("Add", [erf, g.const(1.0)])])
    if name in ("ReLU6", "Hardtanh"):
        lo, hi = (0.0, 6.0) if name == "ReLU6" else (-1.0, 1.0)
        return g.op("Clip", [x, g.const(lo), g.const(hi)])
    if name == "Hardsigmoid":
        return g.op("HardSigmoid", [x], alpha=1.0 / 6.0, beta=0.5)
    if name == "Hardswish":
        return g.op("HardSwish", [x])
    if name == "Tanhshrink":
        return g.op("Sub", [x, g.op("Tanh", [x])])
    if name == "LogSigmoid":
        return g.op("Neg", [g.op("Softplus", [g.op("Neg", [x])])])
    raise ExportError(f"activation {name!r} has no ONNX form here")


def network_onnx(net: MlpNetwork, *, producer: str = "xaiframe export-agent") -> Any:
    """The ONNX model (an ``onnx.ModelProto``, checked) of ``net``'s forward pass (module docstring)."""
    import onnx
    from onnx import TensorProto, helper

    g = _Graph()
    x = "obs"
    if net.obs_mean is not None:
        std = np.ones(net.n_inputs) if net.obs_std is None else net.obs_std
        x = g.op("Div", [g.op("Sub", [x, g.const(net.obs_mean, "obs_mean")]), g.const(std, "obs_std")])
        if net.obs_clip is not None and np.isfinite(net.obs_clip):
            x = g.op("Clip", [x, g.const(-net.obs_clip), g.const(net.obs_clip)])
    last = len(net.layers) - 1
    for i, (W, b) in enumerate(net.layers):
        ins = [x, g.const(W, f"W{i}")] + ([g.const(b, f"b{i}")] if b is not None else [])
        x = g.op("Gemm", ins, transB=1)
        if i < last:
            x = _activation(g, net.activation, x)
    if net.head in ("tanh", "hardtanh_tanh"):
        if net.head == "hardtanh_tanh":
            mc = float(net.mean_clip if net.mean_clip is not None else 1.0)
            x = g.op("Clip", [x, g.const(-mc), g.const(mc)])
        x = g.op("Tanh", [x])
    elif net.head in ("softmax", "log_softmax"):  # torch's Categorical: logits - logsumexp, then softmax of them
        x = g.op("Sub", [x, g.op("ReduceLogSumExp", [x], axes=[-1], keepdims=1)])
        if net.head == "softmax":
            x = g.op("Softmax", [x], axis=-1)
    if net.action_map == "clip":
        x = g.op("Max", [g.op("Min", [x, g.const(net.action_high)]), g.const(net.action_low)])
    elif net.action_map in ("scale", "clip_scale"):
        if net.action_map == "clip_scale":
            x = g.op("Max", [g.op("Min", [x, g.const(1.0)]), g.const(-1.0)])
        low, high = np.asarray(net.action_low, np.float32), np.asarray(net.action_high, np.float32)
        span = g.const(high - low, "span")  # SB3's unscale_action: low + 0.5 * (a + 1) * (high - low)
        x = g.op("Add", [g.const(low, "low"), g.op("Mul", [g.op("Mul", [g.const(0.5), g.op("Add", [x, g.const(1.0)])]),
                                                          span])])
    n_out = net.n_outputs
    outputs = []
    if net.discrete:
        g.op("Identity", [x], out="outputs")
        g.op("ArgMax", [x], out="action", axis=-1, keepdims=0)
        outputs = [helper.make_tensor_value_info("outputs", TensorProto.FLOAT, ["batch", n_out]),
                   helper.make_tensor_value_info("action", TensorProto.INT64, ["batch"])]
    else:
        g.op("Identity", [x], out="action")
        outputs = [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", n_out])]
    graph = helper.make_graph(g.nodes, "policy",
                              [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", net.n_inputs])],
                              outputs, initializer=g.inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name=producer)
    model.ir_version = 8  # what onnxruntime releases of the last years all read
    onnx.checker.check_model(model, full_check=True)
    return model


def run_onnx(path: str | Path, X: np.ndarray, output: str = "action") -> np.ndarray:
    """The ONNX model at ``path`` on states ``X`` (float32), one named output, through onnxruntime (CPU)."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return sess.run([output], {"obs": np.asarray(X, dtype=np.float32)})[0]


def output_scale(net: MlpNetwork, want: np.ndarray) -> np.ndarray:
    """Each output's scale: a Box action's range ``high - low``; a discrete output's ``1 + max |value|`` over
    the states checked (probabilities: at most 2)."""
    if not net.discrete and net.action_low is not None and net.action_high is not None:
        return np.asarray(net.action_high, np.float64) - np.asarray(net.action_low, np.float64)
    return 1.0 + np.max(np.abs(want), axis=0)


def max_difference(got: Any, want: Any, scale: Any = 1.0) -> float:
    """Largest ``|got - want| / scale`` (``scale`` per output, :func:`output_scale`)."""
    g, w = np.asarray(got, dtype=np.float64), np.asarray(want, dtype=np.float64)
    return float(np.max(np.abs(g - w) / np.asarray(scale, dtype=np.float64))) if w.size else 0.0


def export_onnx(net: MlpNetwork, out: str | Path, *, states: np.ndarray, reference: Callable[[np.ndarray], Any],
                feature_names: list[str], action: dict[str, Any], source: dict[str, Any]) -> dict[str, Any]:
    """Write ``out`` (the ONNX of ``net``) and its sidecar, after checking it against ``reference`` on ``states``.

    ``reference`` is the source policy as xaiframe runs it (physical actions, or a discrete agent's
    outputs); the largest difference (:func:`max_difference`, a fraction of each output's range) must be
    within :data:`TOLERANCE`, and a
    discrete model's ``action`` must be the argmax of the reference wherever the reference's best two
    outputs are apart by more than that. Returns what was checked (also in the sidecar's ``source.check``).
    """
    out = Path(out)
    model = network_onnx(net)
    blob = model.SerializeToString()
    tmp = out.with_name(out.name + ".partial")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ExportError(f"cannot create the folder {out.parent}: {exc.strerror or exc}") from None
    write_bytes_atomic(tmp, blob)
    try:
        name = "outputs" if net.discrete else "action"
        got = run_onnx(tmp, states, name)
        want = np.asarray(reference(states), dtype=np.float64)
        if got.shape != want.shape:
            raise ExportError(f"the ONNX model's {name} have shape {got.shape}, the source's {want.shape}")
        diff = max_difference(got, want, output_scale(net, want))
        if not diff <= TOLERANCE:
            raise ExportError(f"the ONNX model's {name} differ from the source policy's by {diff:.3g} of their range "
                              f"on {len(states)} states, more than float32 rounding ({TOLERANCE:g}); not written")
        check = {"states": len(states), "max_rel_diff": diff, "tolerance": TOLERANCE}
        if net.discrete:
            top2 = np.sort(want, axis=1)[:, -2:]
            clear = (top2[:, 1] - top2[:, 0]) > 2 * TOLERANCE * np.max(output_scale(net, want))
            picked = run_onnx(tmp, states, "action")
            agree = picked[clear] == np.argmax(want, axis=1)[clear]
            if not agree.all():
                raise ExportError(f"the ONNX model's action is not the source's argmax on {int((~agree).sum())} "
                                  f"states; not written")
            check["argmax_checked_states"] = int(clear.sum())
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    model_info = {"input": "obs", "output": "outputs" if net.discrete else "action", "units": "physical"}
    if net.discrete:
        model_info = {"input": "obs", "output": "outputs"}
        model_info["action_output"] = "action"
    write_sidecar(sidecar_path(out), n_obs=net.n_inputs, feature_names=list(feature_names), action=action,
                  model=model_info, source={**source, "network": net.describe(), "check": check, "opset": OPSET})
    return check
