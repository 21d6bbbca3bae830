"""Load a stable-baselines3 zip without unpickling it: the deterministic actor rebuilt in plain torch.

An SB3 zip holds a ``data`` JSON document, ``policy.pth`` (the policy's
``state_dict``) and optimizer states. Several ``data`` fields (the policy
class, ``policy_kwargs`` with classes in it, the spaces, schedules) are stored
as ``{":serialized:": BASE64_CLOUDPICKLE, ...readable parts...}``;
``SB3.load`` unpickles them, so loading a zip from the internet runs whatever
code the file carries. This module never does:

* ``data`` is parsed as JSON; of a serialised field only the readable parts
  SB3 writes next to the pickle are used (``policy_kwargs["net_arch"]``, the
  activation's class *name*, ``squash_output``, ``use_sde``, ...). Each
  pickle is only *scanned* (:func:`scan_pickle`, :mod:`pickletools`: opcodes
  are listed, nothing is executed) for the classes and functions it would
  import; a file whose pickles import anything beyond the plain SB3, torch,
  numpy, gymnasium and collections classes a normal SB3 save holds (e.g.
  ``os.system``, ``builtins.eval``, or code stored by value, such as a lambda
  learning-rate schedule) is refused with :class:`UnsafeAgentError`.
* ``policy.pth`` is read with ``torch.load(..., weights_only=True)``: tensors
  only; any other pickled object is refused. Before that its nested zip's
  members and the tensor sizes it declares are checked (at most
  ``MAX_TENSOR_BYTES``, 256 MiB, inflated; each tensor inside its storage), so
  a few-KB file cannot inflate to gigabytes.
* the rebuilt actor must be the network SB3 builds from the zip: its hidden
  layers equal ``policy_kwargs["net_arch"]`` (the policy class's default,
  :data:`DEFAULT_PI`, when none is recorded), so weights with a layer removed
  are refused as SB3's own load refuses them.
* the observation and action spaces are the environment's (checked against
  the readable shapes and bounds in ``data``).

Supported (:func:`load_sb3_safe`): PPO and A2C with ``MlpPolicy``
(``ActorCriticPolicy``; Gaussian or gSDE, ``squash_output`` with gSDE; on a
``Discrete`` action space the ``Categorical`` distribution's probabilities or
log-probabilities), SAC (``SACPolicy``, also with gSDE and ``clip_mean``) and
sb3-contrib's TQC (``TQCPolicy``, the same actor), TD3 and DDPG
(``TD3Policy``), DQN (``DQNPolicy``: the Q-values of a ``Discrete`` action
space, :mod:`xaiframe.agents.discrete`), with any ``net_arch`` (a list, or a dict with ``pi``/``vf`` or
``pi``/``qf``) and a parameter-free activation (:data:`ACTIVATIONS`). The
deterministic action is SB3's ``model.predict(obs, deterministic=True)``: the
observation cast to float32, the actor's mean (``tanh`` of it for squashed
policies), then clipped to the action space (Gaussian) or rescaled from
``[-1, 1]`` to it (squashed: SAC, TD3, DDPG, gSDE with ``squash_output``),
the same float32 arithmetic as SB3's. MlpPolicy does no observation
normalisation for Box observations (``normalize_images`` only touches image
spaces, which are refused here); agents trained under ``VecNormalize`` need
its statistics (``obs_norm``: an ``.npz``/``.json`` with ``mean``, ``var``,
optional ``clip_obs`` and ``epsilon``).

Refused with :class:`UnsupportedAgentError` (each message suggests
``trust_agent``): CNN and MultiInput policies, custom feature extractors,
images, Dict or non-1-D observations, actions neither Box nor Discrete, recurrent
(LSTM) policies (also with ``trust_agent``: no function states -> actions), unknown activations,
layers other than Linear (LayerNorm, BatchNorm), a ``vecnormalize.pkl`` next
to the zip without ``obs_norm``. :func:`load_sb3_trusted` is SB3's own
``ALGO.load`` behind a :class:`UserWarning` that says it unpickles code.
"""
from __future__ import annotations

