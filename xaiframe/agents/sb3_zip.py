"""A stable-baselines3 zip read without unpickling it: members bounded in size, the pickled ``data`` only
*scanned* against an allow-list of globals, its JSON and the policy's tensors returned as data
(:func:`read_sb3_zip`), and the algorithm inferred from them (:func:`infer_algo`).

``policy.pth`` is a zip too (torch's format, members possibly deflated): before torch reads it, its members'
inflated sizes and the storages and tensor shapes its ``data.pkl`` declares are checked against
:data:`MAX_TENSOR_BYTES` and against each other (:func:`check_tensor_zip`). Where ``policy_kwargs`` is
pickled, its plain values are read from the pickle's opcodes (:func:`pickle_data`, nothing unpickled) and
must agree with the readable copy beside it (:func:`merge_pickled_kwargs`): SB3 builds from the pickle.

:mod:`xaiframe.agents.sb3_safe` rebuilds the actor from what this returns."""
from __future__ import annotations

import base64
import binascii
import hashlib
import io
import json
import math
import pickletools
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

#: algorithms this module knows, with the policy class each one's MlpPolicy is
ALGOS = {"ppo": "ActorCriticPolicy", "a2c": "ActorCriticPolicy", "sac": "SACPolicy", "td3": "TD3Policy",
         "ddpg": "TD3Policy", "dqn": "DQNPolicy", "tqc": "TQCPolicy"}
#: why a recurrent policy (sb3-contrib's RecurrentPPO) is refused, and what to do instead
RECURRENT_REFUSAL = ("a recurrent (LSTM) policy: its action depends on a hidden state carried from step to step, "
                     "not on the observation alone, so it is no function states -> actions that an explainer or a "
                     "surrogate tree can explain; train a feed-forward policy (PPO, A2C, SAC, TQC, ...; give it "
                     "memory through observations, e.g. VecFrameStack) and explain that")

#: largest member of the zip read into memory (a zip bomb is refused before it is inflated)
MAX_MEMBER_BYTES = 256 * 1024 * 1024
#: largest total, inflated, of the members of ``policy.pth`` (itself a zip) and of the tensors its pickle declares
MAX_TENSOR_BYTES = 256 * 1024 * 1024
#: largest ``data.pkl`` inside ``policy.pth`` (a policy's is a few KB)
MAX_TENSOR_PICKLE_BYTES = 16 * 1024 * 1024

TRUST_HINT = ("if you trust this file (you trained it yourself), load it with SB3's own loader: trust_agent=True "
               "(CLI --trust-agent), which unpickles the code inside it")


class Sb3AgentError(ValueError):
    """An SB3 zip that cannot be loaded safely: ``"FILE: problem"``."""


class UnsafeAgentError(Sb3AgentError):
    """The zip carries pickled code (or objects other than tensors in ``policy.pth``): refused, nothing run."""


class UnsupportedAgentError(Sb3AgentError):
    """A policy the safe loader cannot rebuild (CNN, Dict observations, an unknown activation, ...)."""


# ---------------------------------------------------------------------------------------------- pickle scan
_CLOUDPICKLE_MODULE = "cloudpickle.cloudpickle"

_CP_NAMES = {"_make_function", "_builtin_type", "_function_setstate", "_make_cell", "_make_empty_cell", "subimport",
             "_make_dict_keys", "_make_dict_values", "_make_dict_items"}

_CLASS = r"[A-Z][A-Za-z0-9_]*"


_SB3 = r"(?:stable_baselines3|sb3_contrib)"

_NP_CORE = r"numpy(?:\._core|\.core)?(?:\.multiarray|\.numeric)?"

