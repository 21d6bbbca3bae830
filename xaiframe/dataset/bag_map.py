"""MAP.yaml: how the states of ``explain-dataset BAG --map MAP.yaml`` are made from a robot log's topics.

Format (version 1; every key but ``time_base`` and ``features`` optional)::

    version: 1
    time_base: /odom          # one state per message of this topic; state_time_ns = its record time
    max_skew_s: 0.1           # any other topic: its latest message at or before the state, at most this old
    topics:                   # per-topic overrides of max_skew_s
      /clearance: {max_skew_s: 0.5}
    features:                 # one per feature of the environment, named as it names them
      x~: {topic: /berth, field: pose.position.x}
      psi~: {topic: /berth, field: pose.orientation, convert: yaw, scale: -1, wrap: true}
      theta_dot: /joint_states velocity[name=hinge]      # shorthand: "TOPIC FIELD"
    action:                   # optional: what the robot did, compared with the agent's replayed action
      topic: /thrusters
      align: next             # next: its first message at or after the state (default); latest: as features
      max_skew_s: 0.5         # default: the map's max_skew_s
      tolerance: 0.05         # "reproduces" = within this fraction of each output's range (default 0.05)
      outputs:                # named as the environment names its actions, in its units
        f1: {field: force[0], scale: 0.001}
    types:                    # custom message definitions (.msg text), by full type name
      harbour_msgs/msg/Clearance: |
        uint8 contact
        float32 distance
    msg_paths: [msg]          # .msg files or folders (searched for pkg/msg/Name.msg), relative to the map

A value is ``convert(field) * scale + offset``, then wrapped to [-pi, pi)
with ``wrap: true``. ``convert``: ``yaw``, ``roll`` or ``pitch`` of a
quaternion (``field`` may name the quaternion or a pose, transform or
odometry holding one), ``cos`` or ``sin`` of a number, ``norm`` of a vector
(``x``, ``y``, ``z``). Field paths: :func:`xaiframe.dataset.bag_fields.parse_path`.
"""
from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from xaiframe.dataset.bag_fields import FieldError, Segment, parse_path
from xaiframe.dataset.states import StatesError

__all__ = ["CONVERTERS", "ActionSpec", "BagMap", "BagMapError", "FeatureSpec", "custom_types"]

CONVERTERS = ("yaw", "roll", "pitch", "cos", "sin", "norm")
MAP_VERSION = 1
_TYPE_NAME = re.compile(r"^[A-Za-z_][\w]*/(msg/)?[A-Za-z_]\w*$")


class BagMapError(StatesError):
    """A map that cannot be used: one line naming the file and the key."""


@dataclass(frozen=True)
class FeatureSpec:
    """One number of a state (or of the logged action): where it is read and how it is converted."""

    name: str
    topic: str
    field: str
    path: tuple[Segment, ...]
    convert: str | None = None
    scale: float = 1.0
    offset: float = 0.0
    wrap: bool = False

    def as_json(self) -> dict[str, Any]:
        return {"name": self.name, "topic": self.topic, "field": self.field, "convert": self.convert,
                "scale": self.scale, "offset": self.offset, "wrap": self.wrap}


@dataclass(frozen=True)
class ActionSpec:
    """The topic of the action the robot took, how it is aligned, and its outputs."""

    topic: str
    outputs: tuple[FeatureSpec, ...]
    align: str = "next"
    max_skew_s: float = 0.1
    tolerance: float = 0.05

    def as_json(self) -> dict[str, Any]:
        return {"topic": self.topic, "align": self.align, "max_skew_s": self.max_skew_s,
                "tolerance": self.tolerance, "outputs": [o.as_json() for o in self.outputs]}


