"""Explain your own agent without writing a plugin: a gymnasium environment plus an agent file.

:func:`from_gym` (exported as ``xaiframe.from_gym``) wraps a gymnasium
environment with Box observations and Box or Discrete actions in a
:class:`xaiframe.agents.gym_adapter.GymAdapter` and loads the agent as a
:class:`xaiframe.BlackBox` in the environment's physical action units::

    env, black_box = xaiframe.from_gym("Pendulum-v1", "sac.zip")
    run_explained(env, black_box, {"lmt": LMTExplainer(max_leaves=64)}, "runs/mine")

``agent`` is one of

* a stable-baselines3 (or sb3-contrib TQC) zip: loaded by
  :mod:`xaiframe.agents.sb3_safe` without unpickling anything (``algo``
  inferred from the zip); ``trust_agent=True`` uses SB3's own ``ALGO.load``
  instead, which unpickles (and so runs) code in the file, after a warning;
* a deployed model: ``.onnx`` (onnxruntime) or a TorchScript ``.pt``
  (``trust_agent`` only: it is code), with an optional sidecar
  (:mod:`xaiframe.agents.deployed`);
* a torch state dict with an architecture description: the path of a JSON
  file (or of the ``.pt``/``.pth`` with the JSON beside it, same stem) of
  format ``xaiframe-torch-policy`` version 1 (:data:`TORCH_POLICY_DOC`);
* ``"module:function"``: ``function()`` (no required arguments) returns the
  policy, or ``function`` is the policy when it takes the observations;
* a :class:`xaiframe.BlackBox`, an SB3 model object, or a callable.

A policy given as a callable maps observations ``(n, n_features)`` to
physical actions ``(n, n_actions)`` (the environment's own action space); the
black box clips them to the action bounds, as the environment applies them.
On a ``Discrete`` action space the black box gives one continuous output per
action (:mod:`xaiframe.agents.discrete`: a DQN's Q-values, a PPO/A2C
policy's probabilities or, with ``discrete_output="logits"``,
log-probabilities; a callable or deployed model says which with
``discrete_output`` or its sidecar), never clipped; the environment takes
their argmax.

An :class:`xaiframe.EnvSpec` is built on the fly (:func:`spec_name` of the
gymnasium id, e.g. ``gym_pendulum_v1``) and, unless ``register=False``,
registered in the process's plugin manager, so ``compare(spec.name, ...)``,
``environment_name_of`` and ``run.json`` know it; its ``agent_description``
(also the black box's name, which ``run.json`` stores as ``agent``) says what
the agent is, which file (sha256) and how it was loaded. :func:`resolve` is
the one call the command line makes; :func:`add_own_agent_options` adds its
options to a command.

:func:`resolve_recorded` rebuilds a run from its recorded ``own_agent``; a
run folder is data, so it imports or unpickles nothing the caller has not
named again (:func:`check_recorded`, docs/own-agent.md).
"""
from __future__ import annotations

import importlib
import inspect
import os
import re
import shlex
import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Mapping

import gymnasium as gym
import numpy as np

from xaiframe import plugins
from xaiframe.agents import deployed
from xaiframe.agents.discrete import OUTPUT_KINDS
from xaiframe.agents.gym_adapter import STATE_BOUNDS, GymAdapter, GymAdapterError
from xaiframe.agents.torch_policy import TORCH_POLICY_DOC, TORCH_POLICY_FORMAT, load_torch_policy, sha256_of
from xaiframe.core.blackbox import BlackBox
from xaiframe.core.environment import EnvSpec
from xaiframe.core.limits import MAX_SEED, check_count
from xaiframe.core.names import is_valid_name
from xaiframe.hookspecs import hookimpl
from xaiframe.plugins import environments, get_plugin_manager, plugin_errors, register_plugin

__all__ = ["ALGO_CHOICES", "TORCH_POLICY_DOC", "TORCH_POLICY_FORMAT", "OwnAgentError", "RecordedCodeError",
           "check_recorded", "from_gym", "load_agent",
           "resolve", "resolve_recorded", "spec_name", "unregister"]

ALGO_CHOICES = ("ppo", "a2c", "sac", "td3", "ddpg", "dqn", "tqc")
MODULE_FUNCTION_PATTERN = re.compile(r"[A-Za-z_][\w.]*:[A-Za-z_][\w.]*")


class OwnAgentError(ValueError):
    """A problem with the environment or the agent given to :func:`from_gym` (one line, names the input)."""