#: (module regex, name regex) pairs a normal SB3 save's pickles import: data classes, no functions that act
_ALLOWED_GLOBALS = [
    (_SB3 + r"(?:\.\w+)*\.policies", _CLASS),
    (_SB3 + r"\.common\.(?:buffers|type_aliases|noise|distributions|torch_layers|policies)", _CLASS),
    (_SB3 + r"\.common\.utils", r"[A-Z]\w*Schedule"),
    (_SB3 + r"\.her\.her_replay_buffer", _CLASS),
    (r"torch\.nn\.modules\.(?:activation|linear|flatten|normalization|dropout|batchnorm|container)", _CLASS),
    (r"torch\.optim(?:\.\w+)?", _CLASS),
    (r"torch", r"(?:float16|float32|float64|bfloat16|int32|int64|bool|device|Size)"),
    (r"gymnasium\.spaces(?:\.\w+)?", _CLASS),
    (r"gym\.spaces(?:\.\w+)?", _CLASS),
    (_NP_CORE, r"(?:_reconstruct|_frombuffer|scalar|dtype|ndarray)"),
    (r"numpy", r"(?:dtype|ndarray|float16|float32|float64|int8|int16|int32|int64|uint8|bool_)"),
    (r"numpy\.dtypes", r"\w+DType"),
    (r"numpy\.random\._pickle", r"__(?:bit_generator|generator|randomstate)_ctor"),
    (r"numpy\.random\._(?:pcg64|mt19937|philox|sfc64)", _CLASS),
    (r"numpy\.random\.bit_generator", r"(?:SeedSequence|__pyx_unpickle_SeedSequence)"),
    (r"numpy\.random(?:\.mtrand)?", r"(?:RandomState|Generator)"),
    (r"collections", r"(?:deque|OrderedDict|defaultdict)"),
    (r"builtins", r"(?:set|frozenset|slice|range|complex|bytearray|float|int|bool|str|bytes|list|tuple|dict|object)"),
    (r"copyreg", r"_reconstructor"),
    (re.escape(_CLOUDPICKLE_MODULE), "|".join(sorted(_CP_NAMES))),
]

_ALLOWED_RE = [(re.compile(m), re.compile(n)) for m, n in _ALLOWED_GLOBALS]


def _allowed(module: str, name: str) -> bool:
    return any(m.fullmatch(module) and n.fullmatch(name) for m, n in _ALLOWED_RE)


class _Tag:
    """What the scan knows of one value on the simulated pickle stack."""

    __slots__ = ("kind", "value")

    def __init__(self, kind: str, value: Any = None) -> None:
        self.kind, self.value = kind, value  # kind: str, global, tuple, btype, func, obj, mark

_MARK = _Tag("mark")

_OBJ = _Tag("obj")

#: cloudpickle's helpers for functions stored by value: building a function (or a cell) runs none of its code
_CLOUDPICKLE = _CLOUDPICKLE_MODULE

#: ``types`` names ``_builtin_type`` may fetch: data, or (the function types) functions that must never be called
_BTYPES_DATA = {"CodeType", "CellType", "ModuleType", "MappingProxyType", "SimpleNamespace"}

_BTYPES_FUNC = {"FunctionType", "LambdaType", "MethodType"}

#: modules a by-value function's globals may import (``subimport``): data and maths libraries
_SUBIMPORT_OK = re.compile(r"(?:numpy|math|torch|stable_baselines3|sb3_contrib|gymnasium|collections)(?:\.\w+)*")

_STRING_OPS = {"SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE", "SHORT_BINSTRING", "BINSTRING", "STRING"}

_GET_OPS = {"BINGET", "LONG_BINGET", "GET"}

_PUT_OPS = {"BINPUT", "LONG_BINPUT", "PUT"}

_TUPLE_OPS = {"EMPTY_TUPLE": 0, "TUPLE1": 1, "TUPLE2": 2, "TUPLE3": 3}


class _PickleStack(list):
    """A pickle machine's stack as both readers here walk it (:func:`scan_pickle`, :func:`pickle_data`)."""

    def pop_n(self, n: int = 1) -> list[Any]:
        """The top ``n`` items, removed (``ValueError`` when there are fewer)."""
        if n > len(self):
            raise ValueError("stack underflow")
        out = self[len(self) - n:]
        del self[len(self) - n:]
        return out

    def pop_mark(self) -> list[Any]:
        """The items above the topmost MARK, removed with it (``ValueError`` without one)."""
        for i in range(len(self) - 1, -1, -1):
            if self[i] is _MARK:
                out = self[i + 1:]
                del self[i:]
                return out
        raise ValueError("no MARK on the stack")

    def generic_effect(self, op: Any, make: Callable[[], Any]) -> None:
        """``op``'s stack effect from pickletools' description of it, pushing ``make()`` for each result."""
        before = op.stack_before
        if pickletools.markobject in before:
            below = before.index(pickletools.markobject)
            self.pop_mark()
            self.pop_n(below)
        else:
            self.pop_n(len(before))
        self.extend(make() for _ in op.stack_after)


