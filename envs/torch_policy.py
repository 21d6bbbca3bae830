"""The shipped actor as a ``torch.nn.Module``, for users who want the network itself (fine-tuning, captum, export).

xaiframe's own black boxes run the same arithmetic in NumPy (:mod:`xaiframe_envs.numpy_policy`), so
importing an environment or explaining a shipped agent does not need torch; this module is imported only
by :func:`xaiframe_envs.agent.load_policy`.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

__all__ = ["PolicyNetwork", "TORCH_ACTIVATIONS"]

TORCH_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh}


class PolicyNetwork(nn.Module):
    """The deterministic actor: (normalise) -> hidden layers -> linear -> (tanh) -> clip to [-1, 1]."""

    def __init__(self, weights: list[tuple[np.ndarray, np.ndarray]], activation: str = "tanh",
                 squash: bool = False, obs_mean: np.ndarray | None = None, obs_var: np.ndarray | None = None,
                 clip_obs: float = 10.0, epsilon: float = 1e-8) -> None:
        super().__init__()
        if activation not in TORCH_ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; known: {sorted(TORCH_ACTIVATIONS)}")
        layers: list[nn.Module] = []
        for i, (W, b) in enumerate(weights):
            lin = nn.Linear(W.shape[1], W.shape[0])
            with torch.no_grad():
                lin.weight.copy_(torch.as_tensor(W, dtype=torch.float32))
                lin.bias.copy_(torch.as_tensor(b, dtype=torch.float32))
            layers.append(lin)
            if i < len(weights) - 1:
                layers.append(TORCH_ACTIVATIONS[activation]())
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
