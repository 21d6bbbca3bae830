"""xaiframe: explain RL agents step by step; list plugins, evaluate and train agents, compare explainers.

Bad input (unknown names, bad numbers, unwritable folders) is reported as one
line on stderr with exit code 2, never a traceback; ``--debug`` shows it.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .cli_errors import UsageError
from .cli_types import bounded_float, count, names as _names, parse_floats, parse_set_value, readable_file, seed as \
    _seed_type, text, writable_dir

__all__ = ["main", "build_parser", "positive_int", "check_not_in_package", "EXIT_OK", "EXIT_INTERNAL",
           "EXIT_USAGE", "EXIT_PLUGIN_FAILED"]

#: exit codes (README "Errors and exit codes")
EXIT_OK, EXIT_INTERNAL, EXIT_USAGE, EXIT_PLUGIN_FAILED = 0, 1, 2, 3


# --------------------------------------------------------------------- parsing helpers
class _HelpFormatter(argparse.HelpFormatter):
    """Shows each option's default after its help, unless the help already says it (or there is none to show)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        d = action.default
        if "default" in text.lower() or d is None or d is False or d is argparse.SUPPRESS or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)"


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # one line, exit 2: "xaiframe: error: compare: argument --steps: ..."
        command = self.prog.partition(" ")[2]
        raise UsageError(f"{command}: {message}" if command else message)


def positive_int(text: str) -> int:
    """argparse type for counts without a tighter bound of their own; plugin commands use it too."""
    from .limits import MAX_SAMPLES

    return count(1, MAX_SAMPLES)(text)


def _parse_sets(items: Sequence[str] | None) -> dict[str, dict[str, Any]]:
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


def _get_env(name: str):
    from .plugins import UnknownPluginError, get_environment

    try:
        return get_environment(name)
    except UnknownPluginError as exc:
        raise UsageError(str(exc)) from None


def _env_spec(args: argparse.Namespace, default: str = "pendulum"):
    """The command's environment: ``--gym-id``/``--agent`` (an own agent, registered for this process; its
    rebuild recipe kept in ``args.own_agent_meta`` for run.json) or ``--env`` (default ``default``)."""
    from .own_agent import own_agent_requested, resolve_args

    args.own_agent_meta = None
    if own_agent_requested(args):
        if getattr(args, "env", None) is not None:
            raise UsageError("give --env or --gym-id with --agent, not both")
        env, _, spec = resolve_args(args)
        args.own_agent_meta = env.own_agent_args
        return spec
    return _get_env(getattr(args, "env", None) or default)


def _spec_of_run(meta: dict[str, Any]):
    """The environment of a run folder: installed by name, or rebuilt from its ``own_agent`` recipe."""
    from .plugins import environments

    if meta["env"] in environments() or not isinstance(meta.get("own_agent"), dict):
        return _get_env(meta["env"])
    from .own_agent import resolve_recorded

    try:
        _, _, spec = resolve_recorded(meta["own_agent"])
    except ValueError as exc:
        raise UsageError(f"the run's own agent cannot be rebuilt from run.json's own_agent: {exc}") from None
    return spec


def _explainer_class(name: str):
    from .plugins import UnknownPluginError, get_explainer

    try:
        return get_explainer(name)
    except UnknownPluginError as exc:
        raise UsageError(str(exc)) from None


def _check_set_names(sets: dict[str, dict[str, Any]], methods: Sequence[str], where: str = "comparison") -> None:
    unknown = set(sets) - set(methods)
    if unknown:
        raise UsageError(f"--set names explainers not in the {where}: "
                         f"{', '.join(sorted(unknown))} (methods: {', '.join(methods)})")
    for m, params in sets.items():
        valid = _explainer_class(m)._param_names()
        bad = sorted(set(params) - set(valid))
        if bad:
            raise UsageError(f"--set {m}.{bad[0]}: {m} has no parameter {bad[0]!r}; parameters: {', '.join(valid)}")


def _make_explainer(spec, name: str, params: dict[str, Any], seed: int | None = None, domain: Any = None):
    """The explainer with the environment's defaults under ``params``, its parameters validated before any work."""
    cls = _explainer_class(name)
    kwargs = {**spec.explainer_defaults.get(name, {}), **params}
    if seed is not None and "random_state" in cls._param_names():
        kwargs.setdefault("random_state", seed)
    try:
        explainer = cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise UsageError(f"bad parameters for explainer {name!r}: {exc}") from None
    _validate_explainer(explainer, name, domain)
    return explainer


def _validate_explainer(explainer, name: str, domain: Any = None) -> None:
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


def _apply_tree(sets: dict[str, dict[str, Any]], tree: str | None, methods: Sequence[str]) -> None:
    """``--tree PATH`` sets ``tree_path`` of every surrogate explainer in the comparison that accepts it."""
    if tree is None:
        return
    readable_file(tree, "tree file")
    used = False
    for m in methods:
        cls = _explainer_class(m)
        if "tree_path" in cls._param_names():
            sets.setdefault(m, {}).setdefault("tree_path", str(tree))
            used = True
    if not used:
        raise UsageError("--tree was given but no explainer in the comparison takes a tree (lmt, cfe)")


def _package_dirs() -> list[Path]:
    """Folders of xaiframe and of every loaded plugin's top-level package: never written without --force."""
    from .plugins import get_plugin_manager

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
    for d in _package_dirs():
        if target == d or d in target.parents:
            if not force:
                raise UsageError(f"{flag} {path} is inside the installed package ({d}); files there ship with "
                                 f"xaiframe. Add --force to overwrite them on purpose")
            print(f"warning: writing into the installed package ({d}) as --force asks", file=sys.stderr)
            return


def _table_lines(head: Sequence[str], rows: Sequence[Sequence[str]], right: Sequence[bool] = ()) -> list[str]:
    """Plain-text columns as wide as their widest cell (long plugin names never run into the next column)."""
    widths = [max([len(h)] + [len(r[j]) for r in rows]) for j, h in enumerate(head)]
    right = list(right) + [False] * (len(head) - len(right))

    def fmt(cells: Sequence[str]) -> str:
        return "  ".join(c.rjust(w) if r else c.ljust(w) for c, w, r in zip(cells, widths, right)).rstrip()

    return [fmt(head), "-" * len(fmt(head))] + [fmt(r) for r in rows]


# ------------------------------------------------------------------------ commands
def _plugin_load_warnings(args: argparse.Namespace) -> int:
    """Print every plugin problem as a warning on stderr; with ``--strict`` any of them is exit 3."""
    from .plugins import plugin_errors

    errors = plugin_errors()
    for e in errors:
        print(f"warning: {e}", file=sys.stderr)
    if errors and getattr(args, "strict", False):
        print(f"xaiframe: error: {len(errors)} plugin problem(s) above (--strict; exit {EXIT_PLUGIN_FAILED})",
              file=sys.stderr)
        return EXIT_PLUGIN_FAILED
    return EXIT_OK


def cmd_plugins(args: argparse.Namespace) -> int:
    from .plugins import environments, explainers, plugin_failures

    infos = sorted(explainers().values(), key=lambda i: i.name) + sorted(environments().values(), key=lambda i: i.name)
    rows = [
        {"name": i.name, "type": i.type, "kind": i.kind, "plugin": i.plugin, "distribution": i.distribution,
         "version": i.version, "class": f"{i.obj.__module__}.{i.obj.__qualname__}" if i.type == "explainer" else None}
        for i in infos
    ]
    if args.json:  # entry points that failed to load are rows too, after the loaded ones: {"type": "failed", ...}
        failed = [{"name": f["name"], "type": "failed", "module": f["module"], "distribution": f["distribution"] or None,
                   "error": f["error"]} for f in plugin_failures()]
        print(json.dumps(rows + failed, indent=2))
    else:
        cells = [[r["name"], r["type"], r["kind"], f"{r['distribution'] or '?'} ({r['plugin']})"] for r in rows]
        print("\n".join(_table_lines(["name", "type", "kind", "provided by"], cells)))
    return _plugin_load_warnings(args)