def _call(fn: _Tag, args: _Tag) -> _Tag:
    """The value a call (REDUCE/NEWOBJ/OBJ) makes, or ``ValueError`` when it would run code."""
    items = args.value if args.kind == "tuple" else None
    first = items[0] if items else None
    if fn.kind == "global":
        module, name = fn.value
        if module == _CLOUDPICKLE:
            if name == "_make_function":
                return _Tag("func")
            if name == "_builtin_type":
                return _Tag("btype", first.value if first is not None and first.kind == "str" else None)
            if name == "subimport":
                mod = first.value if first is not None and first.kind == "str" else None
                if mod is None or not _SUBIMPORT_OK.fullmatch(mod):
                    raise ValueError(f"imports the module {mod!r} (cloudpickle.subimport)")
        return _OBJ
    if fn.kind == "btype":
        if fn.value in _BTYPES_DATA:
            return _OBJ
        if fn.value in _BTYPES_FUNC:
            return _Tag("func")
        raise ValueError(f"builds types.{fn.value} (cloudpickle._builtin_type)")
    if fn.kind == "func":
        raise ValueError("calls a function stored by value in the file while loading (code runs)")
    raise ValueError("calls an object that is not a known class or function")


def scan_pickle(payload: bytes) -> list[tuple[str, str]]:
    """The ``(module, name)`` globals a pickle would import, read from its opcodes without executing it.

    The pickle machine's stack is simulated (:mod:`pickletools` lists the opcodes; nothing is
    unpickled) to know what every call (``REDUCE``, ``NEWOBJ``, ``OBJ``, ``INST``) would call. Raises
    ``ValueError`` for a stream that is not a readable pickle, an import whose name is computed instead
    of pushed as a plain string, an import outside the allow-list, a call of anything but an imported
    class or function (in particular of a function stored by value: a lambda or closure may be *built*,
    as cloudpickle stores learning-rate schedules, but calling it while loading runs its code), a
    ``cloudpickle.subimport`` of a module other than numpy/math/torch/SB3/gymnasium, and persistent ids
    or extension codes.
    """
    found: list[tuple[str, str]] = []
    stack = _PickleStack()
    memo: dict[Any, _Tag] = {}
    pop, pop_mark = stack.pop_n, stack.pop_mark

    def imported(module: str, name: str) -> _Tag:
        if not _allowed(module, name):
            raise ValueError(f"imports {module}.{name}")
        found.append((module, name))
        return _Tag("global", (module, name))

    try:
        for op, arg, _pos in pickletools.genops(payload):
            name = op.name
            if name in _STRING_OPS:
                stack.append(_Tag("str", arg if isinstance(arg, str) else
                                  arg.decode("latin-1") if isinstance(arg, bytes) else str(arg)))
            elif name == "MARK":
                stack.append(_MARK)
            elif name == "MEMOIZE":
                memo[len(memo)] = stack[-1] if stack else _OBJ
            elif name in _PUT_OPS:
                memo[arg] = stack[-1] if stack else _OBJ
            elif name in _GET_OPS:
                if arg not in memo:
                    raise ValueError(f"memo {arg} read before it is written")
                stack.append(memo[arg])
            elif name == "DUP":
                stack.append(stack[-1] if stack else _OBJ)
            elif name == "STACK_GLOBAL":
                mod, attr = pop(2)
                if mod.kind != "str" or attr.kind != "str":
                    raise ValueError("an import (STACK_GLOBAL) whose module or name is computed, not a plain string")
                stack.append(imported(mod.value, attr.value))
            elif name == "GLOBAL":
                module, _, attr = str(arg).partition(" ")
                stack.append(imported(module, attr))
            elif name == "INST":
                module, _, attr = str(arg).partition(" ")
                args = pop_mark()
                stack.append(_call(imported(module, attr), _Tag("tuple", args)))
            elif name == "OBJ":
                items = pop_mark()
                if not items:
                    raise ValueError("OBJ without a class")
                stack.append(_call(items[0], _Tag("tuple", items[1:])))
            elif name == "REDUCE":
                fn, args = pop(2)
                stack.append(_call(fn, args))
            elif name in ("NEWOBJ", "NEWOBJ_EX"):
                parts = pop(2 if name == "NEWOBJ" else 3)
                cls = parts[0]
                if cls.kind != "global":
                    raise ValueError("creates an instance of a class that is not imported by name")
                stack.append(_OBJ)
            elif name in _TUPLE_OPS:
                stack.append(_Tag("tuple", pop(_TUPLE_OPS[name]) if _TUPLE_OPS[name] else []))
            elif name == "TUPLE":
                stack.append(_Tag("tuple", pop_mark()))
            elif name in ("PERSID", "BINPERSID", "EXT1", "EXT2", "EXT4"):
                raise ValueError(f"uses {name} (objects from outside the pickle)")
            elif name in ("PROTO", "FRAME", "STOP"):
                pass
            else:  # generic stack effect from pickletools' description of the opcode
                stack.generic_effect(op, lambda: _OBJ)
    except ValueError:
        raise
    except Exception as exc:  # noqa: BLE001 - pickletools raises various errors on garbage
        raise ValueError(f"not a readable pickle ({type(exc).__name__}: {exc})") from None
    return found