@dataclass(frozen=True)
class BagMap:
    """A parsed, checked MAP.yaml (:meth:`load`); ``where`` names it in messages."""

    time_base: str
    features: tuple[FeatureSpec, ...]
    max_skew_s: float = 0.1
    topic_skew_s: Mapping[str, float] = field(default_factory=dict)
    action: ActionSpec | None = None
    types: Mapping[str, str] = field(default_factory=dict)
    where: str = "map"

    @classmethod
    def load(cls, path: str | Path) -> BagMap:
        """Read and check ``path`` (custom types from its ``types`` and ``msg_paths``)."""
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise BagMapError(f"{p}: cannot be read: {exc.strerror or exc}") from None
        return cls.from_text(text, where=str(p), base=p.parent)

    @classmethod
    def from_text(cls, text: str, where: str = "map", base: str | Path | None = None) -> BagMap:
        """Parse YAML text; ``base`` is the folder ``msg_paths`` are relative to."""
        data = _yaml(text, where)
        return cls.from_dict(data, where=where, base=Path(base) if base is not None else Path.cwd())

    @classmethod
    def from_dict(cls, data: Any, where: str = "map", base: Path | None = None) -> BagMap:
        """Check a map's parsed content."""
        if not isinstance(data, dict):
            raise BagMapError(f"{where}: a map is a YAML mapping with time_base and features, got "
                              f"{type(data).__name__}")
        known = {"version", "time_base", "max_skew_s", "topics", "features", "action", "types", "msg_paths"}
        _no_extra(data, known, where, "")
        version = data.get("version", MAP_VERSION)
        if version != MAP_VERSION:
            raise BagMapError(f"{where}: version {version!r}; this xaiframe reads map version {MAP_VERSION}")
        time_base = _topic(data.get("time_base"), where, "time_base")
        skew = _seconds(data.get("max_skew_s", 0.1), where, "max_skew_s")
        topics = data.get("topics") or {}
        if not isinstance(topics, dict):
            raise BagMapError(f"{where}: topics: expected a mapping of topic -> {{max_skew_s: S}}")
        topic_skew = {}
        for t, v in topics.items():
            _topic(t, where, "topics")
            if not isinstance(v, dict):
                raise BagMapError(f"{where}: topics.{t}: expected {{max_skew_s: S}}")
            _no_extra(v, {"max_skew_s"}, where, f"topics.{t}")
            if "max_skew_s" in v:
                topic_skew[t] = _seconds(v["max_skew_s"], where, f"topics.{t}.max_skew_s")
        feats = data.get("features")
        if not isinstance(feats, dict) or not feats:
            raise BagMapError(f"{where}: features: expected a mapping of feature name -> {{topic, field}}, one "
                              f"per feature of the environment")
        features = tuple(_feature(str(k), v, where, "features", None) for k, v in feats.items())
        action = _action(data["action"], where, skew) if data.get("action") is not None else None
        types = custom_types(data.get("types"), data.get("msg_paths"), where, base or Path.cwd())
        return cls(time_base, features, skew, topic_skew, action, types, where)

    @property
    def feature_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.features)

    def skew_ns(self, topic: str) -> int:
        """The largest age (ns) of a topic's message that still counts for a state."""
        return int(round(self.topic_skew_s.get(topic, self.max_skew_s) * 1e9))

    def topics(self) -> list[str]:
        """Every topic the map reads: the time base first, then in order of first use."""
        out = [self.time_base]
        for f in self.features:
            if f.topic not in out:
                out.append(f.topic)
        if self.action is not None and self.action.topic not in out:
            out.append(self.action.topic)
        return out

    def check_names(self, feature_names: Sequence[str], output_names: Sequence[str] | None = None) -> None:
        """The map names exactly the environment's features, and only its actions (:class:`BagMapError`)."""
        have, want = list(self.feature_names), list(feature_names)
        missing = [f for f in want if f not in have]
        extra = [f for f in have if f not in want]
        if missing or extra:
            parts = ([f"misses {', '.join(map(repr, missing))}"] if missing else []) + (
                [f"names {', '.join(map(repr, extra))}, which the environment has not"] if extra else [])
            raise BagMapError(f"{self.where}: features: {'; '.join(parts)} (the environment's features: "
                              f"{', '.join(want)})")
        if self.action is not None and output_names is not None:
            bad = [o.name for o in self.action.outputs if o.name not in output_names]
            if bad:
                raise BagMapError(f"{self.where}: action.outputs: {', '.join(map(repr, bad))} is not an action of "
                                  f"the environment ({', '.join(output_names)})")

    def as_json(self) -> dict[str, Any]:
        """Everything that decides the states (the run's input identity holds it)."""
        return {"version": MAP_VERSION, "time_base": self.time_base, "max_skew_s": self.max_skew_s,
                "topics": {t: {"max_skew_s": s} for t, s in sorted(self.topic_skew_s.items())},
                "features": [f.as_json() for f in self.features],
                "action": self.action.as_json() if self.action is not None else None,
                "types": dict(sorted(self.types.items()))}


