"""Deployed policy formats as agents: ONNX (through onnxruntime) and TorchScript, with an optional JSON sidecar.

``--agent policy.onnx`` runs the model with onnxruntime on the CPU; ``--agent policy.pt`` (a TorchScript
archive, ``torch.jit.save``) with ``torch.jit.load``. The spaces come from the environment (``--gym-id``);
a sidecar ``<model file>.json`` (``policy.onnx.json``, :data:`SIDECAR_DOC`) may name the features and
actions, say what the outputs are (physical or policy units; a discrete agent's Q-values, probabilities or
log-probabilities) and which of the model's inputs and outputs to use, and is checked against the
environment's spaces. A discrete-action model needs one (its outputs cannot be told apart otherwise).

What loading trusts:

* **ONNX** is a graph of standard operators run by onnxruntime: no code from the file runs. A model may
  keep its weights in external files; one naming a file outside its own folder is refused before
  onnxruntime reads anything.
* **TorchScript** is a program: ``torch.jit.load`` rebuilds the file's TorchScript classes and code (its own
  unpickler, not Python's, but PyTorch's security policy treats a TorchScript model as code from its
  author, and there is no safe mode), and calling it runs that code. It is loaded only with
  ``trust_agent=True`` (``--trust-agent``), like an SB3 zip through SB3's own loader.
"""
from __future__ import annotations

import hashlib
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from xaiframe.agents.discrete import OUTPUT_KINDS
from xaiframe.core.artifacts import (
    ArtifactError,
    check_choice,
    check_float_array,
    check_int,
    check_str,
    check_str_list,
    read_json_artifact,
    write_json_atomic,
)
from xaiframe.core.artifacts import field as json_field

__all__ = ["DEPLOYED_SUFFIXES", "SIDECAR_DOC", "SIDECAR_FORMAT", "SIDECAR_VERSION", "DeployedAgentError", "Sidecar",
           "is_torchscript", "load_deployed", "read_sidecar", "sidecar_path", "write_sidecar"]

DEPLOYED_SUFFIXES = (".onnx", ".pt", ".pth")
SIDECAR_FORMAT = "xaiframe-policy-sidecar"
SIDECAR_VERSION = 1
#: the sidecar's schema (``<model file>.json``, e.g. ``policy.onnx.json``); every key but the header is optional
SIDECAR_DOC = """\
{"format": "xaiframe-policy-sidecar", "format_version": 1,
 "observation": {"shape": [4],                       # the model's input per state
                 "names": ["x", "x_dot", ...]},      # feature names (default: --features, else obs0, ...)
 "action": {"type": "box", "shape": [1],             # a Box action space ...
            "low": [-2.0], "high": [2.0],            #   its bounds (checked against the environment's)
            "names": ["torque"]},                    #   action names
 # or      {"type": "discrete", "n": 2, "names": ["left", "right"],
 #          "outputs": "logits"}                     # what the model's n outputs are: probs, logits or q
 "model": {"input": "obs",                           # ONNX: the input to feed (default: the only one)
           "output": "action",                       # ONNX: the output to explain (default: the first);
                                                     #   TorchScript: an index when forward returns a tuple
           "units": "physical",                      # "physical" (clipped to the bounds) or "policy"
                                                     #   ([-1, 1], scaled to the bounds); Box actions only
           "action_output": "action"},               # informative: a discrete model's argmax output
 "source": {...}}                                    # free-form: what made the file (export-agent writes it)"""
_UNITS = ("physical", "policy")


class DeployedAgentError(ValueError):
    """A deployed model or sidecar that cannot be used: ``"FILE: problem"``."""


@dataclass
class Sidecar:
    """A read and checked sidecar (:data:`SIDECAR_DOC`); ``None`` fields were not given."""

    path: Path
    obs_shape: tuple[int, ...] | None = None
    feature_names: list[str] | None = None
    action_type: str | None = None
    action_shape: tuple[int, ...] | None = None
    action_low: np.ndarray | None = None
    action_high: np.ndarray | None = None
    n_discrete: int | None = None
    action_names: list[str] | None = None
    outputs: str | None = None
    input: str | None = None
    output: str | int | None = None
    units: str = "physical"
    source: dict[str, Any] = field(default_factory=dict)


def sidecar_path(model: str | Path) -> Path:
    """``policy.onnx`` -> ``policy.onnx.json``."""
    p = Path(model)
    return p.with_name(p.name + ".json")