# ---------------------------------------------------------------------------------------------- pickle data
class PickleGlobal(tuple):
    """``(module, name)`` of an import in a pickle read by :func:`pickle_data` (nothing is imported)."""


class PickleOpaque:
    """A value :func:`pickle_data` does not build: an object a call, a class or a buffer would make."""

    def __repr__(self) -> str:
        return "<opaque>"


class PicklePersistent(tuple):
    """A persistent id (``BINPERSID``) in a pickle read by :func:`pickle_data`: what it refers to, as data."""

_INT_OPS = {"INT", "BININT", "BININT1", "BININT2", "LONG", "LONG1", "LONG4", "FLOAT", "BINFLOAT"}
_CONST_OPS = {"NONE": None, "NEWTRUE": True, "NEWFALSE": False}


def pickle_data(payload: bytes) -> tuple[Any, list[tuple[PickleGlobal, Any]]]:
    """The plain data in a pickle, read from its opcodes without unpickling: ``(value, calls)``.

    Strings, numbers, booleans, ``None``, lists, tuples and dicts are built as they would be; an import is a
    :class:`PickleGlobal`, a persistent id a :class:`PicklePersistent`, anything a call or a class would
    make a :class:`PickleOpaque` (an empty ``collections.OrderedDict()`` is a dict). ``calls`` lists every
    call (``REDUCE``) of an import with its arguments. Nothing is imported, no code runs; ``ValueError``
    for a stream that is not a readable pickle.
    """
    stack = _PickleStack()
    memo: dict[Any, Any] = {}
    calls: list[tuple[PickleGlobal, Any]] = []
    pop, pop_mark = stack.pop_n, stack.pop_mark

    try:
        for op, arg, _pos in pickletools.genops(payload):
            name = op.name
            if name in _STRING_OPS:
                stack.append(arg if isinstance(arg, str) else arg.decode("latin-1") if isinstance(arg, bytes)
                             else str(arg))
            elif name in _INT_OPS:
                stack.append(arg)
            elif name in _CONST_OPS:
                stack.append(_CONST_OPS[name])
            elif name == "MARK":
                stack.append(_MARK)
            elif name in ("PROTO", "FRAME", "STOP"):
                pass
            elif name == "MEMOIZE":
                memo[len(memo)] = stack[-1]
            elif name in _PUT_OPS:
                memo[arg] = stack[-1]
            elif name in _GET_OPS:
                if arg not in memo:
                    raise ValueError(f"memo {arg} read before it is written")
                stack.append(memo[arg])
            elif name in ("EMPTY_LIST", "EMPTY_DICT"):
                stack.append([] if name == "EMPTY_LIST" else {})
            elif name in _TUPLE_OPS:
                stack.append(tuple(pop(_TUPLE_OPS[name])) if _TUPLE_OPS[name] else ())
            elif name in ("TUPLE", "LIST"):
                items = pop_mark()
                stack.append(tuple(items) if name == "TUPLE" else items)
            elif name == "DICT":
                items = pop_mark()
                stack.append(dict(zip(items[::2], items[1::2])))
            elif name in ("APPEND", "APPENDS"):
                items = pop() if name == "APPEND" else pop_mark()
                if stack and isinstance(stack[-1], list):
                    stack[-1].extend(items)
            elif name in ("SETITEM", "SETITEMS"):
                items = pop(2) if name == "SETITEM" else pop_mark()
                if stack and isinstance(stack[-1], dict):
                    for k, v in zip(items[::2], items[1::2]):
                        try:
                            stack[-1][k] = v
                        except TypeError:  # an unhashable key: not plain data
                            stack[-1][repr(k)] = PickleOpaque()
            elif name == "GLOBAL":
                module, _, attr = str(arg).partition(" ")
                stack.append(PickleGlobal((module, attr)))
            elif name == "STACK_GLOBAL":
                mod, attr = pop(2)
                stack.append(PickleGlobal((str(mod), str(attr))))
            elif name == "REDUCE":
                fn, args = pop(2)
                if isinstance(fn, PickleGlobal):
                    calls.append((fn, args))
                empty_dict = fn == ("collections", "OrderedDict") and args == ()
                stack.append({} if empty_dict else PickleOpaque())
            elif name == "BINPERSID":
                pid = pop()[0]
                stack.append(PicklePersistent(pid if isinstance(pid, tuple) else (pid,)))
            elif name == "PERSID":
                stack.append(PicklePersistent((arg,)))
            elif name == "BUILD":
                pop()
            elif name == "POP":
                pop()
            elif name == "POP_MARK":
                pop_mark()
            elif name == "DUP":
                stack.append(stack[-1])
            else:  # objects (NEWOBJ, OBJ, INST, sets, buffers, ...): the generic stack effect, an opaque value
                stack.generic_effect(op, PickleOpaque)
    except ValueError:
        raise
    except Exception as exc:  # noqa: BLE001 - pickletools raises various errors on garbage
        raise ValueError(f"not a readable pickle ({type(exc).__name__}: {exc})") from None
    if len(stack) != 1:
        raise ValueError(f"not a readable pickle ({len(stack)} values left on the stack)")
    return stack[0], calls

