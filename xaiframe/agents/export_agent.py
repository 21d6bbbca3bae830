"""``export-agent``: the ONNX a robot runs, from a run folder, an SB3 zip, a torch policy or a shipped agent's files.

:func:`export_agent` finds the source's network (:class:`~xaiframe.agents.mlp.MlpNetwork`) and the policy as
xaiframe explains it (the reference the export is checked against), then writes the ONNX and its sidecar
(:func:`xaiframe.agents.onnx_export.export_onnx`). Sources:

* a run folder of an own agent: rebuilt from ``run.json``'s ``own_agent`` under the run-folder rule
  (:func:`xaiframe.agents.own_agent.check_recorded`: nothing recorded runs code);
* an SB3 (or TQC) zip, a torch state-dict policy (``.json``/``.pt`` with its JSON), with ``gym_id``;
* the ``xaiframe-policy`` files shipped agents are stored in (``NAME.json`` + ``NAME.npz``), with ``env``,
  the installed environment whose action bounds the actions are scaled to.

Only networks xaiframe rebuilds from data can be exported; a ``module:function`` agent, a trusted
(unpickled) zip, a TorchScript program or an ONNX model are refused with what to do instead.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from xaiframe.agents import sb3_safe
from xaiframe.agents.mlp import POLICY_FILE_FORMAT, MlpNetwork, read_policy_files
from xaiframe.agents.onnx_export import export_onnx
from xaiframe.agents.own_agent import OwnAgentError, check_recorded, resolve
from xaiframe.agents.torch_policy import load_torch_policy
from xaiframe.core.artifacts import read_json_artifact
from xaiframe.core.blackbox import BlackBox
from xaiframe.core.environment import XaiEnv
from xaiframe.plugins import environments

__all__ = ["CHECK_STATES", "export_agent"]

#: states the export is checked on (drawn in the environment's valid ranges)
CHECK_STATES = 2000


def _network_of(agent: Path, env: Any, algo: str | None, obs_norm: Any, discrete_output: str | None) -> MlpNetwork:
    """The network of an agent file xaiframe reads as data (an SB3 zip, a torch state-dict policy)."""
    suffix = agent.suffix.lower()
    if suffix == ".zip":
        try:
            policy = sb3_safe.load_sb3_safe(agent, env.observation_space, env.env.action_space, algo=algo,
                                            obs_norm=obs_norm, discrete_output=discrete_output)
        except sb3_safe.Sb3AgentError as exc:
            raise OwnAgentError(f"{exc} (export-agent reads zips with the safe loader only)") from None
        return policy.network()
    if suffix == ".onnx":
        raise OwnAgentError(f"{agent}: already an ONNX model; copy it (and its sidecar)")
    if suffix in (".json", ".pt", ".pth") and (suffix == ".json" or agent.with_suffix(".json").exists()):
        try:
            return load_torch_policy(agent, env)[2]
        except ValueError as exc:
            raise OwnAgentError(str(exc)) from None
    raise OwnAgentError(f"{agent}: a TorchScript program or another format export-agent cannot rebuild as a network; "
                        f"export it to ONNX with the tool that made it (torch.onnx.export)")


def _action_doc(env: Any) -> dict[str, Any]:
    if getattr(env, "discrete_actions", None) is not None:
        return {"type": "discrete", "n": len(env.discrete_actions), "names": list(env.discrete_actions),
                "outputs": env.discrete_output}
    return {"type": "box", "shape": [len(env.action_names)], "low": [float(v) for v in env.action_low],
            "high": [float(v) for v in env.action_high], "names": list(env.action_names)}


def _check_states(env: Any, seed: int) -> np.ndarray:
    return np.asarray(env.sample_states(CHECK_STATES, np.random.default_rng(seed)), dtype=np.float64)


def export_agent(source: str | Path, out: str | Path, *, gym_id: str | None = None, env_name: str | None = None,
                 algo: str | None = None, obs_norm: Any = None, discrete_output: str | None = None,
                 features: Any = None, actions: Any = None, seed: int = 0) -> dict[str, Any]:
    """Export ``source`` (module docstring) to the ONNX file ``out`` and ``out.json``; returns what was written.

    Every problem is an :class:`~xaiframe.agents.own_agent.OwnAgentError` (a ``ValueError``) naming it.
    """
    src = Path(source)
    out = Path(out)
    if out.suffix.lower() != ".onnx":
        raise OwnAgentError(f"--onnx {out}: name the file .onnx")
    if src.is_dir():
        if gym_id is not None or env_name is not None:
            raise OwnAgentError(f"{src} is a run folder: its environment and agent come from its run.json; leave "
                                f"--gym-id/--env out")
        meta = read_json_artifact(src / "run.json", what="run.json")
        recipe = meta.get("own_agent") if isinstance(meta, dict) else None
        if not recipe:
            env = meta.get("env") if isinstance(meta, dict) else None
            raise OwnAgentError(f"{src}: the run explains {env!r}'s shipped agent, which its plugin loads; export the "
                                f"agent's files instead: xaiframe export-agent AGENT.json --env {env} --onnx {out} "
                                f"(the {POLICY_FILE_FORMAT} JSON beside its .npz)")
        kwargs = check_recorded(recipe)
        agent = Path(kwargs["agent_path"])
        env, black_box, _spec = resolve(**kwargs, register=False)
        net = _network_of(agent, env, kwargs.get("algo"), kwargs.get("obs_norm"), kwargs.get("discrete_output"))
        what = {"kind": "run folder", "run": str(src.resolve()), "agent": str(agent), "gym_id": kwargs["gym_id"]}
    elif src.suffix.lower() == ".json" and _format_of(src) == POLICY_FILE_FORMAT:
        env, black_box, net = _shipped(src, env_name)
        what = {"kind": POLICY_FILE_FORMAT, "agent": str(src.resolve()), "env": env_name}
    else:
        if env_name is not None:
            raise OwnAgentError(f"--env goes with a shipped agent's {POLICY_FILE_FORMAT} JSON; {src} needs --gym-id")
        if gym_id is None:
            raise OwnAgentError(f"{src}: give the gymnasium environment it acts in (--gym-id ID): its spaces")
        env, black_box, _spec = resolve(gym_id, src, algo=algo, obs_norm=obs_norm, discrete_output=discrete_output,
                                        features=features, actions=actions, seed=seed, register=False)
        net = _network_of(src, env, algo, obs_norm, discrete_output)
        what = {"kind": "agent file", "agent": str(src.resolve()), "gym_id": gym_id}
    states = _check_states(env, seed)
    try:
        check = export_onnx(net, out, states=states, reference=black_box, feature_names=list(env.feature_names),
                            action=_action_doc(env), source={**what, "black_box": black_box.name})
    except ValueError as exc:
        raise OwnAgentError(f"{out}: {exc}") from None
    return {"onnx": str(out), "sidecar": str(out.with_name(out.name + ".json")), "check": check,
            "outputs": list(env.action_names), "source": what}


def _format_of(path: Path) -> Any:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc.get("format") if isinstance(doc, dict) else None


def _shipped(path: Path, env_name: str | None) -> tuple[Any, Any, MlpNetwork]:
    """An installed environment, the shipped-format agent's network on its action bounds, and its forward."""
    if env_name is None:
        raise OwnAgentError(f"{path}: a {POLICY_FILE_FORMAT} agent's actions are scaled to an environment's bounds: "
                            f"give it (--env NAME)")
    envs = environments()
    if env_name not in envs:
        raise OwnAgentError(f"--env {env_name!r}: not an installed environment ({', '.join(sorted(envs))})")
    env = envs[env_name].obj.make_env()
    if getattr(type(env), "scale_action", None) is not XaiEnv.scale_action:
        raise OwnAgentError(f"--env {env_name}: its scale_action is its own, not the linear map the export writes")
    try:
        net = read_policy_files(path, env.action_low, env.action_high)
    except ValueError as exc:
        raise OwnAgentError(str(exc)) from None
    if net.n_inputs != len(env.feature_names) or net.n_outputs != len(env.action_names):
        raise OwnAgentError(f"{path}: maps {net.n_inputs} -> {net.n_outputs}, {env_name} has "
                            f"{len(env.feature_names)} features and {len(env.action_names)} actions")
    return env, BlackBox.from_callable(net.forward, env.feature_names, env.action_names, name=path.name), net
