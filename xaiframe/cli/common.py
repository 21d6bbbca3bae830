"""What the commands share: exit codes, ``--set`` parameters, environments, explainers and agents by name,
and the check that output stays out of the installed package."""
from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

from xaiframe.agents.options import CONFIRMING, given_own_agent_options, own_agent_requested, resolve_args
from xaiframe.agents.own_agent import RecordedCodeError, resolve_recorded
from xaiframe.core.argtypes import count, parse_set_value, readable_file
from xaiframe.core.errors import UsageError
from xaiframe.core.limits import MAX_EPISODES, MAX_SAMPLES, MAX_SEED
from xaiframe.plugins import UnknownPluginError, environments, get_environment, get_explainer, get_plugin_manager

#: exit codes (docs/getting-started.md, "Errors and exit codes")
EXIT_OK, EXIT_INTERNAL, EXIT_USAGE, EXIT_PLUGIN_FAILED = 0, 1, 2, 3


def positive_int(text: str) -> int:
    """argparse type for counts without a tighter bound of their own; plugin commands use it too."""
    return count(1, MAX_SAMPLES)(text)


def parse_sets(items: Sequence[str] | None) -> dict[str, dict[str, Any]]:
    """``["lmt.max_leaves=64", ...]`` -> ``{"lmt": {"max_leaves": 64}}`` (JSON values; ``none``/``null`` = None)."""
    out: dict[str, dict[str, Any]] = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        method, dot, param = key.partition(".")
        method, param = method.strip(), param.strip()
        if not sep or not dot or not method or not param:
            raise UsageError(f"--set expects METHOD.PARAM=VALUE, got {item!r}")
        if param in out.get(method, {}):
            raise UsageError(f"--set gives {method}.{param} twice")
        out.setdefault(method, {})[param] = parse_set_value(value)
    return out


def get_env(name: str):
    try:
        return get_environment(name)
    except UnknownPluginError as exc:
        raise UsageError(str(exc)) from None


def env_spec(args: argparse.Namespace, default: str = "pendulum"):
    """The command's environment: ``--gym-id``/``--agent`` (an own agent, registered for this process; its
    rebuild recipe kept in ``args.own_agent_meta`` for run.json) or ``--env`` (default ``default``)."""
    args.own_agent_meta = None
    if own_agent_requested(args):  # any own-agent option, --algo alone too: refused, never ignored
        if getattr(args, "env", None) is not None:
            whole = getattr(args, "gym_id", None) is not None or getattr(args, "agent", None) is not None
            raise UsageError("give --env or --gym-id with --agent, not both" if whole else
                             f"{', '.join(given_own_agent_options(args))}: own-agent options go with --gym-id and "
                             f"--agent, not with --env; leave them out")
        env, _, spec = resolve_args(args)
        args.own_agent_meta = env.own_agent_args
        return spec
    return get_env(getattr(args, "env", None) or default)


def spec_of_run(meta: dict[str, Any], args: argparse.Namespace | None = None):
    """The environment of a run folder: installed by name, or rebuilt from its ``own_agent`` recipe.

    The recipe imports and unpickles nothing that ``args`` (the command line, :data:`CONFIRMING` options) do not
    name again (:func:`xaiframe.agents.own_agent.check_recorded`); the other own-agent options come from the
    recipe and are refused here, as every own-agent option is for a run of an installed environment.
    """
    given = given_own_agent_options(args) if args is not None else []
    them = "it" if len(given) == 1 else "them"
    if meta["env"] in environments() or not isinstance(meta.get("own_agent"), dict):
        if given:
            raise UsageError(f"{', '.join(given)}: the run is of the installed environment {meta['env']!r}, not of "
                             f"your own agent; leave {them} out")
        return get_env(meta["env"])
    fixed = [f for f in given if f not in CONFIRMING]
    if fixed:
        raise UsageError(f"{', '.join(fixed)}: the run's own agent is rebuilt as run.json's own_agent records it; "
                         f"leave {'it' if len(fixed) == 1 else 'them'} out (only {', '.join(CONFIRMING)} may be "
                         f"given, to allow what a run folder cannot)")
    try:
        _, _, spec = resolve_recorded(meta["own_agent"], gym_id=getattr(args, "gym_id", None),
                                      agent=getattr(args, "agent", None), obs_norm=getattr(args, "obs_norm", None),
                                      trust_agent=bool(getattr(args, "trust_agent", False)))
    except RecordedCodeError as exc:
        raise UsageError(str(exc)) from None
    except ValueError as exc:
        raise UsageError(f"the run's own agent cannot be rebuilt from run.json's own_agent: {exc}") from None
    return spec


def explainer_class(name: str):
    try:
        return get_explainer(name)
    except UnknownPluginError as exc:
        raise UsageError(str(exc)) from None


def check_set_names(sets: dict[str, dict[str, Any]], methods: Sequence[str], where: str = "comparison") -> None:
    unknown = set(sets) - set(methods)
    if unknown:
        raise UsageError(f"--set names explainers not in the {where}: "
                         f"{', '.join(sorted(unknown))} (methods: {', '.join(methods)})")
    for m, params in sets.items():
        valid = explainer_class(m).param_names()
        bad = sorted(set(params) - set(valid))
        if bad:
            raise UsageError(f"--set {m}.{bad[0]}: {m} has no parameter {bad[0]!r}; parameters: {', '.join(valid)}")