import re
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from xaiframe.agents.discrete import DISCRETE_OUTPUTS, output_meaning
from xaiframe.agents.mlp import MlpNetwork
from xaiframe.agents.sb3_zip import (
    ALGOS,
    RECURRENT_REFUSAL,
    TRUST_HINT,
    Sb3AgentError,
    Sb3Archive,
    UnsafeAgentError,
    UnsupportedAgentError,
    infer_algo,
    infer_algo_from_json,
    read_sb3_zip,
    readable_value,
    scan_pickle,
)
from xaiframe.core.artifacts import read_json_artifact

__all__ = [
    "ACTIVATIONS",
    "ALGOS",
    "DEFAULT_PI",
    "ObsNorm",
    "SafeSb3Policy",
    "Sb3AgentError",
    "Sb3Archive",
    "UnsafeAgentError",
    "UnsupportedAgentError",
    "infer_algo",
    "load_obs_norm",
    "load_sb3_safe",
    "load_sb3_trusted",
    "read_sb3_zip",
    "recorded_pi",
    "scan_pickle",
]

#: activation class names (``torch.nn``) accepted: parameter-free, built with their defaults as SB3 does
ACTIVATIONS = ("Tanh", "ReLU", "ELU", "LeakyReLU", "GELU", "SiLU", "Mish", "SELU", "CELU", "Sigmoid", "Softplus",
               "Softsign", "Hardtanh", "ReLU6", "Hardswish", "Hardsigmoid", "Tanhshrink", "LogSigmoid", "Identity")
_DEFAULT_ACTIVATION = {"ActorCriticPolicy": "Tanh", "SACPolicy": "ReLU", "TD3Policy": "ReLU", "DQNPolicy": "ReLU",
                       "TQCPolicy": "ReLU"}


# ---------------------------------------------------------------------------------------------- obs normalisation
@dataclass
class ObsNorm:
    """``VecNormalize``'s observation normalisation: ``clip((obs - mean) / sqrt(var + epsilon), ±clip_obs)``."""

    mean: np.ndarray
    var: np.ndarray
    clip_obs: float = 10.0
    epsilon: float = 1e-8

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return np.clip((obs - self.mean) / np.sqrt(self.var + self.epsilon), -self.clip_obs, self.clip_obs)


def load_obs_norm(path: str | Path, n_obs: int, trust: bool = False) -> ObsNorm:
    """Observation statistics from ``.npz``/``.json`` (``mean``, ``var``, optional ``clip_obs``, ``epsilon``).

    A ``vecnormalize.pkl`` (SB3's own, a pickle) only with ``trust=True``.
    """
    p = Path(path)
    if p.suffix.lower() == ".pkl":
        if not trust:
            raise UnsafeAgentError(f"{p}: a pickle (VecNormalize.save); the safe loader does not unpickle. Export "
                                   f"its statistics: np.savez('norm.npz', mean=venv.obs_rms.mean, "
                                   f"var=venv.obs_rms.var, clip_obs=venv.clip_obs, epsilon=venv.epsilon), or "
                                   f"{TRUST_HINT}")
        import pickle

        warnings.warn(f"unpickling {p} (trust_agent): this runs any code the file carries", UserWarning,
                      stacklevel=2)
        with p.open("rb") as f:
            vn = pickle.load(f)
        if not getattr(vn, "norm_obs", True):
            return ObsNorm(np.zeros(n_obs), np.ones(n_obs) - 1e-8, float("inf"), 1e-8)
        mean, var = vn.obs_rms.mean, vn.obs_rms.var
        clip, eps = float(vn.clip_obs), float(vn.epsilon)
    elif p.suffix.lower() == ".npz":
        try:
            with np.load(p, allow_pickle=False) as z:
                mean, var = z["mean"], z["var"]
                clip = float(z["clip_obs"]) if "clip_obs" in z else 10.0
                eps = float(z["epsilon"]) if "epsilon" in z else 1e-8
        except (OSError, KeyError, ValueError) as exc:
            raise Sb3AgentError(f"{p}: observation statistics: {exc}") from None
    elif p.suffix.lower() == ".json":
        doc = read_json_artifact(p, what="observation statistics")
        if not isinstance(doc, dict) or "mean" not in doc or "var" not in doc:
            raise Sb3AgentError(f"{p}: observation statistics need 'mean' and 'var'")
        mean, var = doc["mean"], doc["var"]
        clip, eps = float(doc.get("clip_obs", 10.0)), float(doc.get("epsilon", 1e-8))
    else:
        raise Sb3AgentError(f"{p}: observation statistics must be .npz or .json (or .pkl with trust)")
    mean, var = np.asarray(mean, dtype=np.float64).reshape(-1), np.asarray(var, dtype=np.float64).reshape(-1)
    if mean.shape != (n_obs,) or var.shape != (n_obs,):
        raise Sb3AgentError(f"{p}: mean/var must have {n_obs} entries (one per observation), got "
                            f"{mean.shape[0]}/{var.shape[0]}")
    if not (np.isfinite(mean).all() and np.isfinite(var).all() and (var >= 0).all()) or not clip > 0 \
            or not eps > 0:
        raise Sb3AgentError(f"{p}: mean/var must be finite (var >= 0), clip_obs and epsilon positive")
    return ObsNorm(mean, var, clip, eps)


