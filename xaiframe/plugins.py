"""The one plugin manager: loads ``xaiframe`` entry points and collects what they register.

Built-in plugins are entry points of the ``xaiframe`` distribution itself and
are loaded exactly like third-party ones. Environment variables:

``XAIFRAME_DISABLE_PLUGIN_AUTOLOAD=1``
    load no entry points at all (plugins can still be registered by hand with
    ``get_plugin_manager().register(module)``).
``XAIFRAME_PLUGINS=name1,name2``
    load only the entry points with these names (a name no installed entry point has is a
    ``ValueError`` naming it, not an empty set).

A plugin that fails to import or to register is reported in
:func:`plugin_errors` (messages) and :func:`plugin_failures` (name, module,
error) and skipped; the others still load. So is an explainer or environment
whose name does not match :data:`xaiframe.core.names.NAME_PATTERN` (names become
file names), and an environment whose ``XaiEnv`` class has no positive
``control_period_s`` (every explanation would "miss its deadline"). Entry points load in sorted order and
:func:`explainers` / :func:`environments` are sorted by name, so listings and
the winner of a name clash never vary between calls.
"""
from __future__ import annotations

import importlib.metadata as md
import os
from dataclasses import dataclass
from typing import Any

import pluggy

from xaiframe import hookspecs
from xaiframe.core.environment import EnvSpec
from xaiframe.core.explainer import Explainer
from xaiframe.core.names import NAME_PATTERN, is_valid_name

__all__ = [
    "ENTRY_POINT_GROUP",
    "PluginInfo",
    "get_plugin_manager",
    "register_plugin",
    "reset_plugin_manager",
    "explainers",
    "environment_with_agent",
    "environments",
    "get_explainer",
    "get_environment",
    "plugin_errors",
    "plugin_failures",
    "environment_name_of",
    "load_agent",
    "UnknownPluginError",
]

ENTRY_POINT_GROUP = "xaiframe"
DISABLE_ENV = "XAIFRAME_DISABLE_PLUGIN_AUTOLOAD"
ONLY_ENV = "XAIFRAME_PLUGINS"


class UnknownPluginError(KeyError):
    """An explainer or environment name that no loaded plugin provides."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0])


@dataclass(frozen=True)
class PluginInfo:
    """One registered explainer or environment and where it came from."""

    name: str
    type: str  # "explainer" | "environment"
    kind: str  # explainer kind, or "environment"
    plugin: str  # entry-point name (or module name when registered by hand)
    distribution: str | None
    version: str | None
    obj: Any


_pm: pluggy.PluginManager | None = None
_errors: list[str] = []
_failures: list[dict[str, str]] = []
_dist_of: dict[str, tuple[str | None, str | None]] = {}
_dist_cache: dict[str, tuple[str | None, str | None]] = {}
_registry: dict[str, dict[str, PluginInfo]] | None = None


def get_plugin_manager() -> pluggy.PluginManager:
    """The process-wide plugin manager, loading entry points on first use."""
    global _pm
    if _pm is None:
        pm = pluggy.PluginManager("xaiframe")
        pm.add_hookspecs(hookspecs)
        if os.environ.get(DISABLE_ENV, "").strip() not in ("", "0", "false", "no"):
            pass
        else:
            only = {s.strip() for s in os.environ.get(ONLY_ENV, "").split(",") if s.strip()}
            eps = sorted(md.entry_points(group=ENTRY_POINT_GROUP), key=lambda e: (e.name, e.value))
            unknown = sorted(only - {ep.name for ep in eps})
            if unknown:
                raise ValueError(f"{ONLY_ENV} names {', '.join(map(repr, unknown))}, but no installed plugin has "
                                 f"that name; installed: {', '.join(sorted({ep.name for ep in eps})) or 'none'}")
            # sorted, so which of two plugins providing one name wins (and the order of errors) never varies
            for ep in eps:
                if only and ep.name not in only:
                    continue
                if pm.get_plugin(ep.name) is not None:
                    continue
                try:
                    module = ep.load()
                    pm.register(module, name=ep.name)
                except Exception as exc:  # a broken plugin must not take the others down
                    _errors.append(f"plugin {ep.name!r} ({ep.value}) failed to load: {type(exc).__name__}: {exc}")
                    _failures.append({"name": ep.name, "module": ep.value,
                                      "distribution": getattr(getattr(ep, "dist", None), "name", None) or "",
                                      "error": f"{type(exc).__name__}: {exc}"})
                    continue
                _dist_of[ep.name] = _name_and_version(getattr(ep, "dist", None))
        _pm = pm
    return _pm


def _name_and_version(dist: Any) -> tuple[str | None, str | None]:
    """A distribution's name and version, its METADATA parsed once per distribution (built-ins share one)."""
    if dist is None:
        return None, None
    key = str(getattr(dist, "_path", id(dist)))
    if key not in _dist_cache:
        meta = dist.metadata  # each access parses the file again: 3 ms, 12 times at start-up before this cache
        _dist_cache[key] = (meta["Name"], meta["Version"])
    return _dist_cache[key]