class RecordedCodeError(OwnAgentError):
    """A recorded recipe (run.json's ``own_agent``) would run code the current command line has not allowed."""


def _why(exc: BaseException) -> str:
    """``Type: first line of the message`` (at most 200 characters) of an exception from code xaiframe called."""
    msg = str(exc).strip()
    return f"{type(exc).__name__}: {msg.splitlines()[0][:200]}" if msg else type(exc).__name__


_AGENT_SUFFIXES = (".zip", ".json", ".pt", ".pth", ".onnx")  # read as files (never imported), found or not


def _agent_kind(agent: Any) -> str:
    """How :func:`load_agent` takes ``agent``: ``"file"`` (read, never imported), ``"module"`` (``module:function``:
    imported and called), ``"other"`` (a string it refuses) or ``"object"``."""
    if not isinstance(agent, (str, os.PathLike)):
        return "object"
    if Path(agent).is_file() or str(agent).lower().endswith(_AGENT_SUFFIXES):
        return "file"
    return "module" if isinstance(agent, str) and MODULE_FUNCTION_PATTERN.fullmatch(agent) else "other"


def spec_name(gym_id: str) -> str:
    """An xaiframe environment name for a gymnasium id: ``Pendulum-v1`` -> ``gym_pendulum_v1``."""
    s = re.sub(r"[^a-z0-9]+", "_", str(gym_id).lower()).strip("_")
    name = ("gym_" + s)[:64].rstrip("_") or "gym_env"
    if not is_valid_name(name):  # pragma: no cover - the substitution above always gives a valid name
        name = "gym_env"
    return name


# ---------------------------------------------------------------------------------------------- agents
def _sha256(path: Path) -> str:
    return sha256_of(path)


def _clipped(fn: Callable[[np.ndarray], Any], low: np.ndarray, high: np.ndarray,
             n_out: int) -> Callable[[np.ndarray], np.ndarray]:
    def call(X: np.ndarray) -> np.ndarray:
        out = np.asarray(fn(X), dtype=np.float64)
        if out.ndim == 1 and n_out == 1 and out.shape[0] == len(X):
            out = out[:, None]
        if out.shape != (len(X), n_out):
            raise ValueError(f"the agent returned shape {out.shape} for {len(X)} states, expected {(len(X), n_out)} "
                             f"(a policy callable must take a batch (n, n_features) and return (n, n_actions))")
        return np.clip(out, low, high)

    return call


def _load_torch_policy(path: Path, env: GymAdapter) -> tuple[Callable[[np.ndarray], np.ndarray], str]:
    try:
        fn, desc, _net = load_torch_policy(path, env)
    except ValueError as exc:
        raise OwnAgentError(str(exc)) from None
    return fn, desc