# ---------------------------------------------------------------------------------------------- the policy
class SafeSb3Policy:
    """The deterministic actor of an SB3 policy, rebuilt from its weights: observations -> physical actions.

    ``__call__(obs)`` takes ``(n, n_obs)`` (or ``(n_obs,)``) and returns ``(n, n_actions)`` float32, equal to
    ``model.predict(obs, deterministic=True)``; for a Discrete action space (``output`` ``q``, ``probs`` or
    ``logits``) the ``n`` Q-values, probabilities or log-probabilities whose argmax that action is.
    ``describe()`` says what was rebuilt.
    """

    def __init__(self, *, algo: str, policy_class: str, hidden: list[tuple[Any, Any]], head: tuple[Any, Any],
                 activation: str, squash: bool, mean_clip: float | None, action_low: np.ndarray,
                 action_high: np.ndarray, obs_norm: ObsNorm | None = None, source: str = "",
                 sb3_version: str = "", sha256: str = "", output: str = "action") -> None:
        import torch

        self.algo = algo
        self.policy_class = policy_class
        self.activation = activation
        self.squash = bool(squash)
        self.mean_clip = mean_clip
        self.obs_norm = obs_norm
        self.source = source
        self.sb3_version = sb3_version
        self.sha256 = sha256
        self.output = output
        self._hidden = [(W.detach().to(torch.float32).contiguous(), None if b is None else
                         b.detach().to(torch.float32).contiguous()) for W, b in hidden]
        self._head = (head[0].detach().to(torch.float32).contiguous(),
                      None if head[1] is None else head[1].detach().to(torch.float32).contiguous())
        self._act = getattr(torch.nn, activation)()
        self.action_low = np.asarray(action_low, dtype=np.float32)
        self.action_high = np.asarray(action_high, dtype=np.float32)
        self.n_obs = int(self._hidden[0][0].shape[1] if self._hidden else self._head[0].shape[1])
        self.n_actions = int(self._head[0].shape[0])

    @property
    def layer_sizes(self) -> list[int]:
        return [self.n_obs] + [int(W.shape[0]) for W, _ in self._hidden] + [self.n_actions]

    def describe(self) -> dict[str, Any]:
        return {"algo": self.algo, "policy_class": self.policy_class, "layers": self.layer_sizes,
                "activation": self.activation, "output": output_meaning(self.output) if self.output != "action"
                else "tanh, rescaled to the action space" if self.squash
                else "mean, clipped to the action space", "obs_norm": self.obs_norm is not None,
                "file": self.source, "sha256": self.sha256, "sb3_version": self.sb3_version,
                "loader": "xaiframe.agents.sb3_safe (nothing unpickled)"}

    def policy_output(self, obs: Any) -> np.ndarray:
        """The network's output before the action-space mapping (tanh applied for squashed policies)."""
        import torch
        import torch.nn.functional as F

        x = np.asarray(obs)
        if x.ndim == 1:
            x = x[None, :]
        if self.obs_norm is not None:
            x = self.obs_norm(np.asarray(x, dtype=np.float64))
        with torch.no_grad():
            t = torch.from_numpy(np.array(x, dtype=np.float32))  # a copy: the runner's states are read-only
            for W, b in self._hidden:
                t = self._act(F.linear(t, W, b))
            t = F.linear(t, *self._head)
            if self.mean_clip is not None:
                t = F.hardtanh(t, -self.mean_clip, self.mean_clip)
            if self.squash:
                t = torch.tanh(t)
            elif self.output in ("probs", "logits"):  # torch's Categorical(logits=...).probs / .logits
                t = t - t.logsumexp(dim=-1, keepdim=True)  # torch's normalised logits, then its probs of them
                t = torch.softmax(t, dim=-1) if self.output == "probs" else t
            return t.numpy()

    def network(self) -> MlpNetwork:
        """This actor as data, for the ONNX export (:mod:`xaiframe.agents.onnx_export`)."""
        discrete = self.output != "action"
        head = {"probs": "softmax", "logits": "log_softmax", "q": "none"}.get(self.output, "none")
        if not discrete and self.squash:
            head = "hardtanh_tanh" if self.mean_clip is not None else "tanh"
        norm = self.obs_norm
        return MlpNetwork(
            layers=[(W.numpy(), None if b is None else b.numpy()) for W, b in self._hidden + [self._head]],
            activation=self.activation, head=head, mean_clip=self.mean_clip,
            action_map="none" if discrete else "scale" if self.squash else "clip",
            action_low=None if discrete else self.action_low, action_high=None if discrete else self.action_high,
            obs_mean=None if norm is None else norm.mean, obs_clip=None if norm is None else norm.clip_obs,
            obs_std=None if norm is None else np.sqrt(norm.var + norm.epsilon), output=self.output)

    def __call__(self, obs: Any) -> np.ndarray:
        a = self.policy_output(obs)
        if self.output != "action":
            return a
        if self.squash:  # SB3's BasePolicy.unscale_action, in the action space's float32
            return self.action_low + (0.5 * (a + 1.0) * (self.action_high - self.action_low))
        return np.clip(a, self.action_low, self.action_high)