#: bytes per element of the storage classes a torch state dict's pickle names
_STORAGE_BYTES = {"DoubleStorage": 8, "FloatStorage": 4, "HalfStorage": 2, "BFloat16Storage": 2, "LongStorage": 8,
                  "IntStorage": 4, "ShortStorage": 2, "CharStorage": 1, "ByteStorage": 1, "BoolStorage": 1,
                  "ComplexDoubleStorage": 16, "ComplexFloatStorage": 8, "UntypedStorage": 1}
#: how a plain tensor of a state dict is rebuilt (a Parameter wraps one)
_TENSOR_CALLS = {("torch._utils", "_rebuild_tensor_v2"), ("torch._utils", "_rebuild_parameter")}


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def check_tensor_zip(pth: bytes, path: Path, limit: int | None = None) -> None:
    """``policy.pth`` checked before torch reads it: a zip (torch's format) whose members and declared tensors fit.

    ``policy.pth`` is itself a zip: its members (``data.pkl``, one ``data/<key>`` per storage) may be
    deflated, so its size says nothing about what inflating it takes. Checked from the central directory and
    the pickle's opcodes (:func:`pickle_data`; nothing inflated but ``data.pkl``, nothing unpickled): the
    members' inflated sizes add up to at most ``limit`` (default :data:`MAX_TENSOR_BYTES`), no name twice;
    every storage the pickle declares is a known dtype, its member exists and holds exactly the declared
    bytes; every tensor lies inside its storage (no shape larger than the data, e.g. a zero stride); the
    declared tensors add up to at most ``limit``. Raises :class:`UnsafeAgentError` for a file that is not
    a plain tensor state dict, :class:`Sb3AgentError` for one too large to load.
    """
    limit = MAX_TENSOR_BYTES if limit is None else limit
    where = f"{path}: policy.pth"
    try:
        zf = zipfile.ZipFile(io.BytesIO(pth))
    except (zipfile.BadZipFile, ValueError) as exc:
        raise UnsafeAgentError(f"{where}: not a state dict in torch's zip format ({exc}); refused. "
                               f"{TRUST_HINT}") from None
    with zf:
        infos = zf.infolist()
        names = [i.filename for i in infos]
        if len(set(names)) != len(names):
            raise UnsafeAgentError(f"{where}: a member name appears twice in its zip; refused. {TRUST_HINT}")
        inflated = sum(i.file_size for i in infos)
        if inflated > limit:
            raise Sb3AgentError(f"{where}: its members are {inflated:,} bytes inflated ({len(pth):,} in the file), "
                                f"more than the limit of {limit:,}; refused before inflating them")
        pkl = [n for n in names if n == "data.pkl" or n.endswith("/data.pkl")]
        if len(pkl) != 1:
            raise UnsafeAgentError(f"{where}: {'no' if not pkl else 'more than one'} data.pkl in its zip; refused")
        prefix = pkl[0][:-len("data.pkl")]
        blob = read_member(zf, pkl[0], path, MAX_TENSOR_PICKLE_BYTES)
    try:
        calls = pickle_data(blob)[1]
    except ValueError as exc:
        raise UnsafeAgentError(f"{where}: {pkl[0]}: {exc}; refused") from None
    sizes = {i.filename: i.file_size for i in infos}
    storages: dict[str, int] = {}
    declared = 0
    for fn, args in calls:
        if fn[0] == "torch._utils" and tuple(fn) not in _TENSOR_CALLS:
            raise UnsafeAgentError(f"{where}: rebuilds a tensor with {fn[0]}.{fn[1]}, not as a plain tensor; "
                                   f"refused. {TRUST_HINT}")
        if tuple(fn) != ("torch._utils", "_rebuild_tensor_v2"):
            continue
        if not (isinstance(args, tuple) and len(args) >= 4 and isinstance(args[0], PicklePersistent)):
            raise UnsafeAgentError(f"{where}: a tensor without its storage; refused")
        pid, offset, shape = args[0], args[1], args[2]
        if not (len(pid) == 5 and pid[0] == "storage" and isinstance(pid[1], PickleGlobal) and
                pid[1][0] == "torch" and pid[1][1] in _STORAGE_BYTES and isinstance(pid[2], str) and
                _is_int(pid[4]) and pid[4] >= 0):
            raise UnsafeAgentError(f"{where}: a storage declared as {tuple(pid)!r:.200}, not a plain tensor "
                                   f"storage; refused")
        key, elem, numel = pid[2], _STORAGE_BYTES[pid[1][1]], pid[4]
        if key not in storages:
            member = f"{prefix}data/{key}"
            if member not in sizes:
                raise UnsafeAgentError(f"{where}: storage {key!r} has no member {member} in its zip; refused")
            if sizes[member] != numel * elem:
                raise UnsafeAgentError(f"{where}: storage {key!r} is declared as {numel:,} x {elem} bytes, its "
                                       f"member holds {sizes[member]:,}; refused")
            storages[key] = numel
        if not (_is_int(offset) and isinstance(shape, tuple) and all(_is_int(d) and d >= 0 for d in shape)):
            raise UnsafeAgentError(f"{where}: a tensor with a malformed offset or shape; refused")
        n = math.prod(shape)
        if n and (offset < 0 or offset + n > numel):
            raise UnsafeAgentError(f"{where}: a tensor of shape {shape} ({n:,} elements from {offset:,}) is larger "
                                   f"than its storage of {numel:,}; refused")
        declared += n * elem
        if declared > limit:
            raise Sb3AgentError(f"{where}: its tensors are more than the limit of {limit:,} bytes; refused")


