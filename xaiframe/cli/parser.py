"""The argparse tree of ``xaiframe``: every command's options, with one-line errors (exit code 2).

Each command is named by its function's import path (``module:function``); :func:`xaiframe.cli.main.main`
imports the command's module only when it runs, so ``--help`` imports no mode."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Callable

from xaiframe import __version__
from xaiframe.agents.options import add_own_agent_options
from xaiframe.cli.common import EXIT_PLUGIN_FAILED, seed_list
from xaiframe.cli.export_agent import HELP as EXPORT_AGENT_HELP
from xaiframe.cli.export_agent import export_agent_options
from xaiframe.cli.ros_options import ROS_HELP, ros_options
from xaiframe.core.argtypes import bounded_float, count, text
from xaiframe.core.argtypes import names as _names
from xaiframe.core.argtypes import seed as _seed_type
from xaiframe.core.errors import UsageError
from xaiframe.core.limits import (
    DEFAULT_CHUNK,
    DEFAULT_DURATION_S,
    MAX_BASELINE_S,
    MAX_CHUNK,
    MAX_DPI,
    MAX_DURATION_S,
    MAX_EPISODES,
    MAX_FIT_EPISODES,
    MAX_FPS,
    MAX_FRAMES,
    MAX_SEED,
    MAX_SPEED,
    MAX_STEPS,
    MAX_THREADS,
    MAX_TIMESTEPS,
)
from xaiframe.distributed.backend import add_backend_options
from xaiframe.plugins import get_plugin_manager


# --------------------------------------------------------------------- parsing helpers
class HelpFormatter(argparse.HelpFormatter):
    """Shows each option's default after its help, unless the help already says it (or there is none to show)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        d = action.default
        if "default" in text.lower() or d is None or d is False or d is argparse.SUPPRESS or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)"


class Parser(argparse.ArgumentParser):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # one line, exit 2: "xaiframe: error: compare: argument --steps: ..."
        command = self.prog.partition(" ")[2]
        raise UsageError(f"{command}: {message}" if command else message)


def global_options(parser: argparse.ArgumentParser, suppress: bool) -> None:
    """``--debug`` and ``--threads``: accepted before the command and after it."""
    default = argparse.SUPPRESS if suppress else None
    parser.add_argument("--debug", action="store_true", default=default if suppress else False,
                        help="show the traceback of an error")
    parser.add_argument("--threads", type=count(1, MAX_THREADS), default=default if suppress else 1,
                        help=f"compute threads (torch, BLAS) of this process, 1 to {MAX_THREADS} (default 1: small "
                             "policy networks explained step by step run fastest, and steadiest, on one thread)")