def _parse_array(text: Any) -> np.ndarray | None:
    """``'[-1. -1. -8.]'`` (numpy's str of a small array, as SB3 writes bounds) as floats; None if elided."""
    if not isinstance(text, str) or "..." in text:
        return None
    parts = text.replace("[", " ").replace("]", " ").split()
    try:
        return np.array([float(s) for s in parts], dtype=np.float64)
    except ValueError:
        return None


def _check_space(archive: Sb3Archive, key: str, space: Any, what: str) -> None:
    saved = readable_value(archive.data.get(key))
    if not isinstance(saved, dict):
        return
    t = str(saved.get(":type:", ""))
    if "Discrete" in t and "MultiDiscrete" not in t and hasattr(space, "n"):
        n = str(saved.get("n", ""))
        if n.isdigit() and int(n) != int(space.n):
            raise Sb3AgentError(f"{archive.path}: the agent was trained with {n} discrete {what}s, the environment "
                                f"has {int(space.n)}")
        return
    if t and "Box" not in t:
        raise UnsupportedAgentError(f"{archive.path}: the agent's {what} space is {t}, the environment's is {space} "
                                    f"(the safe loader supports Box, and Discrete actions). {TRUST_HINT}")
    shape = saved.get("_shape")
    if isinstance(shape, list) and tuple(shape) != tuple(space.shape):
        raise Sb3AgentError(f"{archive.path}: the agent was trained on {what}s of shape {tuple(shape)}, the "
                            f"environment's are {tuple(space.shape)}")
    for bound in ("low", "high"):
        arr = _parse_array(saved.get(bound))
        if arr is None or arr.size != int(np.prod(space.shape)):
            continue
        env_b = np.asarray(getattr(space, bound), dtype=np.float64).reshape(-1)
        both_inf = np.isinf(arr) & np.isinf(env_b) & (np.sign(arr) == np.sign(env_b))
        close = np.isclose(arr, env_b, rtol=1e-6, atol=1e-6) | both_inf
        if not close.all():
            raise Sb3AgentError(f"{archive.path}: the agent was trained with {what} {bound} {arr.tolist()}, the "
                                f"environment has {env_b.tolist()}; wrap the environment the way it was trained "
                                f"(e.g. RescaleAction) and pass that environment")