def cmd_envs(args: argparse.Namespace) -> int:
    from .plugins import environments

    envs = sorted(environments().items())
    if args.json:
        print(json.dumps([{"name": n, "gym_id": i.obj.gym_id, "description": i.obj.description,
                           "agent": i.obj.agent_description, "plugin": i.plugin} for n, i in envs], indent=2))
    else:
        print("\n".join(_table_lines(["name", "gymnasium id", "description"],
                                     [[n, i.obj.gym_id or "", i.obj.description] for n, i in envs])))
    return _plugin_load_warnings(args)


def cmd_new_plugin(args: argparse.Namespace) -> int:
    import importlib.metadata as md

    from .plugins import ENTRY_POINT_GROUP, environments, explainers
    from .scaffold import check_plugin_name, scaffold_plugin

    name = args.name
    try:
        check_plugin_name(name)
    except ValueError as exc:
        raise UsageError(f"new-plugin: {exc}") from None
    both = not (args.explainer or args.environment)
    explainer, environment = args.explainer or both, args.environment or both
    taken = [what for what, names, on in (
        ("an installed entry point", {ep.name for ep in md.entry_points(group=ENTRY_POINT_GROUP)}, True),
        ("an installed explainer", set(explainers()), explainer),
        ("an installed environment", set(environments()), environment)) if on and name in names]
    if taken:  # the new plugin's entry point or names would be skipped as duplicates
        raise UsageError(f"new-plugin: {name!r} is already the name of {' and '.join(taken)} (see 'xaiframe "
                         f"plugins'); pick another NAME")
    target = Path(args.out) / name
    if target.exists() and (not target.is_dir() or any(target.iterdir())):
        raise UsageError(f"new-plugin: {target} already exists and is not empty; nothing written (give another "
                         f"--out or NAME)")
    writable_dir(args.out, "--out folder")
    try:
        folder = scaffold_plugin(name, args.out, explainer=explainer, environment=environment)
    except ValueError as exc:
        raise UsageError(f"new-plugin: {exc}") from None
    files = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
    print(f"wrote {len(files)} files to {folder}:")
    for f in files:
        print(f"  {f}")
    what = " and ".join(w for w, on in ((f"explainer {name!r}", explainer), (f"environment {name!r}", environment))
                        if on)
    print(f"next: pip install -e {folder} && python -m pytest {folder}  (then 'xaiframe plugins' lists {what})")
    return EXIT_OK


def _load_agent(spec):
    if spec.load_agent is None:
        raise UsageError(f"environment {spec.name!r} ships no agent")
    try:
        return spec.load_agent()
    except (OSError, ValueError) as exc:
        raise UsageError(f"cannot load the {spec.name} agent: {exc}") from None


def _driver_black_box(spec, env, agent, driver: str, tree: str | None, seed: int):
    """The agent itself, or a surrogate explainer's model (e.g. the LMT) as the controller."""
    if driver == "agent":
        if tree:
            raise UsageError("--tree only makes sense with --driver NAME (e.g. --driver lmt)")
        return agent
    from .explainer import FitData
    from .rollout import rollout_states

    params: dict[str, Any] = {}
    if tree:
        readable_file(tree, "tree file")
        params["tree_path"] = tree
    explainer = _make_explainer(spec, driver, params, seed=seed, domain=env)
    if not explainer.tags.surrogate or not hasattr(explainer, "surrogate_black_box"):
        raise UsageError(f"--driver {driver}: that explainer has no surrogate model that could drive the system")
    print(f"fitting {driver} to drive the system ...", file=sys.stderr)
    traj = None if tree else rollout_states(env, agent, spec.fit_episodes, seed=seed + 100_000)
    try:
        explainer.fit(agent, FitData(domain=env, trajectory_states=traj, env_name=spec.name))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return explainer.surrogate_black_box()


def cmd_evaluate_agent(args: argparse.Namespace) -> int:
    from tqdm.auto import tqdm

    from .rollout import run_episode

    spec = _env_spec(args)
    env = spec.make_env()
    agent = _load_agent(spec)
    driver = _driver_black_box(spec, env, agent, args.driver, args.tree, args.seed)
    returns, lengths, extra_rows = [], [], []
    for i in tqdm(range(args.episodes), desc=f"evaluating {args.driver} on {spec.name}", file=sys.stderr,
                  disable=args.no_progress, leave=False):
        try:
            ep = run_episode(env, driver, seed=args.seed + i)
        except ValueError as exc:  # e.g. a driver returning a non-finite action
            raise UsageError(f"episode with seed {args.seed + i}: {exc}") from None
        returns.append(ep.ret)
        lengths.append(ep.length)
        if spec.episode_metrics is not None:
            extra_rows.append(spec.episode_metrics(env, ep.info, ep.terminated, ep.truncated))
    result: dict[str, Any] = {
        "env": spec.name,
        "driver": args.driver,
        "episodes": args.episodes,
        "seed": args.seed,
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "min_return": float(np.min(returns)),
        "max_return": float(np.max(returns)),
        "mean_length": float(np.mean(lengths)),
    }
    if extra_rows:
        for key in extra_rows[0]:
            vals = [float(r[key]) for r in extra_rows]
            result[f"{key}_rate" if isinstance(extra_rows[0][key], (bool, np.bool_)) else f"mean_{key}"] = float(np.mean(vals))
    if args.json:
        print(json.dumps(result))
    else:
        width = max(len(k) for k in result) + 2
        for k, v in result.items():
            print(f"{k:<{width}}{v:.4g}" if isinstance(v, float) else f"{k:<{width}}{v}")
    return 0


def cmd_train_agent(args: argparse.Namespace) -> int:
    spec = _get_env(args.env)
    if spec.train_agent is None:
        raise UsageError(f"environment {spec.name!r} has no training recipe")
    if not args.out.strip():
        raise UsageError("--out: an empty path is not a folder; name the folder for the weights")
    check_not_in_package(args.out, args.force)
    out = writable_dir(Path(args.out), "--out folder")
    result = spec.train_agent(out_dir=out, seed=args.seed, total_timesteps=args.timesteps,
                              progress=not args.no_progress)
    print(json.dumps(result, indent=2, default=str))
    return 0


def _fmt_s(v: float | None) -> str:
    if v is None or not isinstance(v, (int, float)) or math.isnan(v):
        return "-"
    if v < 1e-3:
        return f"{v * 1e6:.0f} µs"
    if v < 1:
        return f"{v * 1e3:.1f} ms"
    return f"{v:.2f} s"


def _fmt_num(v: float | None) -> str:
    return "-" if v is None or not isinstance(v, (int, float)) or math.isnan(v) else f"{v:.3f}"


def _pct(v: Any) -> str:
    return "-" if not isinstance(v, (int, float)) or math.isnan(v) else f"{v:.0%}"


def counterfactual_rates(m: dict[str, Any]) -> str:
    """One wording of a counterfactual method's rates, used by the CLI table and the HTML report."""
    return (f"found {_pct(m.get('found_rate'))}, valid {_pct(m.get('validity_rate'))}, "
            f"feasible {_pct(m.get('feasibility_rate'))} of those found")


def _pct1(v: Any) -> str:
    return "-" if not isinstance(v, (int, float)) or math.isnan(v) else f"{v:.1f} %"