def build_parser() -> argparse.ArgumentParser:

    parser = Parser(prog="xaiframe", description="xaiframe: explain RL agents step by step; list plugins, evaluate and train agents, compare explainers.",
                     epilog="exit codes: 0 done; 2 bad input (one line on stderr); 3 an explainer, an episode or a "
                            "shard failed (the others finished), or with plugins/envs --strict a plugin failed to load; "
                            "1 internal error (a bug: rerun with --debug); 130/143 interrupted")
    parser.add_argument("--version", action="version", version=f"xaiframe {__version__}")
    global_options(parser, suppress=False)
    common = Parser(add_help=False)
    global_options(common, suppress=True)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)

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
    p.set_defaults(func="xaiframe.cli.catalog:cmd_plugins")

    p = add("envs", "list environments")
    p.add_argument("--json", action="store_true", help="a JSON list on stdout instead of the table")
    p.add_argument("--strict", action="store_true", help=strict_help)
    p.set_defaults(func="xaiframe.cli.catalog:cmd_envs")

    p = add("new-plugin", "write a new plugin distribution to start from: pyproject with the entry point, hook "
                          "module, a working explainer and/or environment skeleton, tests, README")
    p.add_argument("name", metavar="NAME", type=text("a plugin name"),
                   help="[a-z][a-z0-9_]{0,63}: the entry-point, explainer and environment name; the package is "
                        "xaiframe_NAME, the distribution xaiframe-NAME")
    p.add_argument("--explainer", action="store_true", help="an explainer skeleton (with neither flag: both)")
    p.add_argument("--environment", action="store_true", help="an environment skeleton (with neither flag: both)")
    p.add_argument("--out", type=text("a path"), default=".", metavar="DIR",
                   help="write into DIR/NAME, which must be new or empty")
    p.set_defaults(func="xaiframe.cli.catalog:cmd_new_plugin")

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
    p.set_defaults(func="xaiframe.cli.agents:cmd_evaluate_agent")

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
    p.set_defaults(func="xaiframe.cli.agents:cmd_train_agent")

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
                        "(removal|gaussian), infidelity_sigma, n_sensitivity, sensitivity_radius (docs/trust.md "
                        "'Faithfulness'; default: none)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_backend_options(p)  # --backend ray: the episodes (--seeds) fan out, the explainers are fitted here once
    p.set_defaults(func="xaiframe.cli.compare:cmd_compare")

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
    p.add_argument("--from-run", type=text("a run folder"), default=None, metavar="RUN",
                   help="reuse the fitted state (trees, trained weights) that a compare or live run of the same "
                        "agent saved in RUN/fitted, instead of fitting again; --set and --tree still win "
                        "(default: fit every method)")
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
    add_serve_options(p)  # --serve, --port, --open, --serve-host, --serve-token: the live page
    add_foxglove_options(p)  # --foxglove [PORT], --foxglove-host: the channels of the MCAP export, live
    p.set_defaults(func="xaiframe.cli.live:cmd_live")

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
    p.set_defaults(func="xaiframe.cli.explain:cmd_explain")

    p = add("report", "write a self-contained HTML report of a run folder")
    report_options(p)
    p.set_defaults(func="xaiframe.cli.viz:run_report")
    p = add("animate", "render a run's episode as an animated GIF")
    animate_options(p)
    p.set_defaults(func="xaiframe.cli.viz:run_animate")

    p = add("view", "serve a run folder's live page (replay, or follow a run still being written) in the browser")
    view_options(p)
    p.set_defaults(func="xaiframe.cli.view:run_view")

    p = add("export", "write a run folder's explanations as an MCAP file for Foxglove, each message stamped with its "
                      "state's own time (docs/robots.md)")
    export_options(p)
    p.set_defaults(func="xaiframe.cli.export:cmd_export")

    p = add("export-agent", EXPORT_AGENT_HELP)
    export_agent_options(p)
    p.set_defaults(func="xaiframe.cli.export_agent:cmd_export_agent")

    p = add("explain-dataset", ("explain every state of a CSV/parquet file, a run folder or a robot log (--map) with one "
                                "method, in resumable parquet shards, in this process or on Ray"))
    dataset_options(p)
    p.set_defaults(func="xaiframe.cli.dataset:run")
    p = add("map-bag", "list a robot log's topics, message types and numeric fields (rosbag2, MCAP, ROS 1 bag) and "
                       "write a starting MAP.yaml for explain-dataset --map")
    map_bag_options(p)
    p.set_defaults(func="xaiframe.cli.map_bag:cmd_map_bag")
    p = add("ros", ROS_HELP)
    ros_options(p)
    p.set_defaults(func="xaiframe.cli.ros:cmd_ros")

    def register(name: str, help: str, configure: Callable[[argparse.ArgumentParser], None],
                 run: Callable[[argparse.Namespace], int] | str) -> None:
        if name in sub.choices:
            print(f"warning: a plugin tried to register command {name!r} twice; ignored", file=sys.stderr)
            return
        sp = add(name, help)
        configure(sp)
        sp.set_defaults(func=run)

    pm = get_plugin_manager()
    for impl in pm.hook.register_commands.get_hookimpls():
        try:
            impl.function(register=register)
        except Exception as exc:  # noqa: BLE001
            print(f"warning: plugin {impl.plugin_name!r} failed to register commands: {exc}", file=sys.stderr)
    return parser