def _linear(state: dict[str, Any], prefix: str, used: set[str], path: Path) -> tuple[Any, Any]:
    wk, bk = f"{prefix}.weight", f"{prefix}.bias"
    if wk not in state:
        raise UnsupportedAgentError(f"{path}: policy.pth has no {wk}. {TRUST_HINT}")
    W = state[wk]
    if W.ndim != 2:
        raise UnsupportedAgentError(f"{path}: {wk} has shape {tuple(W.shape)}, not a Linear layer's. {TRUST_HINT}")
    b = state.get(bk)
    if b is not None and tuple(b.shape) != (W.shape[0],):
        raise Sb3AgentError(f"{path}: {bk} has shape {tuple(b.shape)}, expected ({W.shape[0]},)")
    used.update({wk} | ({bk} if b is not None else set()))
    return W, b


def _sequential(state: dict[str, Any], prefix: str, used: set[str], path: Path) -> list[tuple[Any, Any]]:
    """Linear layers ``prefix.0, prefix.2, ...`` (an activation between each): SB3's ``create_mlp`` layout."""
    idx = sorted({int(m.group(1)) for k in state if (m := re.fullmatch(re.escape(prefix) + r"\.(\d+)\.\w+", k))})
    if idx != list(range(0, 2 * len(idx), 2)):
        raise UnsupportedAgentError(f"{path}: the layers under {prefix} are {idx}, not Linear layers with one "
                                    f"activation between each (LayerNorm/BatchNorm/Dropout?). {TRUST_HINT}")
    return [_linear(state, f"{prefix}.{i}", used, path) for i in idx]


def _activation(archive: Sb3Archive) -> str:
    raw = archive.policy_kwargs.get("activation_fn")
    if raw is None:
        return _DEFAULT_ACTIVATION[archive.policy_class]
    m = re.fullmatch(r"<class 'torch\.nn\.modules\.\w+\.(\w+)'>", str(raw))
    if not m or m.group(1) not in ACTIVATIONS:
        raise UnsupportedAgentError(f"{archive.path}: activation {raw!r} is not one the safe loader knows "
                                    f"(torch.nn {', '.join(ACTIVATIONS)}). {TRUST_HINT}")
    return m.group(1)


_KNOWN_KWARGS = {"net_arch", "activation_fn", "use_sde", "log_std_init", "squash_output", "full_std", "use_expln",
                 "clip_mean", "ortho_init", "optimizer_class", "optimizer_kwargs", "n_critics",
                 "share_features_extractor", "normalize_images", "features_extractor_class",
                 "features_extractor_kwargs", "lr_schedule", "sde_net_arch", "n_quantiles"}


#: the actor's hidden layers SB3 builds for an MlpPolicy when ``policy_kwargs`` has no ``net_arch``
#: (``ActorCriticPolicy``: ``dict(pi=[64, 64], vf=[64, 64])``; ``SACPolicy``: ``[256, 256]``; ``TD3Policy``, also
#: DDPG's: ``[400, 300]``)
DEFAULT_PI = {"ActorCriticPolicy": [64, 64], "SACPolicy": [256, 256], "TD3Policy": [400, 300], "DQNPolicy": [64, 64],
              "TQCPolicy": [256, 256]}


def _layer_list(v: Any) -> bool:
    return isinstance(v, list) and all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in v)


def recorded_pi(archive: Sb3Archive) -> tuple[list[int], str]:
    """The actor's hidden layer sizes SB3 builds from the zip's ``policy_kwargs``, and where they come from.

    As SB3's policies read ``net_arch``: absent or ``None``, the policy class's default (:data:`DEFAULT_PI`);
    a list, the same layers for the actor and the critic; a dict, its ``pi`` (``ActorCriticPolicy``: ``[]``
    when absent; SAC and TD3 need ``pi`` and ``qf``); ``[dict(pi=..., vf=...)]``, the form before SB3 1.8.
    Anything else (shared layers before the ``dict``) is refused as unsupported.
    """
    pc, kw = archive.policy_class, archive.policy_kwargs
    net_arch = kw.get("net_arch")
    if net_arch is None:
        return list(DEFAULT_PI[pc]), f"SB3's default for {pc} (the zip records no net_arch)"
    if pc == "ActorCriticPolicy" and isinstance(net_arch, list) and len(net_arch) == 1 and \
            isinstance(net_arch[0], dict):
        net_arch = net_arch[0]
    pi: Any = None
    if _layer_list(net_arch):
        pi = net_arch
    elif isinstance(net_arch, dict) and (pc == "ActorCriticPolicy" or {"pi", "qf"} <= set(net_arch)):
        pi = net_arch.get("pi", [])
    if not _layer_list(pi):
        raise UnsupportedAgentError(f"{archive.path}: policy_kwargs.net_arch {net_arch!r:.200} is not a layout the "
                                    f"safe loader rebuilds (a list of layer sizes, or a dict with 'pi'). "
                                    f"{TRUST_HINT}")
    return list(pi), "the zip's policy_kwargs.net_arch"