def read_sidecar(path: str | Path) -> Sidecar:
    """The sidecar at ``path``, checked against :data:`SIDECAR_DOC`; ``ArtifactError`` naming the field."""
    p = Path(path)
    doc = read_json_artifact(p, what="policy sidecar", format=SIDECAR_FORMAT, versions={SIDECAR_VERSION})
    sc = Sidecar(p)
    obs = json_field(doc, "observation", p, types=dict, default=None) or {}
    if "shape" in obs:
        sc.obs_shape = (check_int(obs["shape"][0] if isinstance(obs["shape"], list) and len(obs["shape"]) == 1
                                  else None, p, "observation.shape", 1),)
    if "names" in obs:
        sc.feature_names = check_str_list(obs["names"], p, "observation.names", unique=True,
                                          length=sc.obs_shape[0] if sc.obs_shape else None)
    act = json_field(doc, "action", p, types=dict, default=None) or {}
    if act:
        sc.action_type = check_choice(json_field(act, "type", p, "action", types=str), ("box", "discrete"), p,
                                      "action.type")
        if sc.action_type == "box":
            shape = json_field(act, "shape", p, "action", types=list)
            sc.action_shape = (check_int(shape[0] if len(shape) == 1 else None, p, "action.shape", 1),)
            n = sc.action_shape[0]
            if "low" in act or "high" in act:
                sc.action_low = check_float_array(json_field(act, "low", p, "action"), p, "action.low", shape=(n,))
                sc.action_high = check_float_array(json_field(act, "high", p, "action"), p, "action.high",
                                                   shape=(n,))
                if np.any(sc.action_high <= sc.action_low):
                    raise ArtifactError(p, "action", "low must be below high in every entry")
        else:
            n = sc.n_discrete = check_int(json_field(act, "n", p, "action"), p, "action.n", 2)
            sc.outputs = check_choice(json_field(act, "outputs", p, "action", types=str), OUTPUT_KINDS, p,
                                      "action.outputs")
        if "names" in act:
            sc.action_names = check_str_list(act["names"], p, "action.names", unique=True, length=n)
    model = json_field(doc, "model", p, types=dict, default=None) or {}
    if "input" in model:
        sc.input = check_str(model["input"], p, "model.input", non_empty=True)
    if "output" in model:
        out = model["output"]
        sc.output = check_int(out, p, "model.output", 0) if isinstance(out, int) else \
            check_str(out, p, "model.output", non_empty=True)
    if "units" in model:
        sc.units = check_choice(model["units"], _UNITS, p, "model.units")
        if sc.units == "policy" and sc.action_type == "discrete":
            raise ArtifactError(p, "model.units", "goes with Box actions; a discrete model's outputs are its "
                                                  "action.outputs")
    sc.source = json_field(doc, "source", p, types=dict, default=None) or {}
    return sc


def write_sidecar(path: str | Path, *, n_obs: int, feature_names: list[str], action: dict[str, Any],
                  model: dict[str, Any], source: dict[str, Any]) -> Path:
    """Write a sidecar (:data:`SIDECAR_DOC`) atomically; returns its path."""
    doc = {"format": SIDECAR_FORMAT, "format_version": SIDECAR_VERSION,
           "observation": {"shape": [int(n_obs)], "names": list(feature_names)}, "action": action, "model": model,
           "source": source}
    return write_json_atomic(path, doc, indent=1)


def is_torchscript(path: str | Path) -> bool:
    """True for a TorchScript archive: a zip with a ``code/`` folder or ``constants.pkl`` (a state dict has neither)."""
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
    except (zipfile.BadZipFile, OSError):
        return False
    return any("/code/" in n or n.endswith("/constants.pkl") or n == "constants.pkl" for n in names)


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _check_external_data(path: Path) -> None:
    """An ONNX model's external weight files must lie in its own folder (onnxruntime would read any path)."""
    import onnx

    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # noqa: BLE001 - DecodeError and friends: not an ONNX protobuf
        raise DeployedAgentError(f"{path}: not an ONNX model ({type(exc).__name__}: "
                                 f"{str(exc).strip()[:200] or 'unreadable'})") from None
    root = path.parent.resolve()
    for t in model.graph.initializer:
        if t.data_location != onnx.TensorProto.EXTERNAL:
            continue
        loc = next((e.value for e in t.external_data if e.key == "location"), "")
        target = (root / loc).resolve()
        if Path(loc).is_absolute() or root not in (target, *target.parents):
            raise DeployedAgentError(f"{path}: initializer {t.name!r} keeps its data in {loc!r}, outside the model's "
                                     f"folder; refused before reading it")


