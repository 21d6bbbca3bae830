"""``xaiframe map-bag``'s side of the library: a log's topics, types and numeric fields, and a starting MAP.yaml."""
from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from xaiframe.dataset.bag_fields import NAME, numeric_fields
from xaiframe.dataset.bag_io import BagReader, open_bag

__all__ = ["describe_bag", "scaffold_map"]


def _samples(reader: BagReader, topics: Sequence[str]) -> dict[str, bytes]:
    """The first message of each topic (read until every topic has shown one)."""
    out: dict[str, bytes] = {}
    for b in reader.blocks(topics):
        for i in range(len(b)):
            name = topics[int(b.topic[i])]
            if name not in out:
                out[name] = bytes(b.buf[b.start[i]:b.start[i] + b.length[i]])
        if len(out) == len(topics):
            break
    return out


def _json_numbers(obj: Any, prefix: str = "", out: list[tuple[str, str]] | None = None) -> list[tuple[str, str]]:
    out = [] if out is None else out
    if isinstance(obj, dict):
        for k, v in obj.items():
            _json_numbers(v, f"{prefix}{k}.", out)
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:9]):
            _json_numbers(v, f"{prefix[:-1]}[{i}].", out)
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        out.append((prefix[:-1], "number"))
    return out


def _quaternions(defs: Mapping[str, Any], msgtype: str) -> list[str]:
    """Paths of the quaternions (outside arrays) in a message type."""
    out: list[str] = []

    def visit(typename: str, prefix: str, depth: int) -> None:
        for name, node in defs.get(typename, ((), ()))[1]:
            if int(node[0]) == NAME and depth < 8:
                names = [n for n, _ in defs.get(node[1], ((), ()))[1]]
                if all(c in names for c in "xyzw"):
                    out.append(prefix + name)
                else:
                    visit(node[1], f"{prefix}{name}.", depth + 1)

    visit(msgtype, "", 0)
    return out


def describe_bag(bag: str | Path, custom_types: Mapping[str, str] | None = None) -> list[dict[str, Any]]:
    """Each topic: ``topic``, ``type``, ``count``, ``encoding``, ``fields`` ([(path, type)]), ``quaternions``."""
    with open_bag(bag, custom_types) as reader:
        names = list(reader.topics)
        samples = _samples(reader, names) if names else {}
        out = []
        for t in names:
            meta = reader.topics[t]
            fields: list[tuple[str, str]] = []
            quats: list[str] = []
            raw = samples.get(t)
            note = None
            if meta.encoding == "json":
                try:
                    fields = _json_numbers(json.loads(raw)) if raw is not None else []
                except ValueError:
                    note = "its first message is not JSON"
            elif meta.msgtype in reader.defs:
                msg = None
                if raw is not None:
                    try:
                        msg = reader.deserializer(meta.msgtype)(raw)
                    except Exception:  # noqa: BLE001 - the deserialiser's own errors: lengths unknown then
                        note = "its first message cannot be decoded"

                def length(path: str, msg: Any = msg) -> int | None:
                    v = msg
                    try:
                        for part in path.replace("]", "").replace("[", ".").split("."):
                            v = v[int(part)] if part.isdigit() else getattr(v, part)
                        return len(v)
                    except (AttributeError, IndexError, TypeError, ValueError):
                        return None

                fields = numeric_fields(reader.defs, meta.msgtype, length)
                quats = _quaternions(reader.defs, meta.msgtype)
            else:
                note = f"no definition of {meta.msgtype} (give its .msg file with --msg-path)"
            out.append({"topic": t, "type": meta.msgtype, "count": meta.count, "encoding": meta.encoding,
                        "fields": fields, "quaternions": quats, "note": note})
    return out


def _key(topic: str, path: str) -> str:
    return f"{topic.strip('/').replace('/', '_')}.{path}"