def _discrete_kind(p: Path, pc: str, discrete: bool, discrete_output: str | None) -> str:
    """What the actor outputs: ``action`` (Box), ``q`` (DQN), ``probs``/``logits`` (Categorical)."""
    if discrete_output is not None and discrete_output not in DISCRETE_OUTPUTS:
        raise Sb3AgentError(f"discrete_output must be one of {', '.join(DISCRETE_OUTPUTS)}, got {discrete_output!r}")
    if pc == "DQNPolicy":
        if not discrete:
            raise Sb3AgentError(f"{p}: a DQN agent needs a Discrete action space")
        if discrete_output is not None:
            raise Sb3AgentError(f"{p}: a DQN agent's outputs are its Q-values; discrete_output "
                                f"(--discrete-output {discrete_output}) is for PPO/A2C agents (Categorical)")
        return "q"
    if not discrete:
        if discrete_output is not None:
            raise Sb3AgentError(f"discrete_output (--discrete-output) goes with a Discrete action space; {p} acts "
                                f"on a Box one")
        return "action"
    if pc != "ActorCriticPolicy":
        raise Sb3AgentError(f"{p}: {pc} acts on Box actions, the environment's are Discrete (an agent for them is a "
                            f"DQN, or a PPO/A2C with a Categorical distribution)")
    return discrete_output or "probs"


