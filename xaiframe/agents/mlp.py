"""A feed-forward policy as data: layers, activation, observation normalisation, head and action mapping.

:class:`MlpNetwork` is what :mod:`xaiframe.agents.onnx_export` turns into the ONNX graph a robot runs. It is
built from the agents xaiframe reads without running their code: an SB3 zip's actor
(:meth:`xaiframe.agents.sb3_safe.SafeSb3Policy.network`), a torch state dict with its
``xaiframe-torch-policy`` JSON, and the ``xaiframe-policy`` files (``NAME.json`` + ``NAME.npz``, format
version 1) the shipped agents are stored in (:func:`read_policy_files`), read here as data, not through
the plugin that ships them.

The forward pass, all in float32: ``x = clip((obs - obs_mean) / obs_std, ±obs_clip)`` (when normalised),
``x = act(W x + b)`` per hidden layer, the last layer, then ``head``: ``"none"``, ``"tanh"``,
``"hardtanh_tanh"`` (SB3's gSDE ``clip_mean``, then tanh), ``"softmax"``/``"log_softmax"`` (discrete
probabilities/log-probabilities); then ``action_map``: ``"clip"`` to ``[low, high]``, ``"scale"`` from
``[-1, 1]`` to ``[low, high]`` (SB3's ``unscale_action``), ``"clip_scale"`` (clip to ``[-1, 1]`` first, as
xaiframe's ``XaiEnv.scale_action``) or ``"none"`` (discrete outputs).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from xaiframe.core.artifacts import read_json_artifact

__all__ = ["ACTION_MAPS", "HEADS", "POLICY_FILE_FORMAT", "MlpNetwork", "read_policy_files"]

HEADS = ("none", "tanh", "hardtanh_tanh", "softmax", "log_softmax")
ACTION_MAPS = ("clip", "scale", "clip_scale", "none")
#: the shipped agents' file format (``NAME.json`` metadata + ``NAME.npz`` weights)
POLICY_FILE_FORMAT = "xaiframe-policy"

_F32 = np.float32

#: the activations :meth:`MlpNetwork.forward` computes in NumPy (the ONNX graph knows more)
_ACTS = {"Tanh": np.tanh, "ReLU": lambda x: np.maximum(x, _F32(0)), "Identity": lambda x: x,
         "Sigmoid": lambda x: _F32(1) / (_F32(1) + np.exp(-x)),
         "ELU": lambda x: np.where(x > 0, x, np.expm1(np.minimum(x, _F32(0)))).astype(_F32),
         "LeakyReLU": lambda x: np.where(x > 0, x, _F32(0.01) * x).astype(_F32)}


@dataclass
class MlpNetwork:
    """A deterministic MLP policy (module docstring); ``layers`` are ``(W (n_out, n_in), b (n_out,))`` pairs."""

    layers: list[tuple[np.ndarray, np.ndarray | None]]
    activation: str  # a torch.nn class name: Tanh, ReLU, ...
    head: str = "none"
    action_map: str = "clip"
    action_low: np.ndarray | None = None
    action_high: np.ndarray | None = None
    obs_mean: np.ndarray | None = None
    obs_std: np.ndarray | None = None
    obs_clip: float | None = None
    mean_clip: float | None = None
    #: ``"action"`` (a Box action), or a discrete output kind (``q``, ``probs``, ``logits``)
    output: str = "action"

    def __post_init__(self) -> None:
        if self.head not in HEADS or self.action_map not in ACTION_MAPS:
            raise ValueError(f"head must be one of {HEADS}, action_map one of {ACTION_MAPS}")
        self.layers = [(np.asarray(W, dtype=_F32), None if b is None else np.asarray(b, dtype=_F32))
                       for W, b in self.layers]
        dim = self.n_inputs
        for W, b in self.layers:
            if W.ndim != 2 or W.shape[1] != dim or (b is not None and b.shape != (W.shape[0],)):
                raise ValueError(f"the layers do not chain: a ({W.shape}) layer after {dim} values")
            dim = W.shape[0]
        if self.action_map != "none":
            if self.action_low is None or self.action_high is None:
                raise ValueError(f"action_map {self.action_map!r} needs action_low and action_high")
            self.action_low = np.asarray(self.action_low, dtype=_F32).reshape(-1)
            self.action_high = np.asarray(self.action_high, dtype=_F32).reshape(-1)
            if self.action_low.shape != (self.n_outputs,) or self.action_high.shape != (self.n_outputs,):
                raise ValueError(f"action_low/action_high need {self.n_outputs} entries")

    @property
    def n_inputs(self) -> int:
        return int(self.layers[0][0].shape[1])

    @property
    def n_outputs(self) -> int:
        return int(self.layers[-1][0].shape[0])

    @property
    def discrete(self) -> bool:
        return self.output != "action"

    def forward(self, X: Any) -> np.ndarray:
        """The forward pass in NumPy float32 (float64 out): the arithmetic the ONNX graph does, for checks."""
        x = np.asarray(X, dtype=_F32).reshape(-1, self.n_inputs)
        if self.obs_mean is not None:
            std = self.obs_std if self.obs_std is not None else np.ones(self.n_inputs)
            x = (x - np.asarray(self.obs_mean, _F32)) / np.asarray(std, _F32)
            if self.obs_clip is not None:
                x = np.clip(x, -_F32(self.obs_clip), _F32(self.obs_clip))
        for i, (W, b) in enumerate(self.layers):
            x = x @ W.T + (b if b is not None else _F32(0))
            if i < len(self.layers) - 1:
                if self.activation not in _ACTS:
                    raise ValueError(f"forward: activation {self.activation!r} is not one of {sorted(_ACTS)}")
                x = _ACTS[self.activation](x)
        if self.head == "hardtanh_tanh":
            mc = _F32(self.mean_clip if self.mean_clip is not None else 1.0)
            x = np.tanh(np.clip(x, -mc, mc))
        elif self.head == "tanh":
            x = np.tanh(x)
        elif self.head in ("softmax", "log_softmax"):
            m = x.max(axis=1, keepdims=True)
            x = x - (m + np.log(np.exp(x - m).sum(axis=1, keepdims=True)))
            if self.head == "softmax":
                x = np.exp(x) / np.exp(x).sum(axis=1, keepdims=True)
        if self.action_map == "clip":
            x = np.minimum(np.maximum(x, self.action_low), self.action_high)
        elif self.action_map in ("scale", "clip_scale"):
            if self.action_map == "clip_scale":
                x = np.clip(x, _F32(-1), _F32(1))
            x = self.action_low + _F32(0.5) * (x + _F32(1)) * (self.action_high - self.action_low)
        return x.astype(np.float64)

    def describe(self) -> dict[str, Any]:
        """The network's shape and maps, JSON-ready (for the sidecar's ``source``)."""
        return {"layers": [self.n_inputs] + [int(W.shape[0]) for W, _ in self.layers], "activation": self.activation,
                "head": self.head, "action_map": self.action_map, "obs_norm": self.obs_mean is not None,
                "output": self.output}


def read_policy_files(path: str | Path, action_low: Any, action_high: Any) -> MlpNetwork:
    """The shipped agents' ``xaiframe-policy`` files (``NAME.json`` + ``NAME.npz``) as an :class:`MlpNetwork`.

    As their own forward pass: the observation normalised with ``sqrt(obs_var + 1e-8)`` and clipped to
    ``±clip_obs`` (when ``normalize_obs``), ``relu``/``tanh`` hidden layers, ``tanh`` when ``squash``, then
    clipped to ``[-1, 1]`` and scaled to ``[action_low, action_high]`` (the environment's
    ``XaiEnv.scale_action``). The npz is read without pickle; shapes must chain.
    """
    p = Path(path)
    js = p if p.suffix == ".json" else p.with_suffix(".json")
    npz = js.with_suffix(".npz")
    meta = read_json_artifact(js, what="agent metadata", format=POLICY_FILE_FORMAT, versions={1})
    acts = {"relu": "ReLU", "tanh": "Tanh"}
    if meta.get("activation") not in acts:
        raise ValueError(f"{js}: activation must be one of {sorted(acts)}, got {meta.get('activation')!r}")
    layers = meta.get("layers")
    if not isinstance(layers, list) or not layers:
        raise ValueError(f"{js}: layers: a non-empty list of [n_in, n_out] pairs")
    try:
        with np.load(npz, allow_pickle=False) as z:
            weights = [(z[f"W{i}"], z[f"b{i}"]) for i in range(len(layers))]
            norm = bool(meta.get("normalize_obs") or False)
            mean = z["obs_mean"] if norm else None
            var = z["obs_var"] if norm else None
    except (OSError, KeyError, ValueError) as exc:
        raise ValueError(f"{npz}: not the weights the metadata describes: {exc}") from None
    std = None if var is None else np.sqrt(np.asarray(var, dtype=np.float64) + 1e-8).astype(_F32)
    clip = meta.get("clip_obs")
    return MlpNetwork(layers=weights, activation=acts[meta["activation"]],
                      head="tanh" if meta.get("squash") else "none", action_map="clip_scale",
                      action_low=action_low, action_high=action_high, obs_mean=mean, obs_std=std,
                      obs_clip=(10.0 if clip is None else float(clip)) if norm else None)