def trust_line(name: str, m: dict[str, Any]) -> str:
    """A surrogate's held-out vs on-episode fidelity, its untrusted share and its fallback, in one or two lines
    (used by the CLI table and the HTML report); ``""`` for methods without ``episode_fidelity``."""
    ef = m.get("episode_fidelity")
    if not isinstance(ef, dict):
        return ""
    parts = []
    fid = m.get("fidelity")
    if isinstance(fid, dict) and isinstance(fid.get("outputs"), dict) and fid["outputs"]:
        held = {o: v.get("mae_pct", float("nan")) for o, v in fid["outputs"].items() if isinstance(v, dict)}
        finite = {o: v for o, v in held.items() if isinstance(v, (int, float)) and not math.isnan(v)}
        if finite:
            o = max(finite, key=finite.get)
            parts.append(f"held-out {_pct1(finite[o])} ({o})")
    where = "on this episode" if m.get("kind") != "counterfactual" else "on this episode at the factual states"
    worst = ef.get("worst_output")
    on_episode = f"{where} {_pct1(ef.get('worst_mae_pct'))}" + (f" ({worst})" if worst else "")
    outs = ef.get("outputs") if isinstance(ef.get("outputs"), dict) else {}
    peaks = {o: v.get("max_pct") for o, v in outs.items() if isinstance(v, dict)
             and isinstance(v.get("max_pct"), (int, float)) and not math.isnan(v["max_pct"])}
    if peaks:
        o = max(peaks, key=peaks.get)
        on_episode += f", worst step {_pct1(peaks[o])} ({o})"
    parts.append(on_episode)
    thr = ef.get("threshold_pct")
    thr_txt = f"{thr:g} %" if isinstance(thr, (int, float)) and not isinstance(thr, bool) else "?"
    line = (f"{name} fidelity " + " · ".join(parts) + f", {_pct(ef.get('untrusted_share'))} of steps untrusted "
            f"(threshold {thr_txt} of range)")
    cf = ef.get("counterfactual")
    if isinstance(cf, dict) and cf.get("n"):
        line += (f"; tree at the counterfactuals off by {_pct1(cf.get('worst_mae_pct'))} ({cf.get('worst_output')}) "
                 f"on average")
    fb = m.get("fallback")
    if isinstance(fb, dict):
        if fb.get("fit_error"):
            line += f"\n{name} fallback {fb.get('method')}: failed to fit ({fb['fit_error']}); untrusted steps had none"
        else:
            lat = fb.get("latency_s", {})
            line += (f"\n{name} fallback {fb.get('method')}: ran on {fb.get('runs', 0)} step(s) "
                     f"({_pct(fb.get('share'))}), p50 {_fmt_s(lat.get('p50'))}, p95 {_fmt_s(lat.get('p95'))}"
                     + (f", {fb['errors']} error(s)" if fb.get("errors") else ""))
    return line


def format_table(summary: dict[str, Any]) -> str:
    """The comparison table printed by ``xaiframe compare``."""
    head = ["method", "kind", "n", "err", "mean", "p50", "p95", "p99", "miss", "Δφ mean", "Lip med"]
    rows, failed = [], []
    for name, m in summary["methods"].items():
        if m.get("fit_error"):
            rows.append([name, m.get("kind", "?"), "0", "-", "-", "-", "-", "-", "-", "-", "-"])
            failed.append(f"{name}: failed to fit: {m['fit_error']}")
            continue
        lat = m["latency_s"]
        sm = m.get("smoothness", {})
        rows.append([name, m["kind"], str(m["n"]), str(m["errors"]), _fmt_s(lat["mean"]), _fmt_s(lat["p50"]),
                     _fmt_s(lat["p95"]), _fmt_s(lat["p99"]), _pct(m["deadline_miss_rate"]),
                     _fmt_num(sm.get("mean_abs_change")), _fmt_num(sm.get("lipschitz_median"))])
        if m.get("errors") and m.get("first_error"):
            what = "failed on every step" if m.get("failed") else f"failed on {m['errors']} step(s)"
            failed.append(f"{name}: {what}; first error: {m['first_error']}")
    lines = [f"{summary['env']}: {summary['episodes']} episode(s), {summary['steps']} steps, "
             f"control period {summary['control_period_s'] * 1e3:.0f} ms"]
    lines += _table_lines(head, rows, right=[False, False] + [True] * 9)
    extra = []
    for name, m in summary["methods"].items():
        fid = m.get("fidelity")
        if fid:
            outs = ", ".join(f"{o} MAE {v['mae']:.3g} ({v['mae_pct']:.2f} % of range)" for o, v in fid["outputs"].items())
            extra.append(f"{name} tree on held-out states: {outs}; {fid['leaves']} leaves, depth {fid['min_depth']}-{fid['max_depth']}")
        trust = trust_line(name, m)
        if trust:
            extra.append(trust)
        if m.get("kind") == "counterfactual" and "validity_rate" in m:
            extra.append(f"{name}: {counterfactual_rates(m)}, leaves searched {_fmt_num(m.get('leaves_searched'))}")
    ac = summary.get("action_change")
    if ac and not math.isnan(ac.get("mean_abs_change", float("nan"))):
        extra.append(f"agent action change per step: {100 * ac['mean_abs_change']:.1f} % of range on average ("
                     + ", ".join(f"{k} {100 * v:.1f} %" for k, v in ac["per_action"].items())
                     + ") - read Δφ next to it")
    lines += [""] + extra if extra else []
    if failed:
        lines += [""] + [f"error: {f}" for f in failed]
    lines.append("Δφ mean: mean L1 change of normalised attributions per step; Lip med: median ‖Δφ‖/‖Δstate‖; "
                 "miss: latency over the control period")
    lines += faithfulness_lines(summary)
    return "\n".join(lines)


def _fmt_g(v: Any) -> str:
    if not isinstance(v, (int, float)) or isinstance(v, bool) or math.isnan(v):
        return "-"
    return f"{v:.3f}" if abs(v) >= 0.01 or v == 0 else f"{v:.1e}"


def faithfulness_lines(summary: dict[str, Any]) -> list[str]:
    """The second block of ``xaiframe compare``: per attribution method latency, smoothness and faithfulness.

    Empty when the run measured no metrics (``--metrics none``, or an older run)."""
    info = summary.get("metrics")
    if not isinstance(info, dict) or info.get("level") not in ("fast", "full"):
        return []
    head = ["method", "p50", "Δφ mean", "corr", "infid", "infid~", "del", "maxsens", "track", "still"]
    rows = []
    for name, m in summary.get("methods", {}).items():
        f = m.get("faithfulness")
        if m.get("kind") != "attribution" or not isinstance(f, dict):
            continue
        a = m.get("action_smoothness") if isinstance(m.get("action_smoothness"), dict) else {}
        sm = m.get("smoothness") if isinstance(m.get("smoothness"), dict) else {}
        rows.append([name, _fmt_s((m.get("latency_s") or {}).get("p50")), _fmt_num(sm.get("mean_abs_change")),
                     _fmt_num(f.get("correlation")), _fmt_g(f.get("infidelity")), _fmt_num(f.get("infidelity_scaled")),
                     _fmt_num(f.get("deletion_auc")), _fmt_num(f.get("max_sensitivity")),
                     _fmt_num(a.get("tracking")), _fmt_num(a.get("still_change"))])
    if not rows:
        return []
    every = info.get("every", 1)
    which = "every step" if every == 1 else f"every {every} steps"
    ev = info.get("evaluations_per_step")
    rows_txt = f"{ev:.0f}" if isinstance(ev, (int, float)) and not math.isnan(ev) else "-"
    lines = ["", f"faithfulness on the black box ({info['level']}, {which}: {info.get('steps', 0)} steps), "
                 f"after the timed explanations"]
    lines += _table_lines(head, rows, right=[False] + [True] * 9)
    lines.append(f"metrics cost per measured step: {rows_txt} black-box rows, {_fmt_s(info.get('seconds_per_step'))}"
                 f" (all methods together)")
    lines.append("corr: faithfulness correlation (-1..1, higher better); infid: infidelity / range² (0 = exact);")
    lines.append("infid~: scale-free infidelity (0..1, lower better); del: deletion area (-1..1, higher better);")
    lines.append("maxsens: max-sensitivity (--metrics full; lower = more robust); track: corr(Δφ, Δaction)")
    lines.append("(higher = follows the action); still: Δφ where the action moved < 1 % of range (lower better)")
    return lines