def _import_callable(spec: str) -> Any:
    mod_name, _, attr = spec.partition(":")
    added = False
    if os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.insert(0, os.getcwd())
        added = True
    try:
        obj: Any = importlib.import_module(mod_name)
    except ImportError as exc:
        raise OwnAgentError(f"agent {spec!r}: cannot import {mod_name}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - the module's own code failed as it was imported
        raise OwnAgentError(f"agent {spec!r}: importing {mod_name} failed: {_why(exc)}") from None
    finally:
        if added:
            sys.path.remove(os.getcwd())
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise OwnAgentError(f"agent {spec!r}: {mod_name} has no {attr}") from None
    if not callable(obj):
        raise OwnAgentError(f"agent {spec!r}: {attr} is not callable")
    try:
        sig = inspect.signature(obj)
        required = [p for p in sig.parameters.values() if p.default is p.empty and
                    p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    except (TypeError, ValueError):
        required = [None]
    if not required and not isinstance(obj, type):
        try:
            obj = obj()  # a factory
        except Exception as exc:  # noqa: BLE001 - the user's factory failed
            raise OwnAgentError(f"agent {spec!r}: {attr}() failed: {_why(exc)}") from None
    return obj


def _no_obs_norm(obs_norm: Any, what: str) -> None:  # obs_norm is not silently ignored
    if obs_norm is not None:
        raise OwnAgentError(f"obs_norm (--obs-norm) goes with a stable-baselines3 agent (a zip or a model object), "
                            f"not {what}: a torch policy's JSON has obs_mean/obs_std, a callable normalises itself")


def _sb3_object(model: Any, env: GymAdapter, obs_norm: Any, trust: bool, where: str = "",
                discrete_output: str | None = None) -> Callable[..., Any]:
    """An SB3 model object as ``obs -> action`` (a Discrete one's outputs: ``fn.output`` says which), its
    observation shape checked, ``obs_norm`` applied when given."""
    from xaiframe.agents import sb3_safe  # lazy: the SB3 loader (pickletools, zip checks) costs start-up

    shape, want = getattr(getattr(model, "observation_space", None), "shape", None), env.observation_space.shape
    if shape is not None and tuple(shape) != tuple(want):
        raise OwnAgentError(f"{where}the agent was trained on observations of shape {tuple(shape)}, the "
                            f"environment's are {tuple(want)}")
    if env.discrete_actions is not None:
        try:
            fn = sb3_safe.sb3_discrete_callable(model, discrete_output)
        except ValueError as exc:
            raise OwnAgentError(f"{where}{exc}") from None
        env.set_discrete_output(fn.output)
    else:
        fn = sb3_safe.sb3_model_callable(model)
    if obs_norm is None:
        return fn
    try:
        norm = sb3_safe.load_obs_norm(obs_norm, len(env.feature_names), trust=trust)
    except ValueError as exc:
        raise OwnAgentError(str(exc)) from None
    except Exception as exc:  # noqa: BLE001 - unreadable, or an unpickled object that is not VecNormalize's
        raise OwnAgentError(f"obs_norm {obs_norm}: not the observation statistics of a VecNormalize "
                            f"(VecNormalize.save): {_why(exc)}") from None
    return lambda X: fn(norm(X))


def _outputs_box(fn: Callable[[np.ndarray], Any], env: GymAdapter, name: str) -> BlackBox:
    """The black box of a Discrete agent's outputs (never clipped: the environment takes their argmax)."""
    return BlackBox.from_callable(fn, env.feature_names, env.action_names, name=name)


def load_agent(agent: Any, env: GymAdapter, *, algo: str | None = None, trust_agent: bool = False,
               obs_norm: Any = None, discrete_output: str | None = None) -> BlackBox:
    """``agent`` (module docstring) as a BlackBox on ``env``'s names, in physical units; its name describes it.

    On a Discrete action space this also names ``env``'s outputs after what the agent gives
    (``env.set_discrete_output``)."""
    discrete = env.discrete_actions is not None
    if discrete_output is not None and not discrete:
        raise OwnAgentError(f"discrete_output (--discrete-output {discrete_output}) goes with a Discrete action "
                            f"space; the environment's actions are Box")
    if discrete_output is not None and discrete_output not in OUTPUT_KINDS:
        raise OwnAgentError(f"discrete_output must be one of {', '.join(OUTPUT_KINDS)}, got {discrete_output!r}")
    features, actions = env.feature_names, env.action_names
    low, high = env.action_low, env.action_high
    n_out = len(actions)
    if algo is not None and str(algo).lower() not in ALGO_CHOICES:
        raise OwnAgentError(f"algo must be one of {', '.join(ALGO_CHOICES)}, got {algo!r}")
    from xaiframe.agents import sb3_safe  # lazy: the SB3 loader (pickletools, zip checks) costs every CLI start-up

    kind = _agent_kind(agent)
    if kind == "file":
        path = Path(agent)
        if not path.is_file():
            raise OwnAgentError(f"agent file {path} not found")
        if path.suffix.lower() == ".onnx" or (path.suffix.lower() in (".pt", ".pth") and
                                              not path.with_suffix(".json").exists() and
                                              deployed.is_torchscript(path)):
            _no_obs_norm(obs_norm, "a deployed model")
            try:
                fn, out_kind, desc, _sidecar = deployed.load_deployed(path, env, trust_agent=trust_agent,
                                                                      discrete_output=discrete_output)
            except ValueError as exc:
                raise OwnAgentError(str(exc)) from None
            if discrete:
                env.set_discrete_output(out_kind)
                return _outputs_box(fn, env, desc)
            return BlackBox.from_callable(fn, features, actions, name=desc)
        if path.suffix.lower() == ".zip":
            if trust_agent:
                try:
                    model = sb3_safe.load_sb3_trusted(path, algo)
                except ValueError as exc:
                    raise OwnAgentError(str(exc)) from None
                except Exception as exc:  # noqa: BLE001 - SB3's own loader on a file it cannot read
                    raise OwnAgentError(f"{path}: stable-baselines3 cannot load it (trust_agent): "
                                        f"{_why(exc)}") from None
                fn = _sb3_object(model, env, obs_norm, trust=True, where=f"{path}: ", discrete_output=discrete_output)
                desc = (f"{type(model).__name__} from {path.name} (sha256 {_sha256(path)[:12]}; stable-baselines3 "
                        f"load, trusted: unpickled)")
                if discrete:
                    return _outputs_box(fn, env, desc)
                return BlackBox.from_callable(_clipped(fn, low, high, n_out), features, actions, name=desc)
            try:
                policy = sb3_safe.load_sb3_safe(path, env.observation_space, env.env.action_space, algo=algo,
                                                obs_norm=obs_norm, discrete_output=discrete_output)
            except sb3_safe.Sb3AgentError as exc:
                raise OwnAgentError(str(exc)) from None
            d = policy.describe()
            desc = (f"{policy.algo.upper()} from {path.name} (sha256 {policy.sha256[:12]}; stable-baselines3 "
                    f"{policy.sb3_version or '?'} MlpPolicy {d['layers']} {policy.activation}, {d['output']}; "
                    f"safe loader, nothing unpickled)")
            if discrete:
                env.set_discrete_output(policy.output)
                return _outputs_box(lambda X: policy(X).astype(np.float64), env, desc)
            return BlackBox.from_callable(lambda X: policy(X).astype(np.float64), features, actions, name=desc)
        if discrete:
            raise OwnAgentError(f"{path}: a torch state-dict policy (xaiframe-torch-policy) acts on Box actions; for "
                                f"a Discrete one export it to ONNX with a sidecar saying what its outputs are")
        _no_obs_norm(obs_norm, "a torch policy")  # torch files are read with weights_only, trusted or not
        fn, desc = _load_torch_policy(path, env)
        return BlackBox.from_callable(_clipped(fn, low, high, n_out), features, actions, name=desc)
    if kind == "module":
        obj = _import_callable(agent)
        bb = load_agent(obj, env, algo=algo, trust_agent=trust_agent, obs_norm=obs_norm,
                        discrete_output=discrete_output)
        bb.name = f"{agent} ({bb.name})" if bb.name not in ("callable",) else agent
        return bb
    if kind == "other":
        raise OwnAgentError(f"agent {str(agent)!r} is neither a file (an SB3 .zip, a torch policy .json/.pt) nor "
                            f"module:function")
    if discrete and not (hasattr(agent, "predict") and hasattr(agent, "policy")):
        if discrete_output is None:  # a BlackBox or a callable: its outputs cannot be told apart
            raise OwnAgentError(f"on a Discrete action space say what the agent's {n_out} outputs are: "
                                f"discrete_output={' | '.join(OUTPUT_KINDS)} (CLI --discrete-output)")
        env.set_discrete_output(discrete_output)
        features, actions = env.feature_names, env.action_names
    if isinstance(agent, BlackBox):
        _no_obs_norm(obs_norm, "a BlackBox")
        if agent.n_features != len(features) or agent.n_outputs != n_out:
            raise OwnAgentError(f"the black box takes {agent.n_features} features and gives {agent.n_outputs} "
                                f"actions, the environment has {len(features)} and {n_out}")
        if agent.feature_names == features and agent.output_names == actions:
            return agent
        return BlackBox.from_callable(agent, features, actions, name=agent.name)
    if hasattr(agent, "predict") and hasattr(agent, "policy") and hasattr(agent, "action_space"):
        fn = _sb3_object(agent, env, obs_norm, trust_agent, discrete_output=discrete_output)
        if discrete:
            return _outputs_box(fn, env, f"{type(agent).__name__} model object")
        return BlackBox.from_callable(_clipped(fn, low, high, n_out),
                                      features, actions, name=f"{type(agent).__name__} model object")
    if callable(agent):
        _no_obs_norm(obs_norm, "a callable policy")
        if discrete:
            return _outputs_box(_clipped(agent, np.full(n_out, -np.inf), np.full(n_out, np.inf), n_out), env,
                                getattr(agent, "__qualname__", None) or type(agent).__name__)
        return BlackBox.from_callable(_clipped(agent, low, high, n_out), features, actions,
                                      name=getattr(agent, "__qualname__", None) or type(agent).__name__)
    raise OwnAgentError(f"agent must be a file path, module:function, a BlackBox or a callable, got "
                        f"{type(agent).__name__}")


# ---------------------------------------------------------------------------------------------- env + spec
def _gym_make(gym_id: str) -> gym.Env:
    """``gym.make(gym_id)``, every failure an :class:`OwnAgentError` (``module:EnvId`` imports ``module`` first)."""
    if not gym_id.strip() or gym_id.count(":") > 1:
        raise OwnAgentError(f"gym id {gym_id!r}: give a registered id (e.g. Pendulum-v1) or module:EnvId")
    try:
        return gym.make(gym_id)
    except gym.error.Error as exc:
        raise OwnAgentError(f"gymnasium cannot make {gym_id!r}: {exc}") from None
    except ImportError as exc:  # the module of module:EnvId; gymnasium's message says more after its first sentence
        raise OwnAgentError(f"gymnasium cannot make {gym_id!r}: cannot import {gym_id.partition(':')[0]} "
                            f"({str(exc).split('. ')[0]})") from None
    except Exception as exc:  # noqa: BLE001 - the environment's (or its module's) own code failed
        raise OwnAgentError(f"gymnasium cannot make {gym_id!r}: {_why(exc)}") from None


def _sidecar_names(path: Path, features: Any, actions: Any) -> tuple[Any, Any]:
    """The feature and action names a deployed model's sidecar gives, where the caller gave none."""
    sp = deployed.sidecar_path(path)
    if not sp.is_file() or (features is not None and actions is not None):
        return features, actions
    try:
        sc = deployed.read_sidecar(sp)
    except ValueError as exc:
        raise OwnAgentError(str(exc)) from None
    return (sc.feature_names if features is None else features), (sc.action_names if actions is None else actions)


def _make_env_factory(env_id_or_env: Any) -> tuple[Callable[[], gym.Env], str | None]:
    if isinstance(env_id_or_env, str):
        gym_id = env_id_or_env
        return (lambda: _gym_make(gym_id)), gym_id
    if isinstance(env_id_or_env, gym.Env):
        import copy

        spec = getattr(env_id_or_env, "spec", None)
        first = [env_id_or_env]
        try:  # a pristine copy to make further instances from, when gymnasium cannot make one from its spec
            template = copy.deepcopy(env_id_or_env) if spec is None else None
        except Exception:  # noqa: BLE001 - not copyable: further adapters share the given instance
            template = None

        def make() -> gym.Env:
            if first:  # the given instance for the first adapter; fresh ones after (from its gymnasium spec)
                return first.pop()
            if spec is not None:
                return gym.make(spec)
            return copy.deepcopy(template) if template is not None else env_id_or_env

        return make, getattr(spec, "id", None)
    raise OwnAgentError(f"env must be a gymnasium id or a gymnasium.Env, got {type(env_id_or_env).__name__}")


def _register(spec: EnvSpec) -> None:

    class _OwnAgentPlugin:
        @hookimpl
        def register_environments(self, register: Callable[[EnvSpec], None]) -> None:
            register(spec)

    pname = f"{_PLUGIN_PREFIX}{spec.name}"
    pm = get_plugin_manager()
    if pm.get_plugin(pname) is not None:
        pm.unregister(name=pname)
    register_plugin(_OwnAgentPlugin(), name=pname)


_PLUGIN_PREFIX = "xaiframe-own-agent:"


def unregister(name: str | None = None) -> list[str]:
    """Forget environments registered by :func:`resolve`/:func:`from_gym` (``name``, or all); returns their names."""
    pm = plugins.get_plugin_manager()
    gone = []
    for plugin_name, _plugin in list(pm.list_name_plugin()):
        if plugin_name and plugin_name.startswith(_PLUGIN_PREFIX) and name in (None, plugin_name[len(_PLUGIN_PREFIX):]):
            pm.unregister(name=plugin_name)
            gone.append(plugin_name[len(_PLUGIN_PREFIX):])
    if gone:
        plugins._registry = None  # the registry is rebuilt from the remaining plugins on next use
    return gone


def resolve(gym_id: Any, agent_path: Any, algo: str | None = None, features: Sequence[str] | str | None = None,
            control_period_s: float | None = None, state_bounds: str = "space", trust_agent: bool = False,
            seed: int = 0, *, actions: Sequence[str] | str | None = None, obs_norm: Any = None,
            register: bool = True, discrete_output: str | None = None) -> tuple[GymAdapter, BlackBox, EnvSpec]:
    """``(env, black_box, spec)`` for a gymnasium id (or env) and an agent; see the module docstring.

    ``state_bounds``: ``"space"`` (finite observation-space bounds, the agent's rollout percentiles for the
    rest) or ``"rollouts"`` (rollout percentiles for every feature); ``seed`` seeds those rollouts, and on a
    Discrete action space the range of logits or Q-values (:meth:`GymAdapter.fit_output_range`). A deployed
    model's sidecar names the features and actions when ``features``/``actions`` are not given. Every
    problem is an :class:`OwnAgentError` (a ``ValueError``) naming the input.
    """
    if state_bounds not in STATE_BOUNDS:
        raise OwnAgentError(f"state_bounds must be one of {', '.join(STATE_BOUNDS)}, got {state_bounds!r}")
    try:
        seed = check_count(seed, "seed", 0, MAX_SEED)
    except ValueError as exc:
        raise OwnAgentError(str(exc)) from None
    make_inner, gid = _make_env_factory(gym_id)
    given = (features, actions)
    if _agent_kind(agent_path) == "file" and str(agent_path).lower().endswith((".onnx", ".pt", ".pth")):
        features, actions = _sidecar_names(Path(agent_path), features, actions)
    inner = make_inner()
    try:
        env = GymAdapter(inner, feature_names=features, action_names=actions, control_period_s=control_period_s,
                         state_bounds=state_bounds)
    except GymAdapterError as exc:
        where = " (names from the agent's sidecar)" if (features, actions) != given else ""
        raise OwnAgentError(f"{gid or type(inner).__name__}: {exc}{where}") from None
    black_box = load_agent(agent_path, env, algo=algo, trust_agent=trust_agent, obs_norm=obs_norm,
                           discrete_output=discrete_output)
    bounds_info: dict[str, Any] = {}
    output_info: dict[str, Any] = {}
    try:
        if env.needs_state_bounds:
            bounds_info = env.fit_state_bounds(black_box, seed=seed)
        if env.needs_output_range:
            output_info = env.fit_output_range(black_box, seed=seed)
    except Exception as exc:  # noqa: BLE001 - the agent or the environment failed: say where
        raise OwnAgentError(f"the agent's rollouts for the state bounds failed: {type(exc).__name__}: "
                            f"{exc}") from None
    name = spec_name(gid or type(inner.unwrapped).__name__)

    existing = environments().get(name)
    if existing is not None and not existing.plugin.startswith(_PLUGIN_PREFIX):
        name = (name[:58] + "_agent")
    fixed = dict(feature_names=env.feature_names, action_names=env.discrete_actions or env.action_names,
                 control_period_s=env.control_period_s if env.control_period_source == "argument" else None,
                 state_bounds=state_bounds, state_low=env.state_low.copy(), state_high=env.state_high.copy())
    if env.discrete_actions is not None:
        fixed.update(discrete_output=env.discrete_output,
                     output_range=(float(env.action_low[0]), float(env.action_high[0])))
    sources = list(env.bounds_source)

    def __init__(self: GymAdapter, _inner: gym.Env | None = None) -> None:
        GymAdapter.__init__(self, _inner if _inner is not None else make_inner(), **fixed)
        self.bounds_source = list(sources)

    # the class carries what its instances have, as plugin environments' classes do (the plugin manager checks
    # the class's control_period_s at registration)
    cls = type(name, (GymAdapter,), {
        "__init__": __init__, "__module__": __name__,
        "__doc__": f"{gid}: GymAdapter with the valid ranges fixed by from_gym",
        "feature_names": env.feature_names, "feature_units": env.feature_units, "action_names": env.action_names,
        "action_units": env.action_units, "action_low": env.action_low.copy(), "action_high": env.action_high.copy(),
        "state_low": env.state_low.copy(), "state_high": env.state_high.copy(),
        "control_period_s": float(env.control_period_s)})
    env_out = cls(inner)
    if bounds_info:
        black_box_desc = (f"; state ranges of {', '.join(bounds_info['features'])} from {bounds_info['episodes']} "
                          f"agent episodes ({bounds_info['steps']} steps, seeds {bounds_info['seeds'][0]}-"
                          f"{bounds_info['seeds'][1]}, percentiles {bounds_info['percentiles'][0]:g}-"
                          f"{bounds_info['percentiles'][1]:g} %)")
    else:
        black_box_desc = ""
    if env.discrete_actions is not None:
        black_box_desc += (f"; {len(env.discrete_actions)} discrete actions, explained as {env.discrete_output} "
                           f"(range {env.action_low[0]:.6g}..{env.action_high[0]:.6g}"
                           f"{' observed over the agent episodes' if output_info else ''})")
    d = env_out.describe()
    spec = EnvSpec(
        name=name, make_env=cls, load_agent=lambda: black_box, gym_id=gid,
        description=(f"gymnasium {gid or d['class']} through xaiframe's GymAdapter (control period "
                     f"{env_out.control_period_s:g} s from {env_out.control_period_source}; state bounds "
                     f"'{state_bounds}'{black_box_desc})"),
        agent_description=black_box.name,
    )
    env_out.own_agent_spec = spec
    env_out.bounds_info = bounds_info
    # what resolve() was given, JSON-ready: a command can store it in run.json and resolve() again later
    env_out.own_agent_args = {
        "gym_id": gid, "agent": _recorded_path(agent_path),
        "algo": algo, "features": list(env_out.feature_names),
        "actions": list(env_out.discrete_actions or env_out.action_names),
        "control_period_s": control_period_s, "state_bounds": state_bounds, "trust_agent": bool(trust_agent),
        "seed": seed, "obs_norm": _recorded_path(obs_norm), "discrete_output": discrete_output,
        "state_low": env_out.state_low.tolist(), "state_high": env_out.state_high.tolist(),
        "bounds": bounds_info, **({"output_range": output_info} if output_info else {})}
    if register:
        _register(spec)
        if environments().get(name) is None or environments()[name].obj is not spec:
            why = [e for e in plugin_errors() if repr(name) in e]
            warnings.warn(f"the environment {name!r} could not be registered for compare(): "
                          f"{why[-1] if why else 'unknown reason'}", UserWarning, stacklevel=2)
    return env_out, black_box, spec


def _recorded_path(value: Any) -> str | None:
    """A path or ``module:function`` as run.json records it: an existing file made absolute (so a command in
    another folder finds it again), anything else as given; ``None`` for objects."""
    if not isinstance(value, (str, os.PathLike)):
        return None
    return str(Path(value).resolve()) if Path(value).exists() else str(value)


def _arg(value: str) -> str:
    """``value`` as the user would type it after a flag (shell-quoted; ``repr`` when it holds control characters)."""
    return shlex.quote(value) if value.isprintable() else repr(value)


def _same(given: Any, recorded: str) -> bool:
    """``given`` (the command line) names what ``recorded`` names: the same string, or the same file."""
    try:
        return str(given) == recorded or os.path.samefile(given, recorded)
    except (OSError, TypeError, ValueError):
        return False


def check_recorded(recipe: Mapping[str, Any], *, gym_id: str | None = None, agent: Any = None,
                   obs_norm: Any = None, trust_agent: bool = False) -> dict[str, Any]:
    """:func:`resolve`'s arguments from a recorded recipe (run.json's ``own_agent``), code confirmed by the caller.

    Nothing recorded runs code (docs/own-agent.md): a ``module:function`` agent needs ``agent`` equal to it, a
    ``module:EnvId`` gym id ``gym_id`` equal to it, an SB3 zip unpickled ``trust_agent`` and ``agent`` naming it, a
    pickled ``obs_norm`` ``trust_agent`` and ``obs_norm`` naming it, else :class:`RecordedCodeError` names the flag.
    Given values must name what the recipe does (same string or file) and are what is loaded; trust is the caller's,
    never the recipe's. Files read without code (safe SB3 loader, torch ``weights_only``) are read where recorded.
    """
    where = "run.json's own_agent"
    if not isinstance(recipe, Mapping):
        raise OwnAgentError(f"{where} is not an object")
    rec_gym, rec_agent, rec_norm, rec_trust = (recipe.get(k) for k in ("gym_id", "agent", "obs_norm", "trust_agent"))
    if not (isinstance(rec_gym, str) and rec_gym and isinstance(rec_agent, str) and rec_agent and isinstance(
            rec_norm, (str, type(None))) and isinstance(rec_trust, (bool, type(None)))):
        raise OwnAgentError(f"{where} needs gym_id and agent (non-empty strings), obs_norm a string or null, "
                            f"trust_agent true or false")
    for flag, given, recorded in (("--gym-id", gym_id, rec_gym), ("--agent", agent, rec_agent),
                                  ("--obs-norm", obs_norm, rec_norm)):
        if given is not None and (recorded is None or not _same(given, recorded)):
            raise OwnAgentError(f"{flag} {str(given)!r} is not the run's ({where}.{flag[2:].replace('-', '_')} is "
                                f"{recorded!r}); give the run's or leave {flag} out")
    refuse = "; a run folder cannot allow that"
    if ":" in rec_gym and gym_id is None:
        raise RecordedCodeError(f"{where}.gym_id {rec_gym!r} makes gymnasium import the module "
                                f"{rec_gym.partition(':')[0]!r}, which runs its code{refuse}: give --gym-id "
                                f"{_arg(rec_gym)} again to allow it")
    kind = _agent_kind(rec_agent)
    sb3_zip = kind == "file" and Path(rec_agent).suffix.lower() == ".zip"  # as load_agent tells a zip
    if kind == "module" and agent is None:
        mod, _, fn = rec_agent.partition(":")
        raise RecordedCodeError(f"{where}.agent {rec_agent!r} imports the module {mod!r} and calls {fn}, which runs "
                                f"code{refuse}: give --agent {_arg(rec_agent)} again to allow it")
    if rec_trust and not trust_agent and sb3_zip:
        raise RecordedCodeError(f"{where}.trust_agent is true: stable-baselines3's own loader unpickles the agent "
                                f"{rec_agent!r}, which runs any code in it{refuse}: give --trust-agent --agent "
                                f"{_arg(rec_agent)} to allow it (or set trust_agent to false to use the safe loader)")
    if trust_agent and sb3_zip and agent is None:
        raise RecordedCodeError(f"--trust-agent unpickles the run's agent {rec_agent!r}, which runs any code in it, "
                                f"and a run folder cannot choose the file: name it with --agent {_arg(rec_agent)} too")
    if rec_norm is not None and Path(rec_norm).suffix.lower() not in (".npz", ".json") and not (
            trust_agent and obs_norm is not None):  # a .pkl (VecNormalize.save) is unpickled
        raise RecordedCodeError(f"{where}.obs_norm {rec_norm!r} is not .npz/.json statistics but a pickle "
                                f"(VecNormalize.save): unpickling it runs any code in it{refuse}: give --trust-agent "
                                f"--obs-norm {_arg(rec_norm)} to allow it")
    seed = recipe.get("seed") or 0
    if agent is None:  # a Path, never taken for module:function (should the file vanish before it is read)
        agent = Path(rec_agent)
    return {"gym_id": gym_id if gym_id is not None else rec_gym, "agent_path": agent, "algo": recipe.get("algo"),
            "features": recipe.get("features"), "actions": recipe.get("actions"),
            "control_period_s": recipe.get("control_period_s"), "state_bounds": recipe.get("state_bounds") or "space",
            "trust_agent": bool(trust_agent), "seed": seed, "obs_norm": obs_norm if obs_norm is not None else rec_norm,
            "discrete_output": recipe.get("discrete_output")}


def resolve_recorded(recipe: Mapping[str, Any], *, gym_id: str | None = None, agent: Any = None,
                     obs_norm: Any = None, trust_agent: bool = False,
                     register: bool = True) -> tuple[GymAdapter, BlackBox, EnvSpec]:
    """:func:`resolve` again from ``env.own_agent_args`` as a run stored it (run.json's ``own_agent``), code in it
    only when the keyword arguments (the caller's command line) name it again (:func:`check_recorded`)."""
    kwargs = check_recorded(recipe, gym_id=gym_id, agent=agent, obs_norm=obs_norm, trust_agent=trust_agent)
    try:
        return resolve(**kwargs, register=register)
    except (KeyError, TypeError) as exc:
        raise OwnAgentError(f"a recorded own agent lacks or mistypes {exc}") from None


def from_gym(env_id_or_env: Any, agent: Any, *, algo: str | None = None,
             features: Sequence[str] | str | None = None, control_period_s: float | None = None,
             state_bounds: str = "space", trust_agent: bool = False, seed: int = 0,
             actions: Sequence[str] | str | None = None, obs_norm: Any = None,
             register: bool = True, discrete_output: str | None = None) -> tuple[GymAdapter, BlackBox]:
    """``(env, black_box)`` for ``run_explained``: your gymnasium environment and agent (module docstring).

    The environment's :class:`xaiframe.EnvSpec` is ``env.own_agent_spec`` (registered for ``compare`` unless
    ``register=False``).
    """
    env, black_box, _spec = resolve(env_id_or_env, agent, algo=algo, features=features,
                                    control_period_s=control_period_s, state_bounds=state_bounds,
                                    trust_agent=trust_agent, seed=seed, actions=actions, obs_norm=obs_norm,
                                    register=register, discrete_output=discrete_output)
    return env, black_box