def make_explainer(spec, name: str, params: dict[str, Any], seed: int | None = None, domain: Any = None):
    """The explainer with the environment's defaults under ``params``, its parameters validated before any work."""
    cls = explainer_class(name)
    kwargs = {**spec.defaults_for(name, cls), **params}
    if seed is not None and "random_state" in cls.param_names():
        kwargs.setdefault("random_state", seed)
    try:
        explainer = cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise UsageError(f"bad parameters for explainer {name!r}: {exc}") from None
    validate_explainer(explainer, name, domain)
    return explainer


def validate_explainer(explainer, name: str, domain: Any = None) -> None:
    check = getattr(explainer, "validate_params", None)
    if check is None:
        return
    import inspect

    try:
        if domain is not None and inspect.signature(check).parameters:
            check(domain)
        else:  # an explainer overriding validate_params() without the domain argument
            check()
    except (TypeError, ValueError) as exc:
        msg = str(exc)
        raise UsageError(msg if msg.startswith(f"{name}:") else f"bad parameter for explainer {name!r}: {msg}") from None


def apply_tree(sets: dict[str, dict[str, Any]], tree: str | None, methods: Sequence[str]) -> None:
    """``--tree PATH`` sets ``tree_path`` of every surrogate explainer in the comparison that accepts it."""
    if tree is None:
        return
    readable_file(tree, "tree file")
    used = False
    for m in methods:
        cls = explainer_class(m)
        if "tree_path" in cls.param_names():
            sets.setdefault(m, {}).setdefault("tree_path", str(tree))
            used = True
    if not used:
        raise UsageError("--tree was given but no explainer in the comparison takes a tree (lmt, cfe)")


def package_dirs() -> list[Path]:
    """Folders of xaiframe and of every loaded plugin's top-level package: never written without --force."""
    dirs = [Path(__file__).resolve().parent]
    for plugin in get_plugin_manager().get_plugins():
        top = (getattr(plugin, "__name__", "") or "").split(".")[0]
        mod = sys.modules.get(top)
        f = getattr(mod, "__file__", None)
        if f and hasattr(mod, "__path__"):  # a package's own folder; a single-module plugin owns no folder
            dirs.append(Path(f).resolve().parent)
    return dirs


def check_not_in_package(path: str | Path, force: bool, flag: str = "--out") -> None:
    """Refuse to write into an installed package (shipped agents, trees) unless ``--force`` is given."""
    target = Path(path).resolve()
    for d in package_dirs():
        if target == d or d in target.parents:
            if not force:
                raise UsageError(f"{flag} {path} is inside the installed package ({d}); files there ship with "
                                 f"xaiframe. Add --force to overwrite them on purpose")
            print(f"warning: writing into the installed package ({d}) as --force asks", file=sys.stderr)
            return


def load_spec_agent(spec):
    if spec.load_agent is None:
        raise UsageError(f"environment {spec.name!r} ships no agent")
    try:
        return spec.load_agent()
    except (OSError, ValueError) as exc:
        raise UsageError(f"cannot load the {spec.name} agent: {exc}") from None


def seed_list(text: str) -> list[int]:
    """argparse type of ``--seeds``: ``A-B`` (both included) or a comma list of seeds and ranges, e.g. ``0-4,10``;
    distinct seeds, 0 to ``MAX_SEED``, at most ``MAX_EPISODES`` of them."""
    def one(part: str) -> int:
        if not (part.isascii() and part.isdigit()):
            raise argparse.ArgumentTypeError(f"{part!r} is not a seed (an integer from 0 to {MAX_SEED:,}); write "
                                             f"A-B or a comma list, e.g. 0-9 or 0,3,7")
        v = int(part)
        if v > MAX_SEED:
            raise argparse.ArgumentTypeError(f"seed {v:,} is above {MAX_SEED:,}")
        return v

    ranges: list[tuple[int, int]] = []
    total = 0
    for part in (p.strip() for p in text.split(",")):
        if not part:
            raise argparse.ArgumentTypeError(f"empty seed in {text!r}; write A-B or a comma list, e.g. 0-9 or 0,3,7")
        low, dash, high = part.partition("-")
        a = one(low.strip())
        b = one(high.strip()) if dash else a
        if b < a:
            raise argparse.ArgumentTypeError(f"range {part} runs backwards; write {b}-{a}")
        total += b - a + 1
        if total > MAX_EPISODES:
            raise argparse.ArgumentTypeError(f"more than {MAX_EPISODES:,} seeds (one episode each)")
        ranges.append((a, b))
    seeds = [v for a, b in ranges for v in range(a, b + 1)]
    seen: set[int] = set()
    for v in seeds:
        if v in seen:
            raise argparse.ArgumentTypeError(f"seed {v} is given twice (each seed is one episode)")
        seen.add(v)
    return seeds


def command_function(func: str | Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """A command's function: the parser names the built-in ones ``"module:function"`` (imported only now, when
    the command runs, so ``--help`` imports no mode); plugin commands are given as functions."""
    if isinstance(func, str):
        module, _, name = func.partition(":")
        return getattr(importlib.import_module(module), name)
    return func