def _metrics_config(level: str, items: Sequence[str] | None):
    """``--metrics`` plus ``--metrics-set P=V`` as a level name or a checked ``FaithfulnessConfig``."""
    if not items:
        return level
    if level == "none":
        raise UsageError("--metrics-set given with --metrics none: no metrics are measured")
    import dataclasses

    from .faithfulness import FaithfulnessConfig

    fields = [f.name for f in dataclasses.fields(FaithfulnessConfig) if f.name != "level"]
    params: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in fields:
            raise UsageError(f"--metrics-set expects PARAM=VALUE with PARAM one of {', '.join(fields)}, got {item!r}")
        if key in params:
            raise UsageError(f"--metrics-set gives {key} twice")
        params[key] = parse_set_value(value)
    try:
        return FaithfulnessConfig(level=level, **params)
    except (TypeError, ValueError) as exc:
        raise UsageError(f"--metrics-set: {exc}") from None


def _failed_methods(summary: dict[str, Any]) -> list[str]:
    """Methods that failed to fit, or failed on every step of a run that had steps."""
    out = []
    for name, m in summary.get("methods", {}).items():
        if m.get("fit_error") or m.get("failed") or (summary.get("steps") and m.get("n") == 0):
            out.append(name)
    return out


def seed_list(text: str) -> list[int]:
    """argparse type of ``--seeds``: ``A-B`` (both included) or a comma list of seeds and ranges, e.g. ``0-4,10``;
    distinct seeds, 0 to ``MAX_SEED``, at most ``MAX_EPISODES`` of them."""
    from .limits import MAX_EPISODES, MAX_SEED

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


def _run_explainers(args: argparse.Namespace, spec) -> list[str]:
    """``--explainers`` (default: every installed one), each a known explainer, for an environment with an agent."""
    from .plugins import explainers as installed

    if spec.load_agent is None:
        raise UsageError(f"environment {spec.name!r} ships no agent to explain")
    names = args.explainers or sorted(installed())
    if not names:
        raise UsageError("no explainers installed (check XAIFRAME_PLUGINS / XAIFRAME_DISABLE_PLUGIN_AUTOLOAD)")
    for n in names:
        _explainer_class(n)
    return names


def _run_folder(args: argparse.Namespace, spec) -> Path:
    """The run's ``--out`` (default ``runs/ENV-TIMESTAMP``), checked writable; plugin warnings printed."""
    from .plugins import plugin_errors
    from .runner import default_out_dir

    if args.out is not None:
        check_not_in_package(args.out, False)
    out = writable_dir(Path(args.out) if args.out else default_out_dir(spec.name), "run folder")
    for e in plugin_errors():
        print(f"warning: {e}", file=sys.stderr)
    return out


def _own_agent_extra(args: argparse.Namespace) -> dict[str, Any] | None:
    """``run.json``'s ``own_agent`` for a run on ``--gym-id``/``--agent``, else ``None``."""
    return {"own_agent": args.own_agent_meta} if args.own_agent_meta else None


def _finish_run(args: argparse.Namespace, summary: dict[str, Any], run_dir: Path, table: str) -> int:
    """Print the table and where the run is; exit code 3 when an explainer failed; ``--report`` if asked."""
    print(table)
    print(f"\nrecords and summary.json in {run_dir}")
    code = EXIT_OK
    lost = summary.get("failed_episodes") or []
    if lost:  # a fanned-out run's episodes that failed; the others are written
        first = lost[0]
        print(f"xaiframe: {len(lost)} episode(s) failed ({', '.join(str(e['episode']) for e in lost[:10])}"
              f"{', ...' if len(lost) > 10 else ''}); first: episode {first['episode']} (seed {first['seed']}): "
              f"{first['error']} (the other episodes are written; exit code {EXIT_PLUGIN_FAILED})", file=sys.stderr)
        code = EXIT_PLUGIN_FAILED
    failed = _failed_methods(summary)
    if failed:
        print(f"xaiframe: {len(failed)} explainer(s) failed: {', '.join(failed)} (the others finished; exit code "
              f"{EXIT_PLUGIN_FAILED})", file=sys.stderr)
        code = EXIT_PLUGIN_FAILED
    if getattr(args, "report", False):
        rc = _run_plugin_command("report", [str(run_dir)] + (["--no-progress"] if args.no_progress else []))
        code = code or rc
    return code


def cmd_compare(args: argparse.Namespace) -> int:
    from .runner import compare

    if args.seeds is not None and (args.seed is not None or args.episodes is not None):
        raise UsageError("--seeds replaces --seed and --episodes (one episode per seed; the first seed also seeds "
                         "the explainers): give --seeds alone, or --seed/--episodes")
    seed = args.seeds[0] if args.seeds is not None else (0 if args.seed is None else args.seed)
    episodes = 1 if args.episodes is None else args.episodes
    # episodes as backend tasks (xaiframe.distributed.episodes) with --seeds or any backend option
    fan_out = args.seeds is not None or args.backend != "local" or args.address is not None or \
        args.workers is not None
    spec = _env_spec(args)
    names = _run_explainers(args, spec)
    fallback = getattr(args, "fallback", None)
    built = list(names)
    if fallback is not None:
        tags = _explainer_class(fallback).tags
        if tags.kind != "attribution" or tags.surrogate:
            raise UsageError(f"--fallback {fallback}: the fallback must be an attribution method that explains the "
                             f"agent directly, not a {'surrogate' if tags.surrogate else tags.kind} method "
                             f"(e.g. --fallback shap_kernel)")
        if not any(_explainer_class(n).tags.surrogate for n in names):
            raise UsageError(f"--fallback {fallback}: no explainer of the comparison is a surrogate (lmt, cfe), so "
                             f"no step can be untrusted; add one to --explainers")
        if fallback not in built:
            built.append(fallback)
    sets = _parse_sets(args.set)
    _check_set_names(sets, built)
    _apply_tree(sets, args.tree, names)
    domain = spec.make_env()  # names inside parameters (OFS groups, targets) checked against it
    for n in built:  # every typed parameter checked before any work (compare() builds them again the same way)
        _make_explainer(spec, n, sets.get(n, {}), seed=seed, domain=domain)
    metrics = _metrics_config(getattr(args, "metrics", "fast"), getattr(args, "metrics_set", None))
    with contextlib.ExitStack() as stack:
        backend = None  # the in-process runner, every row streamed as it is produced
        if fan_out:  # opened before the run folder: a bad --workers/--address leaves nothing behind
            from .distributed import open_backend

            backend = stack.enter_context(open_backend(args.backend, address=args.address, workers=args.workers))
        out = _run_folder(args, spec)
        try:
            summary, run_dir = compare(
                spec.name, names, params=sets, episodes=episodes, max_steps=args.steps, seed=seed, out_dir=out,
                fit_episodes=args.fit_episodes, progress=not args.no_progress, overwrite=args.overwrite,
                trust_threshold=getattr(args, "trust_threshold", 5.0) / 100.0, fallback=fallback, metrics=metrics,
                metrics_every=getattr(args, "metrics_every", 1), extra_meta=_own_agent_extra(args),
                episode_seeds=args.seeds, backend=backend)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    return _finish_run(args, summary, run_dir, format_table(summary))