def scaffold_map(bag: str | Path, custom_types: Mapping[str, str] | None = None,
                 feature_names: Sequence[str] | None = None, output_names: Sequence[str] | None = None,
                 max_fields: int = 40) -> str:
    """A starting MAP.yaml for a log: its topics, types and numeric fields, the busiest topic as time base.

    With ``feature_names`` (an environment's), the features are those names
    with ``TODO`` placeholders and every numeric field listed as a comment;
    without, one feature per numeric field (``header`` fields left out), named
    ``topic.field``. ``max_fields`` caps the fields written per topic.
    """
    topics = describe_bag(bag, custom_types)
    usable = [t for t in topics if t["fields"]]
    lines = [f"# A starting map for {Path(bag).name} (written by `xaiframe map-bag`). Keep one entry per feature of "
             "the environment,", "# named as it names them (`xaiframe envs`), and delete the rest; see "
             "docs/robot-logs.md.", "#", "# topics:"]
    for t in topics:
        lines.append(f"#   {t['topic']}  {t['type']}  {t['count']:,} messages" + (f"  ({t['note']})" if t["note"] else ""))
    base = max(usable, key=lambda t: t["count"])["topic"] if usable else "/TODO"
    lines += ["version: 1", f"time_base: {base}    # one state per message of this topic (its record time)",
              "max_skew_s: 0.1    # other topics: their latest message at or before the state, at most this old",
              "features:"]

    def candidates(t: dict[str, Any]) -> list[str]:
        fields = [f for f, _ in t["fields"] if not f.startswith("header.")]
        out = [f"{{topic: {t['topic']}, field: {_yaml_value(f)}}}" for f in fields[:max_fields]]
        out += [f"{{topic: {t['topic']}, field: {_yaml_value(q)}, convert: yaw}}" for q in t["quaternions"]]
        return out

    if feature_names:
        lines += [f"  {_yaml_key(n)}: {{topic: TODO, field: TODO}}" for n in feature_names]
        lines.append("  # the log's numeric fields, to copy from:")
        for t in usable:
            lines += [f"  #   {c}" for c in candidates(t)]
    else:
        for t in usable:
            lines.append(f"  # {t['topic']} ({t['type']})")
            fields = [f for f, _ in t["fields"] if not f.startswith("header.")][:max_fields]
            lines += [f"  {_yaml_key(_key(t['topic'], f))}: {{topic: {t['topic']}, field: {_yaml_value(f)}}}" for f in fields]
            lines += [f"  {_yaml_key(_key(t['topic'], q + '.yaw'))}: {{topic: {t['topic']}, field: {_yaml_value(q)}, convert: yaw}}"
                      for q in t["quaternions"]]
    guess = next((t for t in usable if any(w in t["topic"].lower() for w in ("cmd", "command", "action", "thrust",
                                                                              "effort", "control"))), None)
    lines += ["# action:           # optional: the action the robot took, compared with the agent's",
              f"#   topic: {guess['topic'] if guess else '/cmd_vel'}",
              "#   align: next      # its first message at or after the state",
              "#   max_skew_s: 0.1", "#   tolerance: 0.05   # within 5 % of each output's range counts as reproduced",
              "#   outputs:"]
    outs = list(output_names or ["OUTPUT"])
    fields = [f for f, _ in guess["fields"] if not f.startswith("header.")] if guess else []
    for j, o in enumerate(outs):
        lines.append(f"#     {_yaml_key(o)}: {{field: {_yaml_value(fields[j]) if j < len(fields) else 'TODO'}}}")
    return "\n".join(lines) + "\n"


def _yaml_value(text: str) -> str:
    """A field path as a value inside a YAML flow mapping (quoted when it holds brackets)."""
    return json.dumps(text) if any(c in text for c in "[]{},:#'\"") else text


def _yaml_key(name: str) -> str:
    """A mapping key as YAML reads it back (quoted when it holds YAML's special characters)."""
    plain = name and all(c.isalnum() or c in "_-./~[]" for c in name) and not name[0] in "-[~" \
        and name not in ("true", "false", "null", "yes", "no", "on", "off")
    return name if plain else json.dumps(name)
