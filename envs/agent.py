"""Shipped agents: PPO actor networks stored as NumPy arrays plus JSON metadata (no pickle).

A trained stable-baselines3 PPO model is exported with :func:`export_sb3_policy`
to ``NAME.npz`` (the actor's layer weights ``W0, b0, W1, b1, ...`` and, when the
agent was trained with observation normalisation, ``obs_mean`` and
``obs_var``) and ``NAME.json`` (format name and version, layer sizes,
activation, whether outputs are tanh-squashed, the normalisation clip, and how
the agent was trained and how well it does). :func:`load_policy` rebuilds the
deterministic actor as a ``torch.nn.Module``; :func:`load_numpy_policy` as the
same arithmetic in NumPy (:mod:`xaiframe_envs.numpy_policy`), which is what
:func:`policy_black_box` wraps as an xaiframe BlackBox in physical units (clip
to [-1, 1], then the environment's ``scale_action``): explaining a shipped
agent needs no torch. Reading the files needs no torch either.

Both files are checked through :mod:`xaiframe.core.artifacts` before a network is
built; every problem is an :class:`xaiframe.core.artifacts.ArtifactError` (a
``ValueError``) ``"{file}: {field}: {problem}"``. The JSON must be strict
(no NaN), at most 256 MiB and 64 levels deep, format ``xaiframe-policy``
version 1 (the integer); ``layers`` a non-empty list (at most
:data:`MAX_LAYERS`) of ``[n_in, n_out]`` integer pairs from 1 to
:data:`MAX_WIDTH` that chain (each layer's ``n_in`` is the previous
``n_out``); ``activation`` one of ``relu``/``tanh``; ``squash`` and
``normalize_obs`` booleans; ``clip_obs`` a positive finite number. The npz
must be a readable archive (no pickled objects) holding exactly ``W{i}``
``(n_out, n_in)`` and ``b{i}`` ``(n_out,)`` per layer, plus ``obs_mean`` and
``obs_var`` ``(n_in,)`` (``obs_var >= 0``) when ``normalize_obs``; every
number finite with ``|v| <= 1e15``.
"""
from __future__ import annotations

import io
import tokenize
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from xaiframe.core.artifacts import (MAX_BYTES, ArtifactError, check_bool, check_choice, check_file, check_float,
                                     check_int, check_str, check_type, field, read_json_artifact, sub_field,
                                     write_bytes_atomic, write_json_atomic)
from xaiframe.core.blackbox import BlackBox
from xaiframe.core.environment import XaiEnv

from .numpy_policy import NumpyPolicy

__all__ = ["POLICY_FORMAT", "POLICY_VERSION", "AGENT_DIR", "PENDULUM_AGENT", "DOCKING_AGENT", "export_sb3_policy",
           "read_policy", "load_policy", "load_numpy_policy", "policy_black_box"]

POLICY_FORMAT = "xaiframe-policy"
POLICY_VERSION = 1
AGENT_DIR = Path(__file__).parent / "agents"
#: the shipped agents' files (paths without suffix: ``.npz`` weights, ``.json`` metadata)
PENDULUM_AGENT = AGENT_DIR / "pendulum"
DOCKING_AGENT = AGENT_DIR / "docking"
ACTIVATIONS = ("relu", "tanh")
#: most layers and widest layer an agent file may describe
MAX_LAYERS = 64
MAX_WIDTH = 100_000


def _actor_linears(policy: Any) -> list[Any]:
    from torch import nn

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
    from torch import nn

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
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_bytes_atomic(path.with_suffix(".npz"), buf.getvalue())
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
    write_json_atomic(path.with_suffix(".json"), meta, indent=2, sort_keys=True)
    return path.with_suffix(".npz")


def _check_meta(meta: Any, js: Path) -> list[list[int]]:
    layers = field(meta, "layers", js, types=list)
    if not layers:
        raise ArtifactError(js, "layers", "must list at least one layer")
    if len(layers) > MAX_LAYERS:
        raise ArtifactError(js, "layers", f"has {len(layers)} layers, more than {MAX_LAYERS}")
    sizes = []
    for i, pair in enumerate(layers):
        name = sub_field("layers", i)
        check_type(pair, list, js, name)
        if len(pair) != 2:
            raise ArtifactError(js, name, f"must be [n_in, n_out], got {len(pair)} item(s)")
        n_in, n_out = (check_int(v, js, sub_field(name, k), 1, MAX_WIDTH) for k, v in enumerate(pair))
        if sizes and n_in != sizes[-1][1]:
            raise ArtifactError(js, name, f"takes {n_in} inputs, but layer {i - 1} gives {sizes[-1][1]}")
        sizes.append([n_in, n_out])
    check_choice(field(meta, "activation", js), ACTIVATIONS, js, "activation")
    for key in ("squash", "normalize_obs"):
        v = field(meta, key, js, default=None)
        if v is not None:
            check_bool(v, js, key)
    clip = field(meta, "clip_obs", js, default=None)
    if clip is not None:
        check_float(clip, js, "clip_obs", positive=True)
    name = field(meta, "name", js, default=None)
    if name is not None:
        check_str(name, js, "name")
    return sizes


