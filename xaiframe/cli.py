"""The ``xaiframe`` command line: list plugins and environments, evaluate and train agents, compare explainers.

Bad input (unknown names, bad numbers, unwritable folders) is reported as one
line on stderr with exit code 2, never a traceback; ``--debug`` shows it.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .cli_errors import UsageError

__all__ = ["main", "build_parser", "positive_int"]


# --------------------------------------------------------------------- parsing helpers
class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        raise UsageError(f"{self.prog}: {message}")


def positive_int(text: str) -> int:
    """argparse type for counts; plugin commands use it too."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def _names(text: str) -> list[str]:
    names = [s.strip() for s in text.split(",") if s.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected a comma-separated list of names")
    return names


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _parse_sets(items: Sequence[str] | None) -> dict[str, dict[str, Any]]:
    """``["lmt.max_leaves=64", ...]`` -> ``{"lmt": {"max_leaves": 64}}`` (values parsed as JSON when they are)."""
    out: dict[str, dict[str, Any]] = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        method, dot, param = key.partition(".")
        if not sep or not dot or not method or not param:
            raise UsageError(f"--set expects METHOD.PARAM=VALUE, got {item!r}")
        out.setdefault(method.strip(), {})[param.strip()] = _parse_value(value)
    return out


def _writable_dir(path: Path) -> Path:
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".xaiframe-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"cannot write to output folder {path}: {exc.strerror or exc}") from None
    return path


def _get_env(name: str):
    from .plugins import UnknownPluginError, get_environment

    try:
        return get_environment(name)
    except UnknownPluginError as exc:
        raise UsageError(str(exc)) from None


def _explainer_class(name: str):
    from .plugins import UnknownPluginError, get_explainer

    try:
        return get_explainer(name)
    except UnknownPluginError as exc:
        raise UsageError(str(exc)) from None


def _make_explainer(spec, name: str, params: dict[str, Any]):
    cls = _explainer_class(name)
    kwargs = {**spec.explainer_defaults.get(name, {}), **params}
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise UsageError(f"bad parameters for explainer {name!r}: {exc}") from None


def _apply_tree(sets: dict[str, dict[str, Any]], tree: str | None, methods: Sequence[str]) -> None:
    """``--tree PATH`` sets ``tree_path`` of every surrogate explainer in the comparison that accepts it."""
    if tree is None:
        return
    if not Path(tree).is_file():
        raise UsageError(f"tree file {tree} not found")
    used = False
    for m in methods:
        cls = _explainer_class(m)
        if "tree_path" in cls._param_names():
            sets.setdefault(m, {}).setdefault("tree_path", str(tree))
            used = True
    if not used:
        raise UsageError("--tree was given but no explainer in the comparison takes a tree (lmt, cfe)")


# ------------------------------------------------------------------------ commands
def cmd_plugins(args: argparse.Namespace) -> int:
    from .plugins import environments, explainers, plugin_errors

    rows = [
        {"name": i.name, "type": i.type, "kind": i.kind, "plugin": i.plugin, "distribution": i.distribution,
         "version": i.version, "class": f"{i.obj.__module__}.{i.obj.__qualname__}" if i.type == "explainer" else None}
        for i in list(explainers().values()) + list(environments().values())
    ]
    errors = plugin_errors()
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        print(f"{'name':<16}{'type':<13}{'kind':<16}{'provided by':<30}")
        for r in rows:
            print(f"{r['name']:<16}{r['type']:<13}{r['kind']:<16}{(r['distribution'] or '?') + ' (' + r['plugin'] + ')':<30}")
    for e in errors:
        print(f"warning: {e}", file=sys.stderr)
    return 0


def cmd_envs(args: argparse.Namespace) -> int:
    from .plugins import environments

    envs = environments()
    if args.json:
        print(json.dumps([{"name": n, "gym_id": i.obj.gym_id, "description": i.obj.description,
                           "agent": i.obj.agent_description, "plugin": i.plugin} for n, i in envs.items()], indent=2))
        return 0
    for n, i in envs.items():
        print(f"{n:<12}{i.obj.gym_id or '':<24}{i.obj.description}")
    return 0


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
        if not Path(tree).is_file():
            raise UsageError(f"tree file {tree} not found")
        params["tree_path"] = tree
    explainer = _make_explainer(spec, driver, params)
    if not explainer.tags.surrogate or not hasattr(explainer, "surrogate_black_box"):
        raise UsageError(f"--driver {driver}: that explainer has no surrogate model that could drive the system")
    print(f"fitting {driver} to drive the system ...", file=sys.stderr)
    traj = None if tree else rollout_states(env, agent, spec.fit_episodes, seed=seed + 100_000)
    explainer.fit(agent, FitData(domain=env, trajectory_states=traj, env_name=spec.name))
    return explainer.surrogate_black_box()


def cmd_evaluate_agent(args: argparse.Namespace) -> int:
    from tqdm.auto import tqdm

    from .rollout import run_episode

    spec = _get_env(args.env)
    if spec.load_agent is None:
        raise UsageError(f"environment {spec.name!r} ships no agent")
    env = spec.make_env()
    agent = spec.load_agent()
    driver = _driver_black_box(spec, env, agent, args.driver, args.tree, args.seed)
    returns, lengths, extra_rows = [], [], []
    for i in tqdm(range(args.episodes), desc=f"evaluating {args.driver} on {spec.name}", file=sys.stderr,
                  disable=args.no_progress, leave=False):
        ep = run_episode(env, driver, seed=args.seed + i)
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
        for k, v in result.items():
            print(f"{k:<16}{v:.4g}" if isinstance(v, float) else f"{k:<16}{v}")
    return 0


def cmd_train_agent(args: argparse.Namespace) -> int:
    spec = _get_env(args.env)
    if spec.train_agent is None:
        raise UsageError(f"environment {spec.name!r} has no training recipe")
    out = _writable_dir(Path(args.out)) if args.out else None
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


def format_table(summary: dict[str, Any]) -> str:
    """The comparison table printed by ``xaiframe compare``."""
    head = (f"{'method':<13}{'kind':<15}{'n':>5}{'err':>5}{'mean':>10}{'p50':>10}{'p95':>10}{'p99':>10}"
            f"{'miss':>7}{'Δφ mean':>9}{'Lip med':>9}")
    lines = [f"{summary['env']}: {summary['episodes']} episode(s), {summary['steps']} steps, "
             f"control period {summary['control_period_s'] * 1e3:.0f} ms", head, "-" * len(head)]
    for name, m in summary["methods"].items():
        if m.get("fit_error"):
            lines.append(f"{name:<13}{m['kind']:<15}  failed to fit: {m['fit_error']}")
            continue
        lat = m["latency_s"]
        sm = m.get("smoothness", {})
        miss = m["deadline_miss_rate"]
        lines.append(
            f"{name:<13}{m['kind']:<15}{m['n']:>5}{m['errors']:>5}{_fmt_s(lat['mean']):>10}{_fmt_s(lat['p50']):>10}"
            f"{_fmt_s(lat['p95']):>10}{_fmt_s(lat['p99']):>10}{'-' if math.isnan(miss) else f'{miss:.0%}':>7}"
            f"{_fmt_num(sm.get('mean_abs_change')):>9}{_fmt_num(sm.get('lipschitz_median')):>9}"
        )
    extra = []
    for name, m in summary["methods"].items():
        fid = m.get("fidelity")
        if fid:
            outs = ", ".join(f"{o} MAE {v['mae']:.3g} ({v['mae_pct']:.2f} % of range)" for o, v in fid["outputs"].items())
            extra.append(f"{name} fidelity: {outs}; {fid['leaves']} leaves, depth {fid['min_depth']}-{fid['max_depth']}")
        if m.get("kind") == "counterfactual" and "validity_rate" in m:
            extra.append(f"{name}: valid {m['validity_rate']:.0%}, feasible {m.get('feasibility_rate', float('nan')):.0%}, "
                         f"leaves searched {m.get('leaves_searched', float('nan')):.1f}")
    ac = summary.get("action_change")
    if ac and not math.isnan(ac.get("mean_abs_change", float("nan"))):
        extra.append(f"agent action change per step: {100 * ac['mean_abs_change']:.1f} % of range on average ("
                     + ", ".join(f"{k} {100 * v:.1f} %" for k, v in ac["per_action"].items())
                     + ") - read Δφ next to it")
    lines += [""] + extra if extra else []
    lines.append("Δφ mean: mean L1 change of normalised attributions per step; Lip med: median ‖Δφ‖/‖Δstate‖; "
                 "miss: latency over the control period")
    return "\n".join(lines)


def cmd_compare(args: argparse.Namespace) -> int:
    from .plugins import explainers as installed, plugin_errors
    from .runner import compare, default_out_dir

    spec = _get_env(args.env)
    names = args.explainers or sorted(installed())
    if not names:
        raise UsageError("no explainers installed (check XAIFRAME_PLUGINS / XAIFRAME_DISABLE_PLUGIN_AUTOLOAD)")
    for n in names:
        _explainer_class(n)
    sets = _parse_sets(args.set)
    unknown = set(sets) - set(names)
    if unknown:
        raise UsageError(f"--set names explainers not in the comparison: {', '.join(sorted(unknown))}")
    _apply_tree(sets, args.tree, names)
    out = _writable_dir(Path(args.out) if args.out else default_out_dir(spec.name))
    for e in plugin_errors():
        print(f"warning: {e}", file=sys.stderr)
    try:
        summary, run_dir = compare(spec.name, names, params=sets, episodes=args.episodes, max_steps=args.steps,
                                   seed=args.seed, out_dir=out, fit_episodes=args.fit_episodes,
                                   progress=not args.no_progress)
    except (TypeError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    print(format_table(summary))
    print(f"\nrecords and summary.json in {run_dir}")
    if getattr(args, "report", False):
        return _run_plugin_command("report", [str(run_dir)])
    return 0


def _parse_state(text: str, n: int) -> np.ndarray:
    try:
        vals = [float(v) for v in text.replace(" ", ",").split(",") if v]
    except ValueError:
        raise UsageError(f"--state must be {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n:
        raise UsageError(f"--state must have {n} values, got {len(vals)}")
    return np.array(vals)


def cmd_explain(args: argparse.Namespace) -> int:
    from .explainer import FitData
    from .rollout import rollout_states

    spec = _get_env(args.env)
    env = spec.make_env()
    agent = spec.load_agent()
    if (args.state is None) == (args.run is None):
        raise UsageError("give either --state V1,V2,... or --run DIR --step N")
    if args.state is not None:
        x = _parse_state(args.state, len(env.feature_names))
    else:
        import pandas as pd

        path = Path(args.run) / "trajectory.csv"
        if not path.is_file():
            raise UsageError(f"{args.run} has no trajectory.csv (is it a run folder?)")
        traj = pd.read_csv(path)
        row = traj[(traj["episode"] == args.episode) & (traj["step"] == args.step)]
        if row.empty:
            raise UsageError(f"{args.run} has no step {args.step} in episode {args.episode}")
        x = row[list(env.feature_names)].to_numpy(dtype=np.float64)[0]
    sets = _parse_sets(args.set)
    _apply_tree(sets, args.tree, [args.method])
    explainer = _make_explainer(spec, args.method, sets.get(args.method, {}))
    print(f"fitting {args.method} ...", file=sys.stderr)
    traj_states = rollout_states(env, agent, spec.fit_episodes, seed=args.seed + 100_000)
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
    print(f"state: " + ", ".join(f"{f}={v:.4g}" for f, v in zip(env.feature_names, x)))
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


def build_parser() -> argparse.ArgumentParser:
    from .plugins import get_plugin_manager

    parser = _Parser(prog="xaiframe", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    parser.add_argument("--threads", type=positive_int, default=1,
                        help="torch intra-op threads for the agent (default 1: small policy networks explained "
                             "step by step run fastest, and steadiest, on one thread)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    p = sub.add_parser("plugins", help="list loaded plugins (explainers and environments)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_plugins)

    p = sub.add_parser("envs", help="list environments")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_envs)

    p = sub.add_parser("evaluate-agent", help="run the shipped agent (or a surrogate) on seeded episodes")
    p.add_argument("--env", default="pendulum")
    p.add_argument("--episodes", type=positive_int, default=20)
    p.add_argument("--seed", type=_int, default=1000, help="first episode seed (default 1000, not used in training)")
    p.add_argument("--driver", default="agent", help="'agent' or a surrogate explainer name, e.g. lmt")
    p.add_argument("--tree", help="saved tree for --driver lmt")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_evaluate_agent)

    p = sub.add_parser("train-agent", help="train the environment's PPO agent from a fixed seed")
    p.add_argument("--env", default="pendulum")
    p.add_argument("--seed", type=_int, default=0)
    p.add_argument("--timesteps", type=positive_int, default=None, help="default: the recipe's own")
    p.add_argument("--out", help="folder for the weights (default: the package's agents/ folder)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_train_agent)

    p = sub.add_parser("compare", help="explain an episode with several explainers and compare them")
    p.add_argument("--env", default="pendulum")
    p.add_argument("--explainers", type=_names, help="comma-separated (default: all installed)")
    p.add_argument("--episodes", type=positive_int, default=1)
    p.add_argument("--steps", type=positive_int, default=None, help="at most this many steps per episode")
    p.add_argument("--seed", type=_int, default=0)
    p.add_argument("--out", help="run folder (default runs/ENV-TIMESTAMP)")
    p.add_argument("--set", action="append", metavar="METHOD.PARAM=VALUE", help="explainer parameter (repeatable)")
    p.add_argument("--tree", help="saved tree for the surrogate explainers (lmt, cfe)")
    p.add_argument("--fit-episodes", type=positive_int, default=None,
                   help="agent episodes mixed into the explainers' fitting data (default: the environment's)")
    p.add_argument("--report", action="store_true", help="also write report.html into the run folder")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("explain", help="explain one state with one method")
    p.add_argument("--env", default="pendulum")
    p.add_argument("--method", required=True)
    p.add_argument("--state", help="comma-separated state values")
    p.add_argument("--run", help="a run folder, with --step (and --episode)")
    p.add_argument("--step", type=_int, default=0)
    p.add_argument("--episode", type=_int, default=0)
    p.add_argument("--seed", type=_int, default=0)
    p.add_argument("--set", action="append", metavar="METHOD.PARAM=VALUE")
    p.add_argument("--tree", help="saved tree (lmt, cfe)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_explain)

    import importlib.util

    if importlib.util.find_spec("xaiframe.viz.commands") is not None:
        from .viz import commands as viz_commands

        p = sub.add_parser("report", help="write a self-contained HTML report of a run folder")
        viz_commands.configure_report(p)
        p.set_defaults(func=viz_commands.run_report)
        _PLUGIN_COMMANDS["report"] = viz_commands.run_report
        p = sub.add_parser("animate", help="render a run's episode as an animated GIF")
        viz_commands.configure_animate(p)
        p.set_defaults(func=viz_commands.run_animate)

    def register(name: str, help: str, configure: Callable[[argparse.ArgumentParser], None],
                 run: Callable[[argparse.Namespace], int]) -> None:
        if name in sub.choices:
            print(f"warning: a plugin tried to register command {name!r} twice; ignored", file=sys.stderr)
            return
        sp = sub.add_parser(name, help=help)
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
    """Pin torch's intra-op threads; with 2 threads on a loaded 2-core machine a 2x64 policy ran 30x slower."""
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a dependency, but the core does not need it
        return
    torch.set_num_threads(n)


class _Terminated(KeyboardInterrupt):
    """SIGTERM, turned into an interrupt so the runner closes its files the same way as on Ctrl-C."""


def _on_sigterm(signum, frame) -> None:  # pragma: no cover - exercised through subprocess tests
    raise _Terminated()


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _on_sigterm)
    debug = "--debug" in argv or os.environ.get("XAIFRAME_DEBUG")
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        _set_threads(args.threads)
        return int(args.func(args) or 0)
    except UsageError as exc:
        if debug:
            raise
        msg = str(exc)
        print(msg if msg.startswith("xaiframe") else f"xaiframe: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        what = "terminated" if isinstance(exc, _Terminated) else "interrupted"
        print(f"xaiframe: {what} (records written so far are kept)", file=sys.stderr)
        return 143 if isinstance(exc, _Terminated) else 130


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