def register_plugin(module: Any, name: str | None = None) -> None:
    """Register a plugin object by hand (no entry point), e.g. in tests or notebooks."""
    global _registry
    get_plugin_manager().register(module, name=name)
    _registry = None


def reset_plugin_manager() -> None:
    """Forget loaded plugins (tests use this after changing the environment variables)."""
    global _pm, _registry
    _pm = None
    _registry = None
    _errors.clear()
    _failures.clear()
    _dist_of.clear()


def _collect() -> dict[str, dict[str, PluginInfo]]:
    global _registry
    pm = get_plugin_manager()
    if _registry is not None:
        return _registry
    found: dict[str, dict[str, PluginInfo]] = {"explainer": {}, "environment": {}}
    # get_plugins() is a set: sort by plugin name so a duplicate name's winner is the same every time
    for plugin in sorted(pm.get_plugins(), key=lambda p: str(pm.get_name(p) or getattr(p, "__name__", ""))):
        pname = pm.get_name(plugin) or getattr(plugin, "__name__", repr(plugin))
        dist, version = _dist_of.get(pname, (None, None))

        def reg_explainer(cls: type[Explainer], _p: str = pname, _d=dist, _v=version) -> None:
            if not (isinstance(cls, type) and issubclass(cls, Explainer)) or not cls.name:
                raise TypeError(f"plugin {_p!r} registered {cls!r}, which is not a named xaiframe.Explainer subclass")
            kind = getattr(cls.tags, "kind", None)
            if kind not in ("attribution", "counterfactual"):
                _errors.append(f"explainer {cls.name!r} from plugin {_p!r} has kind {kind!r} (expected "
                               f"'attribution' or 'counterfactual'); ignored")
                return
            if not is_valid_name(cls.name):  # the name becomes records/<name>.csv: no '../', no odd characters
                _errors.append(f"explainer {cls.name!r} from plugin {_p!r} has an invalid name (names must match "
                               f"{NAME_PATTERN}); ignored")
                return
            if cls.name in found["explainer"]:
                _errors.append(f"explainer {cls.name!r} from plugin {_p!r} is already provided by "
                               f"{found['explainer'][cls.name].plugin!r}; ignored")
                return
            found["explainer"][cls.name] = PluginInfo(cls.name, "explainer", cls.tags.kind, _p, _d, _v, cls)

        def reg_env(spec: EnvSpec, _p: str = pname, _d=dist, _v=version) -> None:
            if not isinstance(spec, EnvSpec):
                raise TypeError(f"plugin {_p!r} registered {spec!r}, which is not an xaiframe.EnvSpec")
            if not is_valid_name(spec.name):
                _errors.append(f"environment {spec.name!r} from plugin {_p!r} has an invalid name (names must match "
                               f"{NAME_PATTERN}); ignored")
                return
            if spec.name in found["environment"]:
                _errors.append(f"environment {spec.name!r} from plugin {_p!r} is already provided; ignored")
                return
            period = getattr(spec.make_env, "control_period_s", None) if isinstance(spec.make_env, type) else None
            if period is not None and not (isinstance(period, (int, float)) and 0 < period < float("inf")):
                _errors.append(f"environment {spec.name!r} from plugin {_p!r}: its class "
                               f"{spec.make_env.__name__} has control_period_s = {period!r}; it must be the "
                               f"positive number of seconds one step takes (explanations are timed against it); "
                               f"ignored")
                return
            found["environment"][spec.name] = PluginInfo(spec.name, "environment", "environment", _p, _d, _v, spec)

        for hook, reg in (("register_explainers", reg_explainer), ("register_environments", reg_env)):
            impl = getattr(plugin, hook, None)
            if impl is None:
                continue
            try:
                impl(register=reg)
            except Exception as exc:
                _errors.append(f"plugin {pname!r} failed in {hook}: {type(exc).__name__}: {exc}")
    _registry = found
    return found


