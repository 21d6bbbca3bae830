"""Shipped agents: PPO actor networks stored as NumPy arrays plus JSON metadata (no pickle).

A trained stable-baselines3 PPO model is exported with :func:`export_sb3_policy`
to ``NAME.npz`` (the actor's layer weights ``W0, b0, W1, b1, ...`` and, when the
agent was trained with observation normalisation, ``obs_mean`` and
``obs_var``) and ``NAME.json`` (format name and version, layer sizes,
activation, whether outputs are tanh-squashed, the normalisation clip, and how
the agent was trained and how well it does). :func:`load_policy` rebuilds the
deterministic actor as a ``torch.nn.Module``; :func:`policy_black_box` wraps it
as an xaiframe BlackBox in physical units (clip to [-1, 1], then the
environment's ``scale_action``).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from xaiframe.blackbox import BlackBox

__all__ = ["POLICY_FORMAT", "POLICY_VERSION", "AGENT_DIR", "PolicyNetwork", "export_sb3_policy",
           "load_policy", "policy_black_box"]

POLICY_FORMAT = "xaiframe-policy"
POLICY_VERSION = 1
AGENT_DIR = Path(__file__).parent / "agents"
_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh}


class PolicyNetwork(nn.Module):
    """The deterministic actor: (normalise) -> hidden layers -> linear -> (tanh) -> clip to [-1, 1]."""

    def __init__(self, weights: list[tuple[np.ndarray, np.ndarray]], activation: str = "tanh",
                 squash: bool = False, obs_mean: np.ndarray | None = None, obs_var: np.ndarray | None = None,
                 clip_obs: float = 10.0, epsilon: float = 1e-8) -> None:
        super().__init__()
        if activation not in _ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; known: {sorted(_ACTIVATIONS)}")
        layers: list[nn.Module] = []
        for i, (W, b) in enumerate(weights):
            lin = nn.Linear(W.shape[1], W.shape[0])
            with torch.no_grad():
                lin.weight.copy_(torch.as_tensor(W, dtype=torch.float32))
                lin.bias.copy_(torch.as_tensor(b, dtype=torch.float32))
            layers.append(lin)
            if i < len(weights) - 1:
                layers.append(_ACTIVATIONS[activation]())
        self.net = nn.Sequential(*layers)
        self.squash = bool(squash)
        self.normalize = obs_mean is not None
        n_in = weights[0][0].shape[1]
        mean = np.zeros(n_in) if obs_mean is None else np.asarray(obs_mean)
        std = np.ones(n_in) if obs_var is None else np.sqrt(np.asarray(obs_var) + epsilon)
        self.register_buffer("obs_mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("obs_std", torch.as_tensor(std, dtype=torch.float32))
        self.clip_obs = float(clip_obs)

    @property
    def n_inputs(self) -> int:
        return self.net[0].in_features

    @property
    def n_outputs(self) -> int:
        return self.net[-1].out_features

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if self.normalize:
            obs = torch.clamp((obs - self.obs_mean) / self.obs_std, -self.clip_obs, self.clip_obs)
        out = self.net(obs)
        if self.squash:
            out = torch.tanh(out)
        return torch.clamp(out, -1.0, 1.0)


def _actor_linears(policy: Any) -> list[nn.Linear]:
    linears = [m for m in policy.mlp_extractor.policy_net.modules() if isinstance(m, nn.Linear)]
    return linears + [policy.action_net]


def export_sb3_policy(model: Any, path: str | Path, metadata: dict[str, Any] | None = None,
                      obs_rms: Any = None, clip_obs: float = 10.0) -> Path:
    """Write a PPO model's deterministic actor to ``path.npz`` + ``path.json``; returns the npz path.

    ``obs_rms`` is a VecNormalize's ``obs_rms`` (``mean``/``var``) when the agent
    was trained on normalised observations.
    """
    path = Path(path).with_suffix("")
    path.parent.mkdir(parents=True, exist_ok=True)
    policy = model.policy
    act = {nn.ReLU: "relu", nn.Tanh: "tanh"}.get(policy.activation_fn)
    if act is None:
        raise ValueError(f"unsupported activation {policy.activation_fn}")
    arrays: dict[str, np.ndarray] = {}
    sizes = []
    for i, lin in enumerate(_actor_linears(policy)):
        arrays[f"W{i}"] = lin.weight.detach().cpu().numpy().astype(np.float32)
        arrays[f"b{i}"] = lin.bias.detach().cpu().numpy().astype(np.float32)
        sizes.append([lin.in_features, lin.out_features])
    if obs_rms is not None:
        arrays["obs_mean"] = np.asarray(obs_rms.mean, dtype=np.float64)
        arrays["obs_var"] = np.asarray(obs_rms.var, dtype=np.float64)
    np.savez(path.with_suffix(".npz"), **arrays)
    meta = {
        "format": POLICY_FORMAT,
        "format_version": POLICY_VERSION,
        "layers": sizes,
        "activation": act,
        "squash": bool(getattr(policy, "squash_output", False)),
        "normalize_obs": obs_rms is not None,
        "clip_obs": float(clip_obs),
        **(metadata or {}),
    }
    path.with_suffix(".json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return path.with_suffix(".npz")


def load_policy(path: str | Path) -> tuple[PolicyNetwork, dict[str, Any]]:
    """Rebuild an exported actor; a missing, corrupt or wrong-version file raises ``ValueError``."""
    path = Path(path).with_suffix("")
    npz, js = path.with_suffix(".npz"), path.with_suffix(".json")
    for f in (npz, js):
        if not f.is_file():
            raise ValueError(f"agent file {f} not found")
    try:
        meta = json.loads(js.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"agent metadata {js} is not valid JSON: {exc}") from None
    if meta.get("format") != POLICY_FORMAT or meta.get("format_version") != POLICY_VERSION:
        raise ValueError(
            f"{js} holds format {meta.get('format')!r} version {meta.get('format_version')!r}; "
            f"expected {POLICY_FORMAT!r} version {POLICY_VERSION}"
        )
    try:
        with np.load(npz, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except Exception as exc:
        raise ValueError(f"agent weights {npz} could not be read: {exc}") from None
    n = len(meta["layers"])
    try:
        weights = [(arrays[f"W{i}"], arrays[f"b{i}"]) for i in range(n)]
    except KeyError as exc:
        raise ValueError(f"agent weights {npz} lack array {exc}") from None
    for i, (W, b) in enumerate(weights):
        if list(W.shape[::-1]) != meta["layers"][i] or b.shape != (W.shape[0],):
            raise ValueError(f"agent weights {npz}: layer {i} has shape {W.shape}, metadata says {meta['layers'][i]}")
    net = PolicyNetwork(weights, activation=meta["activation"], squash=meta.get("squash", False),
                        obs_mean=arrays.get("obs_mean") if meta.get("normalize_obs") else None,
                        obs_var=arrays.get("obs_var") if meta.get("normalize_obs") else None,
                        clip_obs=meta.get("clip_obs", 10.0))
    net.eval()
    return net, meta


def policy_black_box(path: str | Path, env: Any, name: str | None = None) -> BlackBox:
    """The exported actor as a BlackBox in the environment's physical action units."""
    net, meta = load_policy(path)
    if net.n_inputs != len(env.feature_names) or net.n_outputs != len(env.action_names):
        raise ValueError(
            f"agent {path} maps {net.n_inputs} -> {net.n_outputs}, but the environment has "
            f"{len(env.feature_names)} features and {len(env.action_names)} actions"
        )
    return BlackBox.from_torch(net, env.feature_names, env.action_names, output_transform=env.scale_action,
                               name=name or meta.get("name", Path(path).stem))