def _yaml(text: str, where: str) -> Any:
    try:
        import yaml  # PyYAML (optional dependency of the bag reader)
    except ImportError:
        raise BagMapError("reading MAP.yaml needs PyYAML: pip install pyyaml") from None

    class Loader(yaml.SafeLoader):
        """SafeLoader refusing a key given twice (YAML would keep the last silently)."""

    def mapping(loader: Any, node: Any, deep: bool = False) -> dict[Any, Any]:
        seen: dict[Any, Any] = {}
        for k_node, v_node in node.value:
            k = loader.construct_object(k_node, deep=deep)
            if k in seen:
                raise BagMapError(f"{where}: line {k_node.start_mark.line + 1}: key {k!r} appears twice")
            seen[k] = loader.construct_object(v_node, deep=deep)
        return seen

    Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, mapping)
    try:
        return yaml.load(text, Loader=Loader)  # a SafeLoader subclass: no Python objects
    except yaml.YAMLError as exc:
        raise BagMapError(f"{where}: not YAML: {' '.join(str(exc).split())[:200]}") from None


def _no_extra(d: Mapping[str, Any], known: set[str], where: str, at: str) -> None:
    extra = [k for k in d if k not in known]
    if extra:
        raise BagMapError(f"{where}: {at + ': ' if at else ''}unknown key {extra[0]!r} (known: "
                          f"{', '.join(sorted(known))})")


def _topic(v: Any, where: str, at: str) -> str:
    if not isinstance(v, str) or not v.startswith("/") or any(c.isspace() for c in v):
        raise BagMapError(f"{where}: {at}: expected a topic name like /odom, got {v!r}")
    return v