def load_sb3_safe(path: str | Path, observation_space: Any, action_space: Any, *, algo: str | None = None,
                  obs_norm: str | Path | ObsNorm | None = None, discrete_output: str | None = None) -> SafeSb3Policy:
    """The deterministic actor of the SB3 zip at ``path`` for these spaces, without unpickling anything.

    ``algo`` (``ppo``, ``a2c``, ``sac``, ``td3``, ``ddpg``, ``dqn``, ``tqc``) is inferred from the zip when
    ``None`` and must agree with it otherwise. On a Discrete action space a PPO/A2C actor gives
    ``discrete_output`` (``probs``, the default, or ``logits``), a DQN its Q-values. Raises
    :class:`UnsafeAgentError`, :class:`UnsupportedAgentError` or :class:`Sb3AgentError` (all ``ValueError``).
    """
    from gymnasium import spaces

    try:
        archive = read_sb3_zip(path)
    except UnsafeAgentError:
        try:  # a recurrent policy's pickles hold its LSTM states: say what it is instead
            infer_algo_from_json(Path(path))
        except UnsupportedAgentError:
            raise
        except Sb3AgentError:
            pass
        raise
    p = archive.path
    if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
        raise UnsupportedAgentError(f"{p}: the safe loader supports flat Box observations only, the environment's "
                                    f"are {observation_space}. {TRUST_HINT}")
    discrete = isinstance(action_space, spaces.Discrete)
    if not discrete and (not isinstance(action_space, spaces.Box) or len(action_space.shape) != 1):
        raise UnsupportedAgentError(f"{p}: the safe loader supports flat Box and Discrete actions only, the "
                                    f"environment's are {action_space}. {TRUST_HINT}")
    pc = archive.policy_class
    if pc.startswith("Recurrent"):
        raise UnsupportedAgentError(f"{p}: {pc} is {RECURRENT_REFUSAL}")
    if pc not in _DEFAULT_ACTIVATION:
        what = "a CNN policy" if "Cnn" in pc else "a MultiInput (Dict observation) policy" if "MultiInput" in pc \
            else f"policy class {pc!r}"
        raise UnsupportedAgentError(f"{p}: {what}; the safe loader rebuilds MlpPolicy of PPO, A2C, SAC, TQC, TD3, "
                                    f"DDPG and DQN only. {TRUST_HINT}")
    output = _discrete_kind(p, pc, discrete, discrete_output)
    inferred = infer_algo(archive)
    if algo is not None:
        algo = str(algo).lower()
        if algo not in ALGOS:
            raise Sb3AgentError(f"unknown algorithm {algo!r}; known: {', '.join(ALGOS)}")
        if ALGOS[algo] != pc:
            raise Sb3AgentError(f"{p}: saved by an algorithm with {pc} (looks like {inferred}), not {algo}")
    else:
        algo = inferred
    unknown = sorted(set(archive.policy_kwargs) - _KNOWN_KWARGS)
    if unknown:
        raise UnsupportedAgentError(f"{p}: policy_kwargs {', '.join(unknown)} are not ones the safe loader knows "
                                    f"the effect of. {TRUST_HINT}")
    fe = archive.policy_kwargs.get("features_extractor_class")
    if fe is not None and "FlattenExtractor" not in str(fe):
        raise UnsupportedAgentError(f"{p}: custom features extractor {fe}. {TRUST_HINT}")
    _check_space(archive, "observation_space", observation_space, "observation")
    _check_space(archive, "action_space", action_space, "action")
    if obs_norm is None:
        for name in ("vecnormalize.pkl", "vec_normalize.pkl"):
            if (p.parent / name).exists():
                raise UnsupportedAgentError(
                    f"{p}: {p.parent / name} lies next to the agent: it was probably trained under VecNormalize, "
                    f"whose observation statistics the policy needs. Pass them (obs_norm / --obs-norm: an .npz or "
                    f".json with mean and var), or {TRUST_HINT} (and the .pkl)")
    elif not isinstance(obs_norm, ObsNorm):
        obs_norm = load_obs_norm(obs_norm, int(observation_space.shape[0]))

    kw, d, state = archive.policy_kwargs, archive.data, archive.state_dict
    activation = _activation(archive)
    use_sde = bool(d.get("use_sde", False) or kw.get("use_sde", False))
    used: set[str] = set()
    mean_clip = None
    if pc == "ActorCriticPolicy":
        hidden = _sequential(state, "mlp_extractor.policy_net", used, p)
        head = _linear(state, "action_net", used, p)
        squash = bool(use_sde and kw.get("squash_output", False)) and output == "action"
        allowed = ("mlp_extractor.value_net.", "value_net.", "log_std")
    elif pc == "DQNPolicy":  # q_net = Linear, act, ..., Linear (no activation on the Q-values)
        layers = _sequential(state, "q_net.q_net", used, p)
        hidden, head = layers[:-1], layers[-1]
        squash = False
        allowed = ("q_net_target.",)
    elif pc in ("SACPolicy", "TQCPolicy"):
        hidden = _sequential(state, "actor.latent_pi", used, p)
        if use_sde and "actor.mu.0.weight" in state:
            head = _linear(state, "actor.mu.0", used, p)
            mean_clip = float(kw.get("clip_mean", 2.0))
        else:
            head = _linear(state, "actor.mu", used, p)
        squash = True
        allowed = ("actor.log_std", "critic.", "critic_target.")
    else:  # TD3Policy (TD3, DDPG): mu = Linear, act, ..., Linear, Tanh
        layers = _sequential(state, "actor.mu", used, p)
        hidden, head = layers[:-1], layers[-1]
        squash = True
        allowed = ("actor_target.", "critic.", "critic_target.")
    leftover = sorted(k for k in state if k not in used and not k.startswith(allowed))
    if leftover:
        raise UnsupportedAgentError(f"{p}: policy.pth holds parameters the safe loader does not know how to use "
                                    f"({', '.join(leftover[:5])}{', ...' if len(leftover) > 5 else ''}): a custom "
                                    f"features extractor or layer. {TRUST_HINT}")
    # shapes chain from the observation to the action
    n_obs, n_act = int(observation_space.shape[0]), int(action_space.n if discrete else action_space.shape[0])
    dims = [n_obs]
    for W, _ in hidden + [head]:
        if int(W.shape[1]) != dims[-1]:
            raise Sb3AgentError(f"{p}: the actor's layers do not chain: a layer takes {int(W.shape[1])} inputs "
                                f"after {dims[-1]} (the environment has {n_obs} observations)")
        dims.append(int(W.shape[0]))
    if dims[-1] != n_act:
        raise Sb3AgentError(f"{p}: the actor outputs {dims[-1]} actions, the environment takes {n_act}")
    pi, source = recorded_pi(archive)
    if pi != dims[1:-1]:  # SB3 builds the network from net_arch and refuses weights of another shape
        raise Sb3AgentError(f"{p}: policy.pth's actor has hidden layers {dims[1:-1]}, {source} says {pi}: the "
                            f"network SB3 builds from this zip is not the one its weights describe (SB3's own load "
                            f"refuses it too); refused")
    for W, b in hidden + [head]:
        for t in (W, b):
            if t is not None and not bool(np.isfinite(t.detach().cpu().numpy()).all()):
                raise Sb3AgentError(f"{p}: the actor's weights contain NaN or inf")
    low, high = (np.zeros(n_act), np.ones(n_act)) if discrete else (np.asarray(action_space.low),
                                                                     np.asarray(action_space.high))
    if squash and not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise UnsupportedAgentError(f"{p}: a squashed policy needs finite action bounds, the environment's are "
                                    f"{low}..{high}")
    return SafeSb3Policy(algo=algo, policy_class=pc, hidden=hidden, head=head, activation=activation, squash=squash,
                         mean_clip=mean_clip, action_low=low, action_high=high, obs_norm=obs_norm, source=str(p),
                         sb3_version=archive.sb3_version, sha256=archive.sha256, output=output)