def _onnx_callable(path: Path, sidecar: Sidecar | None, n_obs: int) -> tuple[Callable[[np.ndarray], np.ndarray],
                                                                               str]:
    import onnxruntime as ort

    _check_external_data(path)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1  # per-step calls on one state: threads cost more than they give
    opts.inter_op_num_threads = 1
    try:
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # noqa: BLE001 - onnxruntime's own exception types
        raise DeployedAgentError(f"{path}: onnxruntime cannot load it: {str(exc).strip().splitlines()[0][:300]}") \
            from None
    inputs, outputs = sess.get_inputs(), sess.get_outputs()
    want_in = sidecar.input if sidecar else None
    if want_in is None and len(inputs) != 1:
        raise DeployedAgentError(f"{path}: the model has {len(inputs)} inputs ({', '.join(i.name for i in inputs)}); "
                                 f"name the observation's in the sidecar's model.input")
    inp = inputs[0] if want_in is None else next((i for i in inputs if i.name == want_in), None)
    if inp is None:
        raise DeployedAgentError(f"{path}: no input {want_in!r} (inputs: {', '.join(i.name for i in inputs)})")
    want_out = sidecar.output if sidecar else None
    if isinstance(want_out, int):
        raise DeployedAgentError(f"{path}: model.output must name an ONNX output, got the index {want_out}")
    out = outputs[0] if want_out is None else next((o for o in outputs if o.name == want_out), None)
    if out is None:
        raise DeployedAgentError(f"{path}: no output {want_out!r} (outputs: {', '.join(o.name for o in outputs)})")
    dtypes = {"tensor(float)": np.float32, "tensor(double)": np.float64}
    if inp.type not in dtypes:
        raise DeployedAgentError(f"{path}: input {inp.name!r} is {inp.type}, not float or double observations")
    dtype = dtypes[inp.type]
    shape = list(inp.shape)
    if not shape or (isinstance(shape[-1], int) and shape[-1] != n_obs) or len(shape) > 2:
        raise DeployedAgentError(f"{path}: input {inp.name!r} has shape {shape}, the environment gives {n_obs} "
                                 f"observations per state: expected [batch, {n_obs}]")
    flat = len(shape) == 1
    one_row = flat or shape[0] == 1
    name_in, name_out = inp.name, out.name

    def fn(X: np.ndarray) -> np.ndarray:
        x = np.asarray(X, dtype=dtype)
        if one_row:  # a model with a fixed batch of one: state by state
            rows = [sess.run([name_out], {name_in: r if flat else r[None, :]})[0] for r in x]
            return np.stack([np.asarray(r, dtype=np.float64).reshape(-1) for r in rows])
        res = np.asarray(sess.run([name_out], {name_in: x})[0], dtype=np.float64)
        return res.reshape(len(x), -1)

    return fn, f"ONNX {path.name} (sha256 {_sha(path)[:12]}; onnxruntime CPU, input {name_in}, output {name_out})"