def _ms(v: Any) -> str:
    return "-" if not isinstance(v, (int, float)) or isinstance(v, bool) or math.isnan(v) else f"{v * 1e3:.2f}"


def format_live_table(summary: dict[str, Any]) -> str:
    """The table printed by ``xaiframe live``: per method coverage, staleness and misses; the loop with and without
    the explainers."""
    live = summary.get("live") if isinstance(summary.get("live"), dict) else {}
    period = live.get("period_s")
    loop = live.get("loop") if isinstance(live.get("loop"), dict) else {}
    speed = live.get("speed", loop.get("speed"))
    head = ["method", "coverage", "stale p50", "p95", "max", "miss", "skipped", "restarts", "budget", "met"]
    rows, failed = [], []
    for name, m in summary.get("methods", {}).items():
        if m.get("fit_error"):
            rows.append([name, "-", "-", "-", "-", "-", "-", "-", "-", "-"])
            failed.append(f"{name}: failed to fit: {m['fit_error']}")
            continue
        lv = m.get("live") if isinstance(m.get("live"), dict) else {}
        st = lv.get("staleness_s") if isinstance(lv.get("staleness_s"), dict) else {}
        b = lv.get("budget") if isinstance(lv.get("budget"), dict) else {}
        rows.append([name, _pct(lv.get("coverage")), _ms(st.get("p50")), _ms(st.get("p95")), _ms(st.get("max")),
                     _pct(lv.get("deadline_miss_rate")), str(lv.get("skipped", "-")), str(lv.get("restarts", "-")),
                     _ms(b.get("time_budget_s")) if b else "-", _pct(b.get("met_rate")) if b else "-"])
        if m.get("errors") and m.get("first_error"):
            failed.append(f"{name}: failed on {m['errors']} explained step(s); first error: {m['first_error']}")
    per = f"{period * 1e3:.3g} ms" if isinstance(period, (int, float)) else "?"
    sp = f"{speed:g}" if isinstance(speed, (int, float)) else "?"
    lines = [f"{summary.get('env')} live: {summary.get('steps', 0)} steps in {summary.get('episodes', 0)} episode(s), "
             f"speed {sp} (period {per}), {live.get('nproc', '?')} CPU(s), "
             f"{live.get('threads_per_worker', '?')} thread(s) per worker"]
    lines += _table_lines(head, rows, right=[False] + [True] * 9)
    lines.append("coverage: share of the steps explained; stale: explanation end - state time (ms); miss: share of "
                 "explanations staler than one period; budget: time_budget_s (ms) and the share that met it")
    lrows = []
    for phase, label in (("baseline", "loop alone"), ("attached", "explainers attached")):
        ph = loop.get(phase)
        if not isinstance(ph, dict):
            continue
        pe = ph.get("period_error_s") if isinstance(ph.get("period_error_s"), dict) else {}
        la = ph.get("lateness_s") if isinstance(ph.get("lateness_s"), dict) else {}
        lrows.append([label, str(ph.get("ticks", "-")), _ms(pe.get("p50")), _ms(pe.get("p99")), _ms(pe.get("max")),
                      _ms(la.get("p99")), str(ph.get("overruns", "-"))])
    if lrows:
        lines += ["", "control loop (ms)"]
        lines += _table_lines(["phase", "ticks", "period err p50", "p99", "max", "late p99", "overruns"], lrows,
                              right=[False] + [True] * 6)
        b, a = loop.get("baseline"), loop.get("attached")
        if isinstance(b, dict) and isinstance(a, dict):
            try:
                d = a["period_error_s"]["p99"] - b["period_error_s"]["p99"]
                lines.append(f"period error p99 with the explainers minus without: {d * 1e3:+.2f} ms")
            except (KeyError, TypeError):
                pass
        else:
            lines.append("(no baseline: --baseline-seconds S measures the loop alone first)")
    if loop.get("interrupted"):
        lines.append("the loop was interrupted; the figures cover the steps before")
    if failed:
        lines += [""] + [f"error: {f}" for f in failed]
    return "\n".join(lines)


def cmd_live(args: argparse.Namespace) -> int:
    from .live.loop import LiveFitError, run_live

    spec = _env_spec(args)
    names = _run_explainers(args, spec)  # --explainers itself refuses a name given twice
    sets = _parse_sets(args.set)
    _check_set_names(sets, names, "live run")
    _apply_tree(sets, args.tree, names)
    domain = spec.make_env()
    for n in names:  # every typed parameter checked before any work (run_live builds them again the same way)
        _make_explainer(spec, n, sets.get(n, {}), seed=args.seed, domain=domain)
    out = _run_folder(args, spec)
    duration = args.duration if args.episodes is None else None
    from .server.commands import start_for_live

    try:
        page = start_for_live(out, args)  # prints the URL; None without --serve
    except (ValueError, OSError) as exc:
        raise UsageError(f"--serve: {exc}") from None
    try:
        summary, run_dir = run_live(spec, names, params=sets, speed=args.speed, episodes=args.episodes,
                                    duration_s=duration, baseline_seconds=args.baseline_seconds, out_dir=out,
                                    seed=args.seed, overwrite=args.overwrite, progress=not args.no_progress,
                                    trust_threshold=args.trust_threshold / 100.0,
                                    threads_per_worker=args.threads_per_worker, fit_episodes=args.fit_episodes,
                                    agent_threads=args.threads, loop_cpu=args.loop_cpu,
                                    extra_meta=_own_agent_extra(args))
    except LiveFitError as exc:
        print(f"xaiframe: error: {exc}", file=sys.stderr)
        return EXIT_PLUGIN_FAILED
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    finally:
        if page is not None:
            page.stop()
    return _finish_run(args, summary, run_dir, format_live_table(summary))


def _warn_out_of_range(x: np.ndarray, env) -> None:
    lo, hi = np.asarray(env.state_low, dtype=np.float64), np.asarray(env.state_high, dtype=np.float64)
    out = [f"{f}={v:.4g} (valid {a:.4g} … {b:.4g})" for f, v, a, b in zip(env.feature_names, x, lo, hi)
           if not a <= v <= b]
    if out:
        print("warning: the state lies outside the environment's valid state ranges (explanations there rest on "
              "extrapolation): " + ", ".join(out), file=sys.stderr)


def _run_reload_params(run_dir: Path, meta: dict[str, Any], method: str) -> dict[str, Any]:
    """Constructor parameters that reload ``method``'s fitted state saved in the run folder (paths resolved)."""
    info = meta.get("methods", {}).get(method) or {}
    saved = info.get("reload_params")
    if not isinstance(saved, dict):
        return {}
    out: dict[str, Any] = {}
    for k, v in saved.items():
        if isinstance(v, str) and k.endswith("_path"):
            p = (run_dir / v).resolve()
            if run_dir.resolve() not in p.parents:
                raise UsageError(f"{run_dir}/run.json: reload_params.{k} points outside the run folder ({v!r})")
            readable_file(p, f"saved {method} model")
            v = str(p)
        out[k] = v
    return out