# ---------------------------------------------------------------------------------------------- the archive
@dataclass
class Sb3Archive:
    """What :func:`read_sb3_zip` read from an SB3 zip (nothing unpickled)."""

    path: Path
    data: dict[str, Any]
    state_dict: dict[str, Any]
    policy_class: str
    policy_kwargs: dict[str, Any]
    sb3_version: str
    sha256: str
    imports: dict[str, list[tuple[str, str]]] = field(default_factory=dict)


def read_member(zf: zipfile.ZipFile, name: str, path: Path, limit: int = MAX_MEMBER_BYTES) -> bytes:
    try:
        info = zf.getinfo(name)
    except KeyError:
        raise Sb3AgentError(f"{path}: not a stable-baselines3 zip: no '{name}' inside "
                            f"(members: {', '.join(zf.namelist()[:10]) or 'none'})") from None
    if info.file_size > limit:
        raise Sb3AgentError(f"{path}: {name} is {info.file_size:,} bytes inflated, more than {limit:,}")
    try:
        with zf.open(info) as f:
            blob = f.read(limit + 1)
    except (zipfile.BadZipFile, OSError, EOFError, RuntimeError, NotImplementedError) as exc:
        raise Sb3AgentError(f"{path}: {name} cannot be read: {exc}") from None
    if len(blob) > limit:
        raise Sb3AgentError(f"{path}: {name} is more than {limit:,} bytes inflated")
    return blob


def readable_value(value: Any) -> Any:
    """A ``data`` field without its pickle: the readable parts SB3 writes next to ``:serialized:``."""
    if isinstance(value, dict) and ":serialized:" in value:
        return {k: v for k, v in value.items() if k != ":serialized:"}
    return value