def _read_npz(npz: Path, expected: dict[str, tuple[int, ...]]) -> dict[str, np.ndarray]:
    check_file(npz, what="agent weights file", max_bytes=MAX_BYTES)
    arrays: dict[str, np.ndarray] = {}
    try:
        with np.load(npz, allow_pickle=False) as data:
            names = list(data.files)
            unknown = sorted(set(names) - set(expected))
            if unknown:
                raise ArtifactError(npz, None, f"holds arrays the metadata does not describe: {unknown}")
            missing = [k for k in expected if k not in names]
            if missing:
                raise ArtifactError(npz, missing[0], "array is missing")
            for k in expected:
                info = data.zip.getinfo(k + ".npy")
                if info.file_size > MAX_BYTES:
                    raise ArtifactError(npz, k, f"is {info.file_size:,} bytes unpacked, more than {MAX_BYTES:,}")
                arrays[k] = data[k]
    except ArtifactError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError, TypeError, RuntimeError,
            NotImplementedError, MemoryError, SyntaxError, AttributeError, IndexError, OverflowError,
            tokenize.TokenError) as exc:
        # numpy parses each array's header with ast.literal_eval: a flipped byte there is a SyntaxError
        raise ArtifactError(npz, None, f"is not a readable .npz archive (corrupt or truncated?): "
                                       f"{type(exc).__name__}: {exc}") from None
    for k, shape in expected.items():
        a = arrays[k]
        if a.dtype.kind not in "fiu":
            raise ArtifactError(npz, k, f"must hold numbers, holds {a.dtype}")
        if a.shape != shape:
            raise ArtifactError(npz, k, f"has shape {a.shape}, the metadata's layers say {shape}")
        af = a.astype(np.float64)
        bad = ~np.isfinite(af)
        if bad.any():
            i = tuple(int(v) for v in np.argwhere(bad)[0])
            raise ArtifactError(npz, f"{k}{list(i)}", f"is {af[i]}, expected a finite number")
        big = np.abs(af) > 1e15
        if big.any():
            i = tuple(int(v) for v in np.argwhere(big)[0])
            raise ArtifactError(npz, f"{k}{list(i)}", f"|{af[i]:.6g}| is more than the limit of 1e+15")
    if "obs_var" in arrays and np.any(arrays["obs_var"] < 0):
        raise ArtifactError(npz, "obs_var", "variances must not be negative")
    return arrays


def read_policy(path: str | Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """Read and check an exported actor's two files (no torch): ``(network keyword arguments, metadata)``.

    The keyword arguments build either forward pass: ``PolicyNetwork(**kw)`` or ``NumpyPolicy(**kw)``.
    Any problem with either file raises ``ArtifactError`` (a ``ValueError``).
    """
    if not isinstance(path, (str, Path)):
        raise ArtifactError(repr(path), None, f"an agent path must be a string or a path, got {type(path).__name__}")
    try:
        path = Path(path).with_suffix("")
        npz, js = path.with_suffix(".npz"), path.with_suffix(".json")
    except ValueError as exc:  # e.g. a path with an empty name
        raise ArtifactError(str(path), None, f"not a usable agent path: {exc}") from None
    meta = read_json_artifact(js, what="agent metadata", format=POLICY_FORMAT, versions={POLICY_VERSION})
    sizes = _check_meta(meta, js)
    expected: dict[str, tuple[int, ...]] = {}
    for i, (n_in, n_out) in enumerate(sizes):
        expected[f"W{i}"] = (n_out, n_in)
        expected[f"b{i}"] = (n_out,)
    normalize = bool(meta.get("normalize_obs") or False)
    if normalize:
        expected["obs_mean"] = expected["obs_var"] = (sizes[0][0],)
    arrays = _read_npz(npz, expected)
    clip = meta.get("clip_obs")
    kwargs = dict(weights=[(arrays[f"W{i}"], arrays[f"b{i}"]) for i in range(len(sizes))],
                  activation=meta["activation"], squash=bool(meta.get("squash") or False),
                  obs_mean=arrays.get("obs_mean") if normalize else None,
                  obs_var=arrays.get("obs_var") if normalize else None,
                  clip_obs=10.0 if clip is None else float(clip))
    return kwargs, meta


def load_policy(path: str | Path) -> tuple[Any, dict[str, Any]]:
    """Rebuild an exported actor as a ``torch.nn.Module`` (:class:`xaiframe_envs.torch_policy.PolicyNetwork`)."""
    kwargs, meta = read_policy(path)
    from .torch_policy import PolicyNetwork  # lazy: torch, only for the torch module (the NumPy forward needs none)

    net = PolicyNetwork(**kwargs)
    net.eval()
    return net, meta


def load_numpy_policy(path: str | Path) -> tuple[NumpyPolicy, dict[str, Any]]:
    """Rebuild an exported actor as its NumPy forward pass (:class:`xaiframe_envs.numpy_policy.NumpyPolicy`)."""
    kwargs, meta = read_policy(path)
    return NumpyPolicy(**kwargs), meta


def policy_black_box(path: str | Path, env: Any, name: str | None = None) -> BlackBox:
    """The exported actor as a BlackBox in the environment's physical action units (NumPy forward, no torch)."""
    policy, meta = load_numpy_policy(path)
    if policy.n_inputs != len(env.feature_names) or policy.n_outputs != len(env.action_names):
        raise ValueError(
            f"agent {path} maps {policy.n_inputs} -> {policy.n_outputs}, but the environment has "
            f"{len(env.feature_names)} features and {len(env.action_names)} actions"
        )
    if getattr(type(env), "scale_action", None) is XaiEnv.scale_action:
        act = policy.scaled(env.action_low, env.action_high)  # the scaling inside the forward pass, bitwise the same
    else:
        scale = env.scale_action

        def act(X: np.ndarray) -> np.ndarray:
            return scale(policy(X))

    return BlackBox.from_callable(act, env.feature_names, env.action_names,
                                  name=name or meta.get("name") or Path(path).stem)