def _state_from_run(args: argparse.Namespace) -> tuple[Path, dict[str, Any], np.ndarray]:
    from .records import RunFolderError, read_run

    run_dir = Path(args.run)
    try:
        meta, traj, _ = read_run(run_dir)
    except (RunFolderError, OSError) as exc:
        raise UsageError(str(exc)) from None
    if args.step is None:
        raise UsageError("--run needs --step N (the step to explain; --episode defaults to 0)")
    if args.episode is None:
        args.episode = 0
    row = traj[(traj["episode"] == args.episode) & (traj["step"] == args.step)] if len(traj) else traj
    if row.empty:
        steps = traj.loc[traj["episode"] == args.episode, "step"] if len(traj) else traj
        have = f"steps {int(steps.min())}–{int(steps.max())}" if len(steps) else "no steps"
        raise UsageError(f"{run_dir} has no step {args.step} in episode {args.episode} ({have})")
    x = row[list(meta["feature_names"])].to_numpy(dtype=np.float64)[0]
    return run_dir, meta, x


def cmd_explain(args: argparse.Namespace) -> int:
    from .explainer import FitData
    from .rollout import rollout_states

    if (args.state is None) == (args.run is None):
        raise UsageError("give either --state V1,V2,... or --run DIR --step N")
    reload: dict[str, Any] = {}
    if args.run is not None:
        run_dir, meta, x = _state_from_run(args)
        if args.env is not None and _get_env(args.env).name != meta["env"]:
            raise UsageError(f"--env {args.env} but {run_dir} is a run of {meta['env']!r}; leave --env out")
        spec = _spec_of_run(meta)
        env = spec.make_env()
        if tuple(env.feature_names) != tuple(meta["feature_names"]):
            raise UsageError(f"{run_dir} has features {meta['feature_names']}, but the installed {spec.name} "
                             f"environment has {list(env.feature_names)}")
        seed = int(meta.get("seed", 0)) if args.seed is None else args.seed
        if args.tree is None:
            reload = _run_reload_params(run_dir, meta, args.method)
    else:
        spec = _env_spec(args)
        env = spec.make_env()
        if args.step is not None or args.episode is not None:
            raise UsageError("--step and --episode go with --run DIR")
        x = np.array(parse_floats(args.state, len(env.feature_names),
                                  f"--state ({', '.join(env.feature_names)})"))
        seed = args.seed or 0
    _warn_out_of_range(x, env)
    _explainer_class(args.method)
    sets = _parse_sets(args.set)
    _check_set_names(sets, [args.method], "command")
    _apply_tree(sets, args.tree, [args.method])
    params = {**reload, **sets.get(args.method, {})}
    explainer = _make_explainer(spec, args.method, params, seed=seed, domain=env)
    agent = _load_agent(spec)
    reused = bool(params.get("tree_path"))
    if reused:
        print(f"fitting {args.method} from {'the run folder' if reload else 'the tree file'} ...", file=sys.stderr)
        traj_states = None
    else:
        print(f"fitting {args.method} ({spec.fit_episodes} agent episodes for its data) ...", file=sys.stderr)
        traj_states = rollout_states(env, agent, spec.fit_episodes, seed=seed + 100_000)
    try:
        explainer.fit(agent, FitData(domain=env, trajectory_states=traj_states, env_name=spec.name))
        expl = explainer.explain(x)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.json:
        print(json.dumps(expl.as_dict(), indent=2))
        return 0
    formatter: Callable | None = getattr(type(explainer), "format_explanation", None)
    if formatter is not None:
        print(formatter(expl, env))
        return 0
    print("state: " + ", ".join(f"{f}={v:.4g}" for f, v in zip(env.feature_names, x)))
    if expl.kind == "attribution":
        for o, row, base in zip(expl.output_names, expl.attributions, expl.base_values):
            print(f"{o} (base {base:.4g}): " + ", ".join(f"{f} {v:+.4g}" for f, v in zip(expl.feature_names, row)))
    else:
        print(json.dumps(expl.as_dict(), indent=2))
    return 0


# ------------------------------------------------------------------------- wiring
_PLUGIN_COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {}


def _run_plugin_command(name: str, argv: list[str]) -> int:
    if name not in _PLUGIN_COMMANDS:
        raise UsageError(f"the '{name}' command is not installed")
    return main([name, *argv])