# ---------------------------------------------------------------------------------------------- trusted path
def _algo_class(algo: str) -> Any:
    import stable_baselines3 as sb3

    if algo == "tqc":
        try:
            from sb3_contrib import TQC
        except ImportError:
            raise Sb3AgentError("a TQC agent needs sb3-contrib (pip install sb3-contrib) for trust_agent; the safe "
                                "loader needs none") from None
        return TQC
    return {"ppo": sb3.PPO, "a2c": sb3.A2C, "sac": sb3.SAC, "td3": sb3.TD3, "ddpg": sb3.DDPG, "dqn": sb3.DQN}[algo]


def load_sb3_trusted(path: str | Path, algo: str | None = None, env: Any = None) -> Any:
    """SB3's own ``ALGO.load(path)`` (``device="cpu"``), after a :class:`UserWarning`: it unpickles code.

    ``algo`` is inferred from the zip (read safely first) when ``None``.
    """
    p = Path(path)
    if algo is None:
        try:
            algo = infer_algo(read_sb3_zip(p))
        except Sb3AgentError:  # pickled code, a CNN policy, ...: the readable JSON still names the policy's module
            algo = infer_algo_from_json(p)
    algo = str(algo).lower()
    if algo not in ALGOS:
        raise Sb3AgentError(f"unknown algorithm {algo!r}; known: {', '.join(ALGOS)}")
    warnings.warn(f"loading {p} with stable-baselines3's own {algo.upper()}.load (trust_agent): it unpickles the "
                  f"cloudpickled parts of the file, which runs any code they carry; only do this for files you "
                  f"made or trust", UserWarning, stacklevel=2)
    return _algo_class(algo).load(str(p), env=env, device="cpu")


def sb3_discrete_callable(model: Any, discrete_output: str | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """A Discrete-action SB3 model object's outputs: a DQN's Q-values (``model.q_net``), a PPO/A2C policy's
    probabilities or log-probabilities (``policy.get_distribution``), ``(n, n_actions)``."""
    import torch

    is_dqn = hasattr(model, "q_net")
    kind = _discrete_kind(Path(type(model).__name__), "DQNPolicy" if is_dqn else "ActorCriticPolicy", True,
                          discrete_output)

    def fn(X: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            t = torch.as_tensor(np.asarray(X, dtype=np.float32))
            if is_dqn:
                return model.q_net(t).numpy()
            dist = model.policy.get_distribution(t).distribution
            return (dist.probs if kind == "probs" else dist.logits).numpy()

    fn.output = kind  # type: ignore[attr-defined]
    return fn


def sb3_model_callable(model: Any) -> Callable[[np.ndarray], np.ndarray]:
    """``obs -> model.predict(obs, deterministic=True)`` clipped to the action space, ``(n, n_actions)`` float32."""
    space = model.action_space
    low, high = space.low, space.high
    n_out = int(np.prod(space.shape))

    def fn(X: np.ndarray) -> np.ndarray:
        a, _ = model.predict(np.asarray(X, dtype=np.float32), deterministic=True)
        return np.clip(np.asarray(a).reshape(len(X), n_out), low, high)

    return fn