def _number(v: Any, where: str, at: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise BagMapError(f"{where}: {at}: expected a finite number, got {v!r}")
    return float(v)


def _seconds(v: Any, where: str, at: str) -> float:
    s = _number(v, where, at)
    if not 0 <= s <= 86_400:
        raise BagMapError(f"{where}: {at}: expected seconds from 0 to 86400, got {v!r}")
    return s


def _feature(name: str, v: Any, where: str, at: str, topic: str | None) -> FeatureSpec:
    """One feature (``topic`` given: an action output, whose topic is the action's)."""
    at = f"{at}.{name}"
    if not name.strip():
        raise BagMapError(f"{where}: {at}: empty name")
    if isinstance(v, str):
        if topic is None:
            parts = v.split()
            if len(parts) != 2:
                raise BagMapError(f"{where}: {at}: the short form is 'TOPIC FIELD', e.g. '/odom "
                                  f"pose.pose.position.x', got {v!r}")
            v = {"topic": parts[0], "field": parts[1]}
        else:
            v = {"field": v}
    if not isinstance(v, dict):
        raise BagMapError(f"{where}: {at}: expected {{topic: /name, field: a.b.c}}, got {v!r}")
    known = {"field", "convert", "scale", "offset", "wrap"} | ({"topic"} if topic is None else set())
    _no_extra(v, known, where, at)
    if topic is None:
        topic = _topic(v.get("topic"), where, f"{at}.topic")
    text = v.get("field")
    try:
        path = parse_path(text)
    except FieldError as exc:
        raise BagMapError(f"{where}: {at}.field: {exc}") from None
    convert = v.get("convert")
    if convert is not None and convert not in CONVERTERS:
        raise BagMapError(f"{where}: {at}.convert: {convert!r} is not one of {', '.join(CONVERTERS)}")
    scale = _number(v.get("scale", 1.0), where, f"{at}.scale")
    if scale == 0:
        raise BagMapError(f"{where}: {at}.scale: 0 would make every value 0")
    offset = _number(v.get("offset", 0.0), where, f"{at}.offset")
    wrap = v.get("wrap", False)
    if not isinstance(wrap, bool):
        raise BagMapError(f"{where}: {at}.wrap: expected true or false, got {wrap!r}")
    return FeatureSpec(name, topic, str(text).strip(), path, convert, scale, offset, wrap)


def _action(v: Any, where: str, skew: float) -> ActionSpec:
    if not isinstance(v, dict):
        raise BagMapError(f"{where}: action: expected {{topic: /cmd, outputs: {{name: {{field: ...}}}}}}")
    _no_extra(v, {"topic", "align", "max_skew_s", "tolerance", "outputs"}, where, "action")
    topic = _topic(v.get("topic"), where, "action.topic")
    align = v.get("align", "next")
    if align not in ("next", "latest"):
        raise BagMapError(f"{where}: action.align: {align!r} is not 'next' or 'latest'")
    tol = _number(v.get("tolerance", 0.05), where, "action.tolerance")
    if not 0 < tol <= 1:
        raise BagMapError(f"{where}: action.tolerance: a fraction of each output's range in (0, 1], got {tol!r}")
    outs = v.get("outputs")
    if not isinstance(outs, dict) or not outs:
        raise BagMapError(f"{where}: action.outputs: expected a mapping of action name -> {{field: ...}}")
    outputs = tuple(_feature(str(k), o, where, "action.outputs", topic) for k, o in outs.items())
    return ActionSpec(topic, outputs, align, _seconds(v.get("max_skew_s", skew), where, "action.max_skew_s"), tol)


def custom_types(types: Any, msg_paths: Any, where: str, base: Path) -> dict[str, str]:
    """``{full type name: .msg text}`` from a map's ``types`` and the ``.msg`` files under ``msg_paths``."""
    out: dict[str, str] = {}
    if types is not None:
        if not isinstance(types, dict):
            raise BagMapError(f"{where}: types: expected a mapping of type name (pkg/msg/Name) -> .msg text")
        for name, text in types.items():
            if not isinstance(name, str) or not _TYPE_NAME.match(name) or not isinstance(text, str):
                raise BagMapError(f"{where}: types: {name!r}: expected pkg/msg/Name: .msg text")
            out[_full_name(name)] = text
    if msg_paths is not None:
        paths = [msg_paths] if isinstance(msg_paths, str) else msg_paths
        if not isinstance(paths, list) or not all(isinstance(p, str) for p in paths):
            raise BagMapError(f"{where}: msg_paths: expected a list of .msg files or folders")
        for p in paths:
            root = (base / p) if not Path(p).is_absolute() else Path(p)
            files = [root] if root.is_file() else sorted(root.rglob("*.msg")) if root.is_dir() else None
            if files is None:
                raise BagMapError(f"{where}: msg_paths: {root}: no such file or folder")
            for f in files:
                name = _name_of_msg_file(f, root)
                out.setdefault(name, f.read_text(encoding="utf-8"))
    return out


def _full_name(name: str) -> str:
    pkg, _, rest = name.partition("/")
    return name if rest.startswith("msg/") else f"{pkg}/msg/{rest}"


def _name_of_msg_file(f: Path, root: Path) -> str:
    """``pkg/msg/Name`` of ``.../pkg/msg/Name.msg`` (or ``.../pkg/Name.msg``)."""
    parts = f.with_suffix("").parts
    if len(parts) >= 3 and parts[-2] == "msg":
        return f"{parts[-3]}/msg/{parts[-1]}"
    if len(parts) >= 2:
        return f"{parts[-2]}/msg/{parts[-1]}"
    raise BagMapError(f"{f}: a custom .msg file must sit in PACKAGE/msg/ (its type is PACKAGE/msg/NAME)")