def _torchscript_callable(path: Path, sidecar: Sidecar | None, trust: bool) -> tuple[Callable[[np.ndarray],
                                                                                              np.ndarray], str]:
    if not trust:
        raise DeployedAgentError(f"{path}: a TorchScript program: torch.jit.load runs the code the file carries "
                                 f"(PyTorch has no safe mode for it); load it only if you trust its author, with "
                                 f"trust_agent=True (CLI --trust-agent), or export the policy to ONNX")
    import torch

    try:
        module = torch.jit.load(str(path), map_location="cpu")
    except Exception as exc:  # noqa: BLE001 - torch's RuntimeError and friends on a broken archive
        raise DeployedAgentError(f"{path}: torch.jit.load cannot load it: "
                                 f"{str(exc).strip().splitlines()[0][:300] if str(exc).strip() else type(exc).__name__}"
                                 ) from None
    module.eval()
    index = sidecar.output if sidecar and sidecar.output is not None else 0
    if not isinstance(index, int):
        raise DeployedAgentError(f"{path}: model.output must be an index for a TorchScript model, got {index!r}")

    def fn(X: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            res = module(torch.as_tensor(np.asarray(X, dtype=np.float32)))
        if isinstance(res, (tuple, list)):
            res = res[index]
        return res.detach().double().numpy().reshape(len(X), -1)

    return fn, f"TorchScript {path.name} (sha256 {_sha(path)[:12]}; torch.jit.load, trusted: runs its code)"


def load_deployed(path: str | Path, env: Any, *, trust_agent: bool = False, discrete_output: str | None = None
                  ) -> tuple[Callable[[np.ndarray], np.ndarray], str, str, Sidecar | None]:
    """``(fn, kind, description, sidecar)`` for an ONNX or TorchScript model on ``env`` (a GymAdapter).

    ``fn`` maps states to the model's outputs in physical units (``units: policy`` scaled, Box outputs
    clipped to the bounds); ``kind`` is ``"action"`` for a Box action space, else what the discrete outputs
    are (the sidecar's ``action.outputs``, or ``discrete_output``). Every problem is a
    :class:`DeployedAgentError` or ``ArtifactError`` (``ValueError``) naming the file.
    """
    p = Path(path)
    sp = sidecar_path(p)
    sidecar = read_sidecar(sp) if sp.is_file() else None
    n_obs, n_act = len(env.feature_names), len(env.action_names)
    discrete = env.discrete_actions is not None
    if sidecar is not None:
        if sidecar.obs_shape is not None and sidecar.obs_shape != (n_obs,):
            raise DeployedAgentError(f"{sp}: observation.shape is {list(sidecar.obs_shape)}, the environment gives "
                                     f"{n_obs} observations")
        if sidecar.action_type is not None and (sidecar.action_type == "discrete") != discrete:
            raise DeployedAgentError(f"{sp}: action.type is {sidecar.action_type}, the environment's actions are "
                                     f"{'discrete' if discrete else 'box'}")
        if sidecar.action_shape is not None and sidecar.action_shape != (n_act,):
            raise DeployedAgentError(f"{sp}: action.shape is {list(sidecar.action_shape)}, the environment takes "
                                     f"{n_act} actions")
        if sidecar.n_discrete is not None and sidecar.n_discrete != n_act:
            raise DeployedAgentError(f"{sp}: action.n is {sidecar.n_discrete}, the environment has {n_act} actions")
        if sidecar.action_low is not None and not (
                np.allclose(sidecar.action_low, env.action_low, rtol=1e-6, atol=1e-6) and
                np.allclose(sidecar.action_high, env.action_high, rtol=1e-6, atol=1e-6)):
            raise DeployedAgentError(f"{sp}: action bounds {sidecar.action_low.tolist()}..{sidecar.action_high.tolist()}"
                                     f" are not the environment's {env.action_low.tolist()}..{env.action_high.tolist()}")
    kind = "action"
    if discrete:
        kind = sidecar.outputs if sidecar is not None and sidecar.outputs else discrete_output or ""
        if discrete_output is not None and kind != discrete_output:
            raise DeployedAgentError(f"{sp}: action.outputs is {kind!r}, --discrete-output says {discrete_output!r}")
        if kind not in OUTPUT_KINDS:
            raise DeployedAgentError(f"{p}: a discrete-action model's outputs may be Q-values, probabilities or "
                                     f"log-probabilities; say which in its sidecar {sp.name} (action.outputs: "
                                     f"{' | '.join(OUTPUT_KINDS)}) or with --discrete-output")
    if p.suffix.lower() == ".onnx":
        fn, desc = _onnx_callable(p, sidecar, n_obs)
    elif is_torchscript(p):
        fn, desc = _torchscript_callable(p, sidecar, trust_agent)
    else:
        raise DeployedAgentError(f"{p}: neither an ONNX model nor a TorchScript archive")
    units = sidecar.units if sidecar is not None else "physical"
    probe = env.sample_states(2, np.random.default_rng(0)) if not env.needs_state_bounds else \
        np.zeros((2, n_obs))
    try:
        got = fn(probe)
    except Exception as exc:  # noqa: BLE001 - the model's own runtime failed on a valid state
        raise DeployedAgentError(f"{p}: the model failed on a state of the environment: {type(exc).__name__}: "
                                 f"{str(exc).strip()[:200]}") from None
    if got.shape != (2, n_act):
        raise DeployedAgentError(f"{p}: the model gives {got.shape[1] if got.ndim == 2 else got.shape} outputs per "
                                 f"state, the environment {'has' if discrete else 'takes'} {n_act} "
                                 f"{'actions' if discrete else 'action values'}")
    if discrete:
        return fn, kind, desc, sidecar
    low, high = env.action_low, env.action_high
    if units == "policy":
        def physical(X: np.ndarray) -> np.ndarray:
            return env.scale_action(fn(X))
    else:
        def physical(X: np.ndarray) -> np.ndarray:
            return np.clip(fn(X), low, high)
    return physical, kind, f"{desc}, {units} units", sidecar