def read_sb3_zip(path: str | Path) -> Sb3Archive:
    """Read an SB3 zip's JSON ``data`` and ``policy.pth`` (tensors only); scan every pickle, unpickle none.

    Raises :class:`UnsafeAgentError` for pickled code or non-tensor weights, :class:`Sb3AgentError` for a
    file that is not a readable SB3 zip.
    """
    import torch

    p = Path(path)
    try:
        raw = p.read_bytes() if p.stat().st_size <= MAX_MEMBER_BYTES else None
    except OSError as exc:
        raise Sb3AgentError(f"{p}: cannot read: {exc.strerror or exc}") from None
    if raw is None:
        raise Sb3AgentError(f"{p}: larger than {MAX_MEMBER_BYTES:,} bytes")
    sha = hashlib.sha256(raw).hexdigest()
    try:
        zf = zipfile.ZipFile(io.BytesIO(raw))
    except zipfile.BadZipFile as exc:
        raise Sb3AgentError(f"{p}: not a zip file ({exc})") from None
    with zf:
        text = read_member(zf, "data", p, 64 * 1024 * 1024)
        try:
            data = json.loads(text.decode("utf-8"))
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:
            raise Sb3AgentError(f"{p}: data: not JSON ({exc})") from None
        if not isinstance(data, dict):
            raise Sb3AgentError(f"{p}: data: expected a JSON object, got {type(data).__name__}")
        imports: dict[str, list[tuple[str, str]]] = {}
        payloads: dict[str, bytes] = {}
        for key, value in data.items():
            if not (isinstance(value, dict) and ":serialized:" in value):
                continue
            blob = value[":serialized:"]
            if not isinstance(blob, str):
                raise Sb3AgentError(f"{p}: data.{key}: ':serialized:' is not a base64 string")
            try:
                payload = base64.b64decode(blob.encode("ascii"), validate=True)
            except (binascii.Error, UnicodeEncodeError, ValueError):
                raise Sb3AgentError(f"{p}: data.{key}: ':serialized:' is not valid base64") from None
            try:
                globals_ = scan_pickle(payload)
            except ValueError as exc:
                raise UnsafeAgentError(f"{p}: data.{key}: the pickled part {exc} when SB3's load unpickles it "
                                       f"(code, not data); refused without running anything. {TRUST_HINT}") from None
            imports[key] = globals_
            payloads[key] = payload
        pth = read_member(zf, "policy.pth", p)
        check_tensor_zip(pth, p)
        try:
            state = torch.load(io.BytesIO(pth), map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - UnpicklingError, RuntimeError, EOFError ...: all mean "refused"
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise UnsafeAgentError(f"{p}: policy.pth: not a plain tensor state dict (torch.load with "
                                   f"weights_only=True refused it: {first[:300]}); refused. {TRUST_HINT}") from None
        if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                                  for k, v in state.items()):
            raise UnsafeAgentError(f"{p}: policy.pth: expected a dict of name -> tensor, got "
                                   f"{type(state).__name__}; refused")
        version = ""
        if "_stable_baselines3_version" in zf.namelist():
            version = read_member(zf, "_stable_baselines3_version", p, 1024).decode("utf-8", "replace").strip()

    pc = data.get("policy_class")
    policy_class = ""
    pc_globals = imports.get("policy_class", [])
    if pc_globals:
        policy_class = pc_globals[0][1]
    elif isinstance(pc, dict):  # readable parts only: "<function ActorCriticPolicy.__init__ at 0x...>"
        m = re.match(r"<function (\w+)\.__init__", str(pc.get("__init__", "")))
        policy_class = m.group(1) if m else ""
    if not policy_class:
        raise Sb3AgentError(f"{p}: data.policy_class: cannot tell the policy class")
    kwargs = readable_value(data.get("policy_kwargs") or {})
    if not isinstance(kwargs, dict):
        raise Sb3AgentError(f"{p}: data.policy_kwargs: expected an object, got {type(kwargs).__name__}")
    kwargs = {k: v for k, v in kwargs.items() if k != ":type:"}
    if "policy_kwargs" in payloads:
        kwargs = merge_pickled_kwargs(kwargs, payloads["policy_kwargs"], p)
    return Sb3Archive(p, data, state, policy_class, kwargs, version, sha, imports)

_UNKNOWN = PickleOpaque()