def explainers() -> dict[str, PluginInfo]:
    """Registered explainers by name, sorted by name."""
    return dict(sorted(_collect()["explainer"].items()))


def environments() -> dict[str, PluginInfo]:
    """Registered environments by name, sorted by name."""
    return dict(sorted(_collect()["environment"].items()))


def environment_name_of(env: object) -> str | None:
    """The registered name of the environment ``env`` is an instance of (its ``EnvSpec.make_env`` is its class).

    Runs and live sessions started from the library with an environment object store this name in
    ``run.json``, so ``explain --run`` and ``report`` find the environment again; ``None`` if none matches.
    """
    for name, info in environments().items():
        if getattr(info.obj, "make_env", None) is type(env):
            return name
    return None


def plugin_errors() -> list[str]:
    """Messages of plugins that failed to load or register."""
    _collect()
    return list(_errors)


def plugin_failures() -> list[dict[str, str]]:
    """Entry points that failed to load: ``{"name", "module", "distribution", "error"}`` each."""
    _collect()
    return [dict(f) for f in _failures]


def _failed_note() -> str:
    failed = plugin_failures()
    if not failed:
        return ""
    return "; plugins that failed to load (one may provide it): " + "; ".join(
        f"{f['name']} ({f['module']}): {f['error']}" for f in failed)


def environment_with_agent(name: str) -> EnvSpec:
    """The installed environment ``name``, which must ship an agent: :class:`UnknownPluginError` for an unknown
    name, ``ValueError`` when it ships none."""
    spec = get_environment(name)
    if spec.load_agent is None:
        raise ValueError(f"environment {spec.name!r} ships no agent to explain")
    return spec


def load_agent(env_name: str) -> Any:
    """The shipped agent of environment ``env_name`` as a :class:`xaiframe.BlackBox` (physical units)."""
    return environment_with_agent(env_name).load_agent()


def get_explainer(name: str) -> type[Explainer]:
    """The explainer class registered as ``name``, or :class:`UnknownPluginError`."""
    found = explainers()
    if name not in found:
        raise UnknownPluginError(
            f"unknown explainer {name!r}; installed: {', '.join(sorted(found)) or 'none'}{_failed_note()}"
        )
    return found[name].obj


def get_environment(name: str) -> EnvSpec:
    """The environment registered as ``name`` (or by its gymnasium id), or :class:`UnknownPluginError`."""
    found = environments()
    if name in found:
        return found[name].obj
    for info in found.values():
        if info.obj.gym_id == name:
            return info.obj
    raise UnknownPluginError(
        f"unknown environment {name!r}; installed: {', '.join(sorted(found)) or 'none'}{_failed_note()}"
    )