# ------------------------------------------------------------------ the mode commands' options
def report_options(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``xaiframe report``."""
    parser.add_argument("run_dir", type=text("a run folder"), help="a run folder written by 'xaiframe compare' or 'xaiframe live'")
    parser.add_argument("--out", type=text("a path"), help="HTML file to write (default RUN_DIR/report.html)")
    parser.add_argument("--episode", type=count(0, MAX_EPISODES), default=0, help="episode shown in the episode views")
    parser.add_argument("--step", type=count(0, MAX_STEPS), default=None,
                        help="step shown in the single-step views (operator, bars, decision path, counterfactual); "
                             "a method without a record of it (a live run explains some steps only) shows its "
                             "explained step nearest it; default: the middle of the episode, and for "
                             "counterfactuals the first step with one")
    parser.add_argument("--dpi", type=bounded_float(10.0, MAX_DPI), default=100.0,
                        help=f"resolution of the embedded figures, 10 to {MAX_DPI:g}")
    parser.add_argument("--no-animation", action="store_true", help="leave out the embedded GIF of the episode")
    parser.add_argument("--force", action="store_true", help="allow --out inside the installed package")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def animate_options(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``xaiframe animate``."""
    parser.add_argument("run_dir", type=text("a run folder"), help="a run folder written by 'xaiframe compare' or 'xaiframe live'")
    parser.add_argument("--method", type=text("a method name"),
                        required=True, help="attribution method to show (e.g. lmt)")
    parser.add_argument("--view", choices=("operator", "developer"), default="operator", help="which view to animate")
    parser.add_argument("--out", type=text("a path"), help="GIF to write (default RUN_DIR/episode-METHOD-VIEW.gif)")
    parser.add_argument("--episode", type=count(0, MAX_EPISODES), default=0, help="episode to animate")
    parser.add_argument("--every", type=count(1, MAX_STEPS), default=None,
                        help="use every n-th step (default: as many as keep at most --max-frames)")
    parser.add_argument("--max-frames", type=count(1, MAX_FRAMES), default=150,
                        help=f"most frames in the GIF, 1 to {MAX_FRAMES:,}")
    parser.add_argument("--fps", type=bounded_float(0.01, MAX_FPS), default=None,
                        help=f"frames per second, 0.01 to {MAX_FPS:g} (default: the episode in about "
                             "15 s, 5-20 fps)")
    parser.add_argument("--dpi", type=bounded_float(10.0, MAX_DPI), default=80.0,
                        help=f"resolution of the frames, 10 to {MAX_DPI:g}")
    parser.add_argument("--force", action="store_true", help="allow --out inside the installed package")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def port_number(text: str) -> int:
    """argparse type of a TCP port, 0 (a free one) to 65535."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer from 0 to 65535, got {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"must be an integer from 0 to 65535, got {v}")
    return v


def view_options(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``xaiframe view``."""
    parser.add_argument("run_dir", metavar="RUN_DIR", type=Path,
                        help="the run folder (finished, interrupted, or still being written)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to bind (default: 127.0.0.1; any other address needs a token)")
    parser.add_argument("--port", type=port_number, default=0, help="port, 0 = a free one (default: 0)")
    parser.add_argument("--token", default=None,
                        help="the token clients must present (default: none on 127.0.0.1, a random one elsewhere)")
    parser.add_argument("--open", action="store_true", help="open the page in the default browser")


#: the options that only mean something with ``--serve``: their ``dest`` and flag
SERVE_OPTIONS = (("serve_port", "--port"), ("serve_open", "--open"), ("serve_host", "--serve-host"),
                 ("serve_token", "--serve-token"))


def add_serve_options(parser: argparse.ArgumentParser) -> None:
    """``--serve [--port P] [--open] [--serve-host H] [--serve-token T]`` for ``xaiframe live``.

    The four options after ``--serve`` are absent from the namespace unless given (``argparse.SUPPRESS``; the
    page's server takes its own defaults), so a command can refuse them without ``--serve``
    (:func:`check_serve_options`)."""
    g = parser.add_argument_group("live page")
    g.add_argument("--serve", action="store_true", help="serve the live page of the run while it goes")
    g.add_argument("--port", dest="serve_port", type=port_number, default=argparse.SUPPRESS,
                   help="the page's port with --serve, 0 = a free one (default: 0)")
    g.add_argument("--open", dest="serve_open", action="store_true", default=argparse.SUPPRESS,
                   help="with --serve: open the page in the default browser")
    g.add_argument("--serve-host", dest="serve_host", default=argparse.SUPPRESS,
                   help="with --serve: address to bind (default: 127.0.0.1; any other needs a token)")
    g.add_argument("--serve-token", dest="serve_token", default=argparse.SUPPRESS,
                   help="with --serve: the page's token (default: none on 127.0.0.1, random elsewhere)")


def check_serve_options(args: argparse.Namespace) -> None:
    """Refuse ``--port/--open/--serve-host/--serve-token`` without ``--serve`` (they would do nothing)."""
    given = [flag for dest, flag in SERVE_OPTIONS if hasattr(args, dest)]
    if given and not getattr(args, "serve", False):
        one = len(given) == 1
        raise UsageError(f"{', '.join(given)} go{'es' if one else ''} with --serve (the live page): add --serve or "
                         f"leave {'it' if one else 'them'} out")


#: Foxglove's usual WebSocket port: ``--foxglove`` without a number
FOXGLOVE_PORT = 8765


def add_foxglove_options(parser: argparse.ArgumentParser) -> None:
    """``--foxglove [PORT] [--foxglove-host H]`` for ``xaiframe live`` (docs/robots.md, "Live: Foxglove").

    ``--foxglove-host`` is absent from the namespace unless given, so it is refused without ``--foxglove``
    (:func:`check_foxglove_options`). There is no token option: the Foxglove server has no authentication,
    so the host must be a loopback address (checked when the server starts)."""
    g = parser.add_argument_group("Foxglove")
    g.add_argument("--foxglove", nargs="?", type=port_number, const=FOXGLOVE_PORT, default=None, metavar="PORT",
                   help=f"publish the run live over the Foxglove WebSocket protocol on PORT (default "
                        f"{FOXGLOVE_PORT}; 0 = a free one): the topics of 'xaiframe export --mcap', plus the "
                        f"environment's scene for the 3D panel")
    g.add_argument("--foxglove-host", dest="foxglove_host", default=argparse.SUPPRESS, metavar="HOST",
                   help="with --foxglove: the loopback address to bind (default 127.0.0.1); the Foxglove server has "
                        "no authentication, so any other address is refused (tunnel it: ssh -L)")


def check_foxglove_options(args: argparse.Namespace) -> None:
    """Refuse ``--foxglove-host`` without ``--foxglove`` (it would do nothing)."""
    if hasattr(args, "foxglove_host") and getattr(args, "foxglove", None) is None:
        raise UsageError("--foxglove-host goes with --foxglove (the Foxglove server): add --foxglove or leave it out")


def dataset_options(p: argparse.ArgumentParser) -> None:
    """Arguments of ``xaiframe explain-dataset``."""

    p.add_argument("states", metavar="STATES", type=text("a states file, run folder or robot log"),
                   help="a CSV or parquet file with one column per feature (extra columns ignored; each named once, "
                        "one value per column in every row), a run folder (its trajectory.csv), or with --map a "
                        "robot log (rosbag2 folder, .mcap, .db3 or ROS 1 .bag)")
    p.add_argument("--map", type=text("a map file"), default=None, metavar="MAP.yaml",
                   help="STATES is a robot log and MAP.yaml says how its topics make the states (write a starting "
                        "one with 'xaiframe map-bag'; default: none)")
    p.add_argument("--env", type=text("an environment name"), default=None,
                   help="environment name or gymnasium id of an installed environment (default: the run's with a "
                        "run folder, else pendulum, unless --gym-id/--agent give your own)")
    add_own_agent_options(p)
    p.add_argument("--method", type=text("a method name"), required=True,
                   help="explainer name (see 'xaiframe plugins'; no default)")
    p.add_argument("--set", action="append", metavar="METHOD.PARAM=VALUE",
                   help="explainer constructor parameter, value as JSON or 'none' (repeatable; default: none)")
    p.add_argument("--tree", type=text("a tree file"), help="saved tree for lmt or cfe (default: fit one)")
    p.add_argument("--fit-episodes", type=count(0, MAX_FIT_EPISODES), default=None,
                   help=f"agent episodes mixed into the explainer's fitting data, 0 to {MAX_FIT_EPISODES:,} "
                        "(default: the environment's)")
    p.add_argument("--seed", type=_seed_type(), default=0,
                   help=f"seed of the explainer and of its fit episodes, 0 to {MAX_SEED:,} (default 0)")
    p.add_argument("--out", type=text("a path"), required=True, metavar="DIR",
                   help="results folder (manifest.json + shards/); a rerun into it resumes (no default)")
    p.add_argument("--overwrite", action="store_true",
                   help="start again when --out holds a run with other arguments or input (default: refuse)")
    p.add_argument("--chunk", type=count(1, MAX_CHUNK), default=DEFAULT_CHUNK, metavar="N",
                   help=f"states per shard (one task, one parquet file), 1 to {MAX_CHUNK:,} (default {DEFAULT_CHUNK})")
    p.add_argument("--retries", type=count(0, 100), default=1, metavar="N",
                   help="times a failed shard (e.g. a lost worker) is retried before it is recorded as failed, "
                        "0 to 100 (default 1)")
    p.add_argument("--batch", action="store_true",
                   help="explain each shard at once where the method has a vectorised path (lmt): the same "
                        "attributions, the agent called once per shard (its predictions may differ in the last "
                        "bits); default: one state at a time")
    p.add_argument("--mcap", type=text("a path"), default=None, metavar="OUT.mcap",
                   help="also write the results as an MCAP file for Foxglove when done, each message stamped with "
                        "its state's own time (a robot log's; else row x control period); an existing file is "
                        "replaced only with --overwrite (default: none)")
    add_backend_options(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def map_bag_options(p: argparse.ArgumentParser) -> None:
    """Arguments of ``xaiframe map-bag``."""
    p.add_argument("bag", metavar="BAG", type=text("a robot log"),
                   help="a rosbag2 folder, or a .mcap, .db3 or ROS 1 .bag file")
    p.add_argument("--out", type=text("a path"), default=None, metavar="MAP.yaml",
                   help="the starting map to write; '-' prints it instead (default: the log's name + .map.yaml in "
                        "the current folder)")
    p.add_argument("--env", type=text("an environment name"), default=None,
                   help="name the features after this environment's, with TODO placeholders (default: one feature "
                        "per numeric field)")
    p.add_argument("--msg-path", action="append", type=text("a path"), default=None, metavar="PATH",
                   help="custom .msg files or folders (PACKAGE/msg/NAME.msg) for types the log does not define "
                        "(repeatable; default: none)")
    p.add_argument("--max-fields", type=count(1, 10_000), default=40, metavar="N",
                   help="numeric fields listed and mapped per topic, 1 to 10,000")
    p.add_argument("--force", action="store_true",
                   help="write over an existing --out file, also inside the installed package")


def export_options(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``xaiframe export``."""
    parser.add_argument("run_dir", type=text("a run folder"),
                        help="a run folder written by 'xaiframe compare' or 'xaiframe live'")
    parser.add_argument("--mcap", type=text("a path"), required=True, metavar="OUT.mcap",
                        help="the MCAP file to write (its folder is created; no default)")
    parser.add_argument("--overwrite", action="store_true", help="replace OUT.mcap if it exists (only by a complete file)")
    parser.add_argument("--time-base", default="auto", metavar="BASE",
                        help="the messages' log time: auto (state for a live run, run otherwise), state (the recorded "
                             "state_time_ns), run (run start + episode offset + sim_time_s), sim (the same from 0), "
                             "or an integer t0 in ns since the epoch (e.g. the bag's start)")
    parser.add_argument("--force", action="store_true", help="allow --mcap inside the installed package")
