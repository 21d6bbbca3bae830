"""The options of ``xaiframe ros`` (kept apart from the command, :mod:`xaiframe.cli.ros`, so ``--help`` imports no
ROS code)."""
from __future__ import annotations

import argparse

from xaiframe.agents.options import add_own_agent_options
from xaiframe.core.argtypes import bounded_float, count, text
from xaiframe.core.argtypes import names as _names
from xaiframe.core.argtypes import seed as _seed_type
from xaiframe.core.limits import MAX_DURATION_S, MAX_FIT_EPISODES, MAX_SEED, MAX_THREADS

__all__ = ["ROS_HELP", "ros_options"]

ROS_HELP = ("explain a running ROS 1 robot live: subscribe to the topics a MAP.yaml reads, explain each state, publish "
            "the explanations on /xaiframe/... topics (docs/ros.md)")


def ros_options(p: argparse.ArgumentParser) -> None:
    """Arguments of ``xaiframe ros``."""
    p.add_argument("--map", type=text("a map file"), required=True, metavar="MAP.yaml",
                   help="how the robot's topics make the states, as for explain-dataset --map (its action is not "
                        "read live; no default)")
    p.add_argument("--env", type=text("an environment name"), default=None,
                   help="environment name or gymnasium id of an installed environment (default: pendulum, unless "
                        "--gym-id/--agent give your own)")
    add_own_agent_options(p)
    p.add_argument("--explainers", type=_names, help="comma-separated explainer names (default: all installed)")
    p.add_argument("--set", action="append", metavar="METHOD.PARAM=VALUE",
                   help="explainer constructor parameter, value as JSON or 'none' (repeatable; default: none)")
    p.add_argument("--tree", type=text("a tree file"),
                   help="saved tree for the surrogate explainers lmt and cfe (default: fit one)")
    p.add_argument("--fit-episodes", type=count(0, MAX_FIT_EPISODES), default=None,
                   help=f"agent episodes mixed into the explainers' fitting data, 0 to {MAX_FIT_EPISODES:,} "
                        "(default: the environment's)")
    p.add_argument("--seed", type=_seed_type(), default=0, help=f"seed of the explainers, 0 to {MAX_SEED:,}")
    p.add_argument("--period", type=bounded_float(0.0, 3600.0, low_open=True), default=None, metavar="S",
                   help="the time-base topic's period in seconds: each explanation's deadline and the records' "
                        "sim_time_s step (default: the environment's control period)")
    p.add_argument("--master-uri", type=text("a URI"), default=None, metavar="URI",
                   help="the ROS master (default: ROS_MASTER_URI, else http://localhost:11311); the node's own "
                        "address comes from ROS_IP/ROS_HOSTNAME")
    p.add_argument("--node-name", type=text("a node name"), default="xaiframe", metavar="NAME",
                   help="the bridge's ROS node name")
    p.add_argument("--prefix", type=text("a topic prefix"), default="/xaiframe", metavar="PREFIX",
                   help="the published topics' prefix, in place of /xaiframe")
    p.add_argument("--queue-size", type=count(1, 1_000_000), default=100, metavar="N",
                   help="messages queued per subscribed and per published topic")
    p.add_argument("--no-arrays", action="store_true",
                   help="do not publish <prefix>/<method>/attributions_array (std_msgs/Float64MultiArray)")
    p.add_argument("--no-diagnostics", action="store_true",
                   help="do not publish the surrogates' trust on /diagnostics (diagnostic_msgs/DiagnosticArray)")
    p.add_argument("--duration", type=bounded_float(0.0, MAX_DURATION_S, low_open=True), default=None, metavar="S",
                   help="end after S seconds (default: run until Ctrl-C or the master goes away)")
    p.add_argument("--max-states", type=count(1, 10**12), default=None, metavar="N",
                   help="end after N states were submitted (default: no limit)")
    p.add_argument("--out", type=text("a path"),
                   help="run folder (default runs/ENV-TIMESTAMP); must be empty or new unless --overwrite")
    p.add_argument("--overwrite", action="store_true",
                   help="clear an existing run folder given as --out first (only a folder holding an xaiframe run)")
    p.add_argument("--trust-threshold", type=bounded_float(0.0, 100.0, low_open=True), default=5.0, metavar="PCT",
                   help="a surrogate's (lmt, cfe) step is untrusted when its prediction is off the agent's action by "
                        "more than PCT %% of an action's range, in (0, 100]")
    p.add_argument("--threads-per-worker", type=count(1, MAX_THREADS), default=1, metavar="N",
                   help=f"compute threads (torch, BLAS) of each explainer process, 1 to {MAX_THREADS}")
