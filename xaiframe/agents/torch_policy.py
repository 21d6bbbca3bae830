"""A torch state dict with a JSON architecture description (format ``xaiframe-torch-policy`` version 1) as a policy.

The state dict is read with ``torch.load(weights_only=True)`` (tensors only, nothing unpickled beyond them);
:func:`load_torch_policy` rebuilds the MLP the JSON describes (:data:`TORCH_POLICY_DOC`) and gives it also as
an :class:`xaiframe.agents.mlp.MlpNetwork` for the ONNX export.
"""
from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from xaiframe.agents.mlp import MlpNetwork
from xaiframe.core.artifacts import read_json_artifact

__all__ = ["TORCH_POLICY_DOC", "TORCH_POLICY_FORMAT", "TORCH_POLICY_VERSION", "TorchPolicyError",
           "load_torch_policy", "sha256_of"]

TORCH_POLICY_FORMAT = "xaiframe-torch-policy"
TORCH_POLICY_VERSION = 1
#: the architecture description of a torch state-dict agent
TORCH_POLICY_DOC = """\
{"format": "xaiframe-torch-policy", "format_version": 1,
 "weights": "actor.pt",             # the state dict (torch.save(module.state_dict())), relative to this file
 "layers": ["net.0", "net.2"],      # optional: the Linear layers in order, as state-dict prefixes
                                    #   (default: every 2-D '*.weight' in the file's order)
 "activation": "tanh",              # between layers: a torch.nn name (tanh, relu, elu, leakyrelu, gelu, silu, ...)
 "output": "tanh",                  # on the last layer: "tanh" or "none"
 "units": "policy",                 # "policy": outputs in [-1, 1], clipped and scaled to the action space;
                                    # "physical": outputs in the action space's units, clipped to its bounds
 "obs_mean": [...], "obs_std": [...]}   # optional: the network sees (obs - obs_mean) / obs_std"""


class TorchPolicyError(ValueError):
    """A torch state-dict policy or its description that cannot be used (names the file)."""


def sha256_of(path: Path) -> str:
    """The file's sha256, hex."""
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_torch_policy(path: Path, env: Any) -> tuple[Callable[[np.ndarray], np.ndarray], str, MlpNetwork]:
    """``(policy, description, network)`` of a torch state dict with its JSON (:data:`TORCH_POLICY_DOC`) on ``env``
    (a GymAdapter): ``policy`` maps observations to physical actions (before clipping); every problem is a
    :class:`TorchPolicyError` naming the file."""
    import torch

    if path.suffix.lower() in (".pt", ".pth"):
        doc_path = path.with_suffix(".json")
        if not doc_path.exists():
            raise TorchPolicyError(f"{path}: a torch state dict needs its architecture description {doc_path.name} "
                                f"beside it:\n{TORCH_POLICY_DOC}")
    else:
        doc_path = path
    doc = read_json_artifact(doc_path, what="agent description", format=TORCH_POLICY_FORMAT,
                             versions={TORCH_POLICY_VERSION})
    weights = doc.get("weights")
    if not isinstance(weights, str) or not weights:
        raise TorchPolicyError(f"{doc_path}: weights: the state-dict file name is required")
    wpath = (doc_path.parent / weights) if not Path(weights).is_absolute() else Path(weights)
    if not wpath.is_file():
        raise TorchPolicyError(f"{doc_path}: weights: {wpath} not found")
    try:
        state = torch.load(wpath, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - weights_only refuses anything but tensors
        raise TorchPolicyError(f"{wpath}: not a plain tensor state dict (torch.load weights_only=True: "
                            f"{str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__})")
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise TorchPolicyError(f"{wpath}: expected a state dict (name -> tensor)")
    layers = doc.get("layers")
    if layers is None:
        layers = [k[:-len(".weight")] for k, v in state.items() if k.endswith(".weight") and v.ndim == 2]
    if not isinstance(layers, list) or not layers or not all(isinstance(s, str) for s in layers):
        raise TorchPolicyError(f"{doc_path}: layers: a non-empty list of state-dict prefixes")
    act_name = str(doc.get("activation", "tanh")).lower()
    from xaiframe.agents.sb3_safe import ACTIVATIONS  # lazy: the SB3 loader (pickletools, zip checks) costs start-up

    acts = {a.lower(): a for a in ACTIVATIONS}
    if act_name not in acts:
        raise TorchPolicyError(f"{doc_path}: activation {act_name!r} unknown; known: {', '.join(sorted(acts))}")
    output = doc.get("output", "none")
    units = doc.get("units", "policy")
    if output not in ("tanh", "none") or units not in ("policy", "physical"):
        raise TorchPolicyError(f"{doc_path}: output must be 'tanh' or 'none', units 'policy' or 'physical'")
    Ws = []
    for prefix in layers:
        W, b = state.get(f"{prefix}.weight"), state.get(f"{prefix}.bias")
        if W is None or W.ndim != 2:
            raise TorchPolicyError(f"{doc_path}: layers: {prefix}.weight is not a 2-D tensor in {wpath.name}")
        Ws.append((W.detach().float(), None if b is None else b.detach().float()))
    n_in, n_out = len(env.feature_names), len(env.action_names)
    dim = n_in
    for W, b in Ws:
        if W.shape[1] != dim or (b is not None and tuple(b.shape) != (W.shape[0],)):
            raise TorchPolicyError(f"{doc_path}: layers do not chain from {n_in} observations ({W.shape[1]} after "
                                f"{dim})")
        dim = W.shape[0]
    if dim != n_out:
        raise TorchPolicyError(f"{doc_path}: the network outputs {dim} actions, the environment takes {n_out}")
    mean = np.asarray(doc.get("obs_mean", np.zeros(n_in)), dtype=np.float64)
    std = np.asarray(doc.get("obs_std", np.ones(n_in)), dtype=np.float64)
    if mean.shape != (n_in,) or std.shape != (n_in,) or not (std > 0).all():
        raise TorchPolicyError(f"{doc_path}: obs_mean/obs_std need {n_in} entries, obs_std > 0")
    act = getattr(torch.nn, acts[act_name])()
    import torch.nn.functional as F

    def policy(X: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            t = torch.as_tensor((X - mean) / std).float()
            for i, (W, b) in enumerate(Ws):
                t = F.linear(t, W, b)
                if i < len(Ws) - 1:
                    t = act(t)
            if output == "tanh":
                t = torch.tanh(t)
            out = t.double().numpy()
        return env.scale_action(out) if units == "policy" else out

    desc = (f"torch MLP from {wpath.name} (sha256 {sha256_of(wpath)[:12]}; {[n_in] + [int(W.shape[0]) for W, _ in Ws]}, "
            f"{acts[act_name]}, output {output}, {units} units)")
    net = MlpNetwork(layers=[(W.numpy(), None if b is None else b.numpy()) for W, b in Ws], activation=acts[act_name],
                     head=output, action_map="clip_scale" if units == "policy" else "clip",
                     action_low=env.action_low, action_high=env.action_high,
                     obs_mean=mean if "obs_mean" in doc else None, obs_std=std if "obs_mean" in doc or
                     "obs_std" in doc else None)
    if net.obs_mean is None and net.obs_std is not None:
        net.obs_mean = np.zeros(n_in, dtype=np.float32)
    return policy, desc, net