def _global_options(parser: argparse.ArgumentParser, suppress: bool) -> None:
    """``--debug`` and ``--threads``: accepted before the command and after it."""
    from .limits import MAX_THREADS

    default = argparse.SUPPRESS if suppress else None
    parser.add_argument("--debug", action="store_true", default=default if suppress else False,
                        help="show the traceback of an error")
    parser.add_argument("--threads", type=count(1, MAX_THREADS), default=default if suppress else 1,
                        help=f"compute threads (torch, BLAS) of this process, 1 to {MAX_THREADS} (default 1: small "
                             "policy networks explained step by step run fastest, and steadiest, on one thread)")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .limits import MAX_EPISODES, MAX_FIT_EPISODES, MAX_SEED, MAX_STEPS, MAX_THREADS, MAX_TIMESTEPS
    from .plugins import get_plugin_manager

    parser = _Parser(prog="xaiframe", description=__doc__.splitlines()[0],
                     epilog="exit codes: 0 done; 2 bad input (one line on stderr); 3 an explainer, an episode or a "
                            "shard failed (the others finished), or with plugins/envs --strict a plugin failed to load; "
                            "1 internal error (a bug: rerun with --debug); 130/143 interrupted")
    parser.add_argument("--version", action="version", version=f"xaiframe {__version__}")
    _global_options(parser, suppress=False)
    common = _Parser(add_help=False)
    _global_options(common, suppress=True)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    from .own_agent import add_own_agent_options

    def add(name: str, help: str) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=help, description=help, parents=[common])

    seed_help = f"0 to {MAX_SEED:,}"
    strict_help = (f"exit {EXIT_PLUGIN_FAILED} when a plugin failed to load or register (the problems are warnings "
                   f"on stderr either way)")
    p = add("plugins", "list loaded plugins (explainers and environments) and those that failed to load")
    p.add_argument("--json", action="store_true",
                   help="a JSON list of rows on stdout instead of the table; an entry point that failed to load is "
                        "a row with type 'failed', its module, distribution and error")
    p.add_argument("--strict", action="store_true", help=strict_help)
    p.set_defaults(func=cmd_plugins)

    p = add("envs", "list environments")
    p.add_argument("--json", action="store_true", help="a JSON list on stdout instead of the table")
    p.add_argument("--strict", action="store_true", help=strict_help)
    p.set_defaults(func=cmd_envs)

    p = add("new-plugin", "write a new plugin distribution to start from: pyproject with the entry point, hook "
                          "module, a working explainer and/or environment skeleton, tests, README")
    p.add_argument("name", metavar="NAME", type=text("a plugin name"),
                   help="[a-z][a-z0-9_]{0,63}: the entry-point, explainer and environment name; the package is "
                        "xaiframe_NAME, the distribution xaiframe-NAME")
    p.add_argument("--explainer", action="store_true", help="an explainer skeleton (with neither flag: both)")
    p.add_argument("--environment", action="store_true", help="an environment skeleton (with neither flag: both)")
    p.add_argument("--out", type=text("a path"), default=".", metavar="DIR",
                   help="write into DIR/NAME, which must be new or empty")
    p.set_defaults(func=cmd_new_plugin)

    p = add("evaluate-agent", "run the shipped agent (or a surrogate) on seeded episodes")
    p.add_argument("--env", type=text("an environment name"), default=None,
                   help="environment name or gymnasium id of an installed environment (default: pendulum, "
                        "unless --gym-id/--agent give your own)")
    add_own_agent_options(p)
    p.add_argument("--episodes", type=count(1, MAX_EPISODES), default=20, help=f"episodes, 1 to {MAX_EPISODES:,}")
    p.add_argument("--seed", type=_seed_type(), default=1000,
                   help=f"first episode seed, {seed_help} (default 1000, not used in training)")
    p.add_argument("--driver", type=text("a driver name"),
                   default="agent", help="'agent' or a surrogate explainer name, e.g. lmt")
    p.add_argument("--tree", type=text("a tree file"), help="saved tree for --driver lmt (default: fit one)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_evaluate_agent)

    p = add("train-agent", "train the environment's PPO agent from a fixed seed")
    p.add_argument("--env", type=text("an environment name"),
                   default="pendulum", help="environment name or gymnasium id")
    p.add_argument("--seed", type=_seed_type(), default=0, help=f"training seed, {seed_help}")
    p.add_argument("--timesteps", type=count(1, MAX_TIMESTEPS), default=None,
                   help=f"environment steps to train for, 1 to {MAX_TIMESTEPS:,}, rounded up to whole PPO rollouts "
                        "(default: the recipe's own)")
    p.add_argument("--out", type=text("a path"), default="trained-agents",
                   help="folder for the weights (NAME.npz + NAME.json); the package's own agents/ folder only "
                        "with --force")
    p.add_argument("--force", action="store_true", help="allow --out inside the installed package")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train_agent)

    p = add("compare", "explain an episode with several explainers and compare them")
    p.add_argument("--env", type=text("an environment name"), default=None,
                   help="environment name or gymnasium id of an installed environment (default: pendulum, "
                        "unless --gym-id/--agent give your own)")
    add_own_agent_options(p)
    p.add_argument("--explainers", type=_names, help="comma-separated explainer names (default: all installed)")
    p.add_argument("--episodes", type=count(1, MAX_EPISODES), default=None,
                   help=f"episodes, 1 to {MAX_EPISODES:,} (default 1)")
    p.add_argument("--steps", type=count(1, MAX_STEPS), default=None,
                   help=f"at most this many steps per episode, 1 to {MAX_STEPS:,} (default: until the episode ends)")
    p.add_argument("--seed", type=_seed_type(), default=None,
                   help=f"seed of episode 0 (episode i: seed + i) and of the explainers, {seed_help} (default 0)")
    p.add_argument("--seeds", type=seed_list, default=None, metavar="SEEDS",
                   help=f"one episode per seed, instead of --seed/--episodes: A-B (both included) or a comma list "
                        f"of seeds and ranges (e.g. 0-4,10), at most {MAX_EPISODES:,} distinct seeds from 0 to "
                        f"{MAX_SEED:,}; episode i starts from the i-th seed and the first seed also seeds the "
                        f"explainers, so --seeds 0-9 is --seed 0 --episodes 10; with --backend ray the episodes "
                        f"run on Ray workers (default: --seed/--episodes)")
    p.add_argument("--out", type=text("a path"),
                   help="run folder (default runs/ENV-TIMESTAMP); must be empty or new unless --overwrite")
    p.add_argument("--overwrite", action="store_true",
                   help="clear an existing run folder given as --out first (only a folder holding an xaiframe run)")
    p.add_argument("--set", action="append", metavar="METHOD.PARAM=VALUE",
                   help="explainer constructor parameter, value as JSON or 'none' (repeatable; default: none)")
    p.add_argument("--tree", type=text("a tree file"),
                   help="saved tree for the surrogate explainers lmt and cfe (default: fit one)")
    p.add_argument("--fit-episodes", type=count(0, MAX_FIT_EPISODES), default=None,
                   help=f"agent episodes mixed into the explainers' fitting data, 0 to {MAX_FIT_EPISODES:,} "
                        "(default: the environment's)")
    p.add_argument("--report", action="store_true", help="also write report.html into the run folder")
    p.add_argument("--trust-threshold", type=bounded_float(0.0, 100.0, low_open=True), default=5.0, metavar="PCT",
                   help="a surrogate's (lmt, cfe) step is untrusted when its prediction is off the agent's action by "
                        "more than PCT %% of an action's range, in (0, 100]")
    p.add_argument("--fallback", type=text("an explainer name"), default=None, metavar="NAME",
                   help="attribution method (not a surrogate, e.g. shap_kernel) that also explains every step a "
                        "surrogate is untrusted on, into records/SURROGATE_fallback.csv (default: none)")
    p.add_argument("--metrics", choices=("none", "fast", "full"), default="fast",
                   help="faithfulness of the attribution methods, measured on the black box after each step's timed "
                        "explanations (metrics.csv): fast = correlation, infidelity, deletion (one black-box call "
                        "per step); full adds max-sensitivity (re-explains 10 perturbed states per method and step: "
                        "as slow as 10 explanations); none (default: fast)")
    p.add_argument("--metrics-every", type=count(1, MAX_STEPS), default=1, metavar="K",
                   help=f"measure the metrics on steps 0, K, 2K, ... of each episode, 1 to {MAX_STEPS:,}")
    p.add_argument("--metrics-set", action="append", metavar="PARAM=VALUE",
                   help="a metrics parameter (repeatable): n_subsets, n_perturbations, infidelity_perturbation "
                        "(removal|gaussian), infidelity_sigma, n_sensitivity, sensitivity_radius (README "
                        "'Faithfulness'; default: none)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    from .distributed import add_backend_options

    add_backend_options(p)  # --backend ray: the episodes (--seeds) fan out, the explainers are fitted here once
    p.set_defaults(func=cmd_compare)

    from .limits import DEFAULT_DURATION_S, MAX_BASELINE_S, MAX_DURATION_S, MAX_SPEED

    p = add("live", "run the agent on a wall clock with explainers beside it in their own processes (live mode)")
    p.add_argument("--env", type=text("an environment name"), default=None,
                   help="environment name or gymnasium id of an installed environment (default: pendulum, "
                        "unless --gym-id/--agent give your own)")
    add_own_agent_options(p)
    p.add_argument("--explainers", type=_names, help="comma-separated explainer names (default: all installed)")
    p.add_argument("--set", action="append", metavar="METHOD.PARAM=VALUE",
                   help="explainer constructor parameter, value as JSON or 'none' (repeatable), e.g. "
                        "shap_kernel.time_budget_s=auto: a share of the period per explanation (default: none)")
    p.add_argument("--tree", type=text("a tree file"),
                   help="saved tree for the surrogate explainers lmt and cfe (default: fit one)")
    p.add_argument("--speed", type=bounded_float(0.0, MAX_SPEED, low_open=True), default=1.0, metavar="X",
                   help=f"simulated seconds per wall-clock second, in (0, {MAX_SPEED:g}]: the loop ticks every "
                        f"control period / X (1 = real time)")
    length = p.add_mutually_exclusive_group()
    length.add_argument("--episodes", type=count(1, MAX_EPISODES), default=None,
                        help=f"run this many episodes, 1 to {MAX_EPISODES:,} (default: --duration)")
    length.add_argument("--duration", type=bounded_float(0.0, MAX_DURATION_S, low_open=True), default=None,
                        metavar="S", help=f"run for S wall-clock seconds, in (0, {MAX_DURATION_S:g}], episodes "
                                          f"restarted as they end (default {DEFAULT_DURATION_S:g} when --episodes "
                                          f"is not given)")
    p.add_argument("--baseline-seconds", type=bounded_float(0.0, MAX_BASELINE_S), default=0.0, metavar="S",
                   help=f"first run the loop alone (no explainer) for S seconds, in [0, {MAX_BASELINE_S:g}], to "
                        f"compare its period error with the explainers attached (default 0: no baseline)")
    p.add_argument("--seed", type=_seed_type(), default=0,
                   help=f"seed of episode 0 and of the explainers, {seed_help}")
    p.add_argument("--out", type=text("a path"),
                   help="run folder (default runs/ENV-TIMESTAMP); must be empty or new unless --overwrite")
    p.add_argument("--overwrite", action="store_true",
                   help="clear an existing run folder given as --out first (only a folder holding an xaiframe run)")
    p.add_argument("--trust-threshold", type=bounded_float(0.0, 100.0, low_open=True), default=5.0, metavar="PCT",
                   help="a surrogate's (lmt, cfe) step is untrusted when its prediction is off the agent's action by "
                        "more than PCT %% of an action's range, in (0, 100]")
    p.add_argument("--threads-per-worker", type=count(1, MAX_THREADS), default=1, metavar="N",
                   help=f"compute threads (torch, BLAS) of each explainer process, 1 to {MAX_THREADS}")
    p.add_argument("--loop-cpu", type=count(0, 1 << 16), default=None, metavar="CPU",
                   help="reserve this CPU for the control loop (Linux): the loop runs pinned to it, the explainer "
                        "processes on the other CPUs (default: none reserved; all share every CPU, the loop "
                        "winning by priority)")
    p.add_argument("--fit-episodes", type=count(0, MAX_FIT_EPISODES), default=None,
                   help=f"agent episodes mixed into the explainers' fitting data, 0 to {MAX_FIT_EPISODES:,} "
                        "(default: the environment's)")
    p.add_argument("--report", action="store_true", help="also write report.html into the run folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    from .server.commands import add_serve_options

    add_serve_options(p)  # --serve, --port, --open, --serve-host, --serve-token: the live page
    p.set_defaults(func=cmd_live)

    p = add("explain", "explain one state with one method")
    p.add_argument("--env", type=text("an environment name"), default=None,
                   help="environment name or gymnasium id (default: the run's with --run, else pendulum)")
    p.add_argument("--method", type=text("a method name"),
                   required=True, help="explainer name (see 'xaiframe plugins')")
    p.add_argument("--state", type=text("state values"),
                   help="comma-separated state values, one per feature (ASCII numbers); "
                                   "this or --run, no default")
    p.add_argument("--run", type=text("a run folder"),
                   help="a run folder written by 'xaiframe compare' or 'xaiframe live'; explains its --step N "
                                 "(reusing the surrogate it saved); this or --state, no default")
    p.add_argument("--step", type=count(0, MAX_STEPS), default=None, help="step to explain with --run (required there, no default)")
    p.add_argument("--episode", type=count(0, MAX_EPISODES), default=None, help="episode of --step (default 0)")
    p.add_argument("--seed", type=_seed_type(), default=None,
                   help=f"explainer seed, {seed_help} (default: the run's seed with --run, else 0)")
    p.add_argument("--set", action="append", metavar="METHOD.PARAM=VALUE",
                   help="explainer constructor parameter, value as JSON or 'none' (repeatable; default: none)")
    p.add_argument("--tree", type=text("a tree file"),
                   help="saved tree for lmt or cfe (default: the run's saved one with --run, else fit one)")
    p.add_argument("--json", action="store_true", help="the explanation as JSON on stdout")
    add_own_agent_options(p)
    p.set_defaults(func=cmd_explain)

    import importlib.util

    if importlib.util.find_spec("xaiframe.viz.commands") is not None:
        from .viz import commands as viz_commands

        p = add("report", "write a self-contained HTML report of a run folder")
        viz_commands.configure_report(p)
        p.set_defaults(func=viz_commands.run_report)
        _PLUGIN_COMMANDS["report"] = viz_commands.run_report
        p = add("animate", "render a run's episode as an animated GIF")
        viz_commands.configure_animate(p)
        p.set_defaults(func=viz_commands.run_animate)

    from .server import commands as server_commands

    p = add("view", server_commands.VIEW_HELP)
    server_commands.configure_view(p)
    p.set_defaults(func=server_commands.run_view)

    from .dataset import command as dataset_command

    p = add("explain-dataset", dataset_command.HELP)
    dataset_command.configure(p)
    p.set_defaults(func=dataset_command.run)

    def register(name: str, help: str, configure: Callable[[argparse.ArgumentParser], None],
                 run: Callable[[argparse.Namespace], int]) -> None:
        if name in sub.choices:
            print(f"warning: a plugin tried to register command {name!r} twice; ignored", file=sys.stderr)
            return
        sp = add(name, help)
        configure(sp)
        sp.set_defaults(func=run)
        _PLUGIN_COMMANDS[name] = run

    pm = get_plugin_manager()
    for impl in pm.hook.register_commands.get_hookimpls():
        try:
            impl.function(register=register)
        except Exception as exc:  # noqa: BLE001
            print(f"warning: plugin {impl.plugin_name!r} failed to register commands: {exc}", file=sys.stderr)
    return parser


def _set_threads(n: int) -> None:
    """Cap torch's and the BLAS pools' threads (see :mod:`xaiframe.threads`); torch is not imported for it."""
    from .threads import limit_threads

    limit_threads(n)


class _Terminated(KeyboardInterrupt):
    """SIGTERM, turned into an interrupt so the runner closes its files the same way as on Ctrl-C."""


def _on_sigterm(signum, frame) -> None:  # pragma: no cover - exercised through subprocess tests
    raise _Terminated()


def _one_line_warnings(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"warning: {message}".replace("\n", " "), file=sys.stderr)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def main(argv: Sequence[str] | None = None) -> int:
    """Run one ``xaiframe`` command; returns its exit code (see the epilog of ``--help``)."""
    import signal
    import threading
    import warnings

    argv = list(sys.argv[1:] if argv is None else argv)
    for stream in (sys.stdout, sys.stderr):  # an ASCII-only terminal gets '?' for 'µs'/'Δφ', not a crash
        if (getattr(stream, "encoding", "") or "").lower().replace("-", "") not in ("utf8", "utf_8"):
            try:
                stream.reconfigure(errors="replace")
            except (AttributeError, ValueError, OSError):
                pass
    debug = "--debug" in argv or bool(os.environ.get("XAIFRAME_DEBUG"))
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _on_sigterm)
    old_showwarning, old_filters = warnings.showwarning, list(warnings.filters)
    if not debug:
        warnings.showwarning = _one_line_warnings
        warnings.filterwarnings("once", category=UserWarning)  # two readers of one truncated file: said once
    try:
        from .plugins import get_plugin_manager

        try:  # XAIFRAME_PLUGINS naming a plugin that is not installed: bad input, said in one line
            get_plugin_manager()
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        parser = build_parser()
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help(sys.stderr)
            print("xaiframe: error: give a command (listed above)", file=sys.stderr)
            return EXIT_USAGE
        _set_threads(args.threads)
        return int(args.func(args) or 0)
    except UsageError as exc:
        if debug:
            raise
        msg = _one_line(exc)
        print(msg if msg.startswith("xaiframe") else f"xaiframe: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as exc:
        what = "terminated" if isinstance(exc, _Terminated) else "interrupted"
        print(f"xaiframe: {what} (everything already written is kept)", file=sys.stderr)
        return 143 if isinstance(exc, _Terminated) else 130
    except BrokenPipeError:  # `xaiframe ... | head`: the reader left; say nothing more
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return 141
    except OSError as exc:  # disk full, a folder that vanished, ...: the environment's fault, said in one line
        if debug:
            raise
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        print(f"xaiframe: error: {_one_line(exc) if not exc.strerror else exc.strerror}{where}", file=sys.stderr)
        return EXIT_USAGE
    except Exception as exc:  # noqa: BLE001 - a bug: one line and the way to the traceback
        if debug:
            raise
        print(f"xaiframe: internal error: {type(exc).__name__}: {_one_line(exc)[:300]} (a bug; rerun with --debug "
              f"for the traceback)", file=sys.stderr)
        return EXIT_INTERNAL
    finally:
        warnings.showwarning = old_showwarning
        warnings.filters[:] = old_filters


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