def _as_readable(v: Any) -> Any:
    """A value read by :func:`pickle_data` as SB3 writes it readably (a class as ``"<class 'm.Name'>"``)."""
    if isinstance(v, PickleGlobal):
        return f"<class '{v[0]}.{v[1]}'>"
    if isinstance(v, (PickleOpaque, PicklePersistent)):
        return _UNKNOWN
    if isinstance(v, (list, tuple)):
        items = [_as_readable(x) for x in v]
        return _UNKNOWN if any(x is _UNKNOWN for x in items) else items
    if isinstance(v, dict):
        out = {k: _as_readable(x) for k, x in v.items()}
        return _UNKNOWN if any(x is _UNKNOWN for x in out.values()) or not all(isinstance(k, str) for k in out) \
            else out
    return v


def merge_pickled_kwargs(readable: dict[str, Any], payload: bytes, path: Path) -> dict[str, Any]:
    """``policy_kwargs`` as SB3's load would see them: the pickled values (read as data, nothing unpickled).

    SB3 loads the pickled part and ignores the readable copies written beside it, so a readable value that
    disagrees with the pickled one is refused (the file was edited), and a pickled one the readable part
    lacks is added; values that are not plain data (objects) keep their readable form.
    """
    try:
        pickled = pickle_data(payload)[0]
    except ValueError:
        return readable
    if not isinstance(pickled, dict):
        return readable
    out = dict(readable)
    for k, v in pickled.items():
        value = _as_readable(v)
        if not isinstance(k, str) or value is _UNKNOWN:
            continue
        if isinstance(v, PickleGlobal) and str(out.get(k, "")).startswith("<function "):
            continue  # a function: its readable form is "<function name at 0x...>", no class to compare
        if k in out and out[k] != value:
            raise Sb3AgentError(f"{path}: data.policy_kwargs.{k}: the readable value {out[k]!r:.120} is not the "
                                f"pickled one SB3 loads ({value!r:.120}): the file was edited; refused")
        out[k] = value
    return out


def infer_algo(archive: Sb3Archive) -> str:
    """The algorithm that saved the zip, from its hyper-parameters (SB3 does not store the algorithm's name)."""
    d = archive.data
    pc = archive.policy_class
    if pc == "SACPolicy":
        return "sac"
    if pc == "TD3Policy":
        # DDPG is TD3 with policy_delay=1, no target smoothing noise clip and one critic (SB3's DDPG defaults)
        if d.get("policy_delay") == 1 and d.get("target_noise_clip") == 0.0 and \
                archive.policy_kwargs.get("n_critics") == 1:
            return "ddpg"
        return "td3"
    if pc in ("DQNPolicy", "TQCPolicy"):
        return pc[:3].lower()
    if pc.startswith("Recurrent"):
        raise UnsupportedAgentError(f"{archive.path}: {pc} is {RECURRENT_REFUSAL}")
    if pc.endswith(("ActorCriticPolicy", "ActorCriticCnnPolicy")):
        return "ppo" if "clip_range" in d or "n_epochs" in d else "a2c"
    raise UnsupportedAgentError(f"{archive.path}: policy class {pc!r} is not one the safe loader knows "
                                f"({', '.join(sorted(set(ALGOS.values())))}). {TRUST_HINT}")


def infer_algo_from_json(p: Path) -> str:
    try:
        with zipfile.ZipFile(p) as zf:
            data = json.loads(read_member(zf, "data", p, 64 * 1024 * 1024))
    except (zipfile.BadZipFile, ValueError, OSError) as exc:
        raise Sb3AgentError(f"{p}: cannot tell the algorithm ({exc}); give it (algo=..., CLI --algo)") from None
    pc = readable_value(data.get("policy_class", {}))
    module = str(pc.get("__module__", "")) if isinstance(pc, dict) else ""
    if ".sac." in module:
        return "sac"
    if ".td3." in module:
        return "ddpg" if data.get("policy_delay") == 1 and data.get("target_noise_clip") == 0.0 else "td3"
    if ".dqn." in module or ".tqc." in module:
        return "dqn" if ".dqn." in module else "tqc"
    if ".recurrent." in module:
        raise UnsupportedAgentError(f"{p}: {RECURRENT_REFUSAL}")
    if module.startswith("stable_baselines3.common"):
        return "ppo" if "clip_range" in data else "a2c"
    raise Sb3AgentError(f"{p}: cannot tell the algorithm from policy module {module!r}; give it (algo=..., "
                        f"CLI --algo)")
