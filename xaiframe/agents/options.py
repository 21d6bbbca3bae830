"""The own-agent options of every command (``--gym-id --agent --algo --features --actions --control-period
--state-bounds --obs-norm --trust-agent --discrete-output``): added to a parser, checked, and resolved to an environment and agent."""
from __future__ import annotations

import argparse
from pathlib import Path

from xaiframe.agents.discrete import OUTPUT_KINDS
from xaiframe.agents.gym_adapter import STATE_BOUNDS, GymAdapter
from xaiframe.agents.own_agent import ALGO_CHOICES, MODULE_FUNCTION_PATTERN, resolve
from xaiframe.core.argtypes import bounded_float, names, readable_file, text
from xaiframe.core.blackbox import BlackBox
from xaiframe.core.environment import EnvSpec
from xaiframe.core.errors import UsageError


# ---------------------------------------------------------------------------------------------- command line
def add_own_agent_options(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add ``--gym-id --agent --algo --features --actions --control-period --state-bounds --obs-norm
    --trust-agent --discrete-output`` to a command's parser (all default to "not given"; check with :func:`resolve_args`)."""
    g = parser.add_argument_group("your own agent (instead of --env)")
    g.add_argument("--gym-id", type=text("a gymnasium id"), default=None, metavar="ID",
                   help="a gymnasium environment with Box observations and Box or Discrete actions, e.g. "
                        "Pendulum-v1 or CartPole-v1 (with "
                        "--agent; default: none, use --env)")
    g.add_argument("--agent", type=text("an agent"), default=None, metavar="PATH|MODULE:FUNCTION",
                   help="the agent: a stable-baselines3/sb3-contrib .zip (read without unpickling), an .onnx model, "
                        "a TorchScript .pt (with --trust-agent: it is code), a torch policy .json (+ state dict) or "
                        "module:function returning a callable obs -> action (with --gym-id; default: none, the "
                        "environment's shipped agent)")
    g.add_argument("--algo", choices=ALGO_CHOICES, default=None,
                   help="algorithm of an SB3 zip (default: inferred from the zip)")
    g.add_argument("--features", type=names, default=None, metavar="A,B,...",
                   help="feature names, one per observation entry (default: obs0, obs1, ...)")
    g.add_argument("--actions", type=names, default=None, metavar="A,B,...",
                   help="action names, one per action entry (default: act0, act1, ...)")
    g.add_argument("--control-period", type=bounded_float(0.0, 3600.0, low_open=True), default=None, metavar="S",
                   help="seconds per step, in (0, 3600] (default: the environment's dt, else "
                        "1/metadata['render_fps'])")
    g.add_argument("--state-bounds", choices=STATE_BOUNDS, default=None,
                   help="valid state ranges: 'space' = the observation space where finite, the 0.5-99.5 %% "
                        "percentiles of 10 seeded agent episodes elsewhere; 'rollouts' = those percentiles for "
                        "every feature (default: space)")
    g.add_argument("--obs-norm", type=text("a file"), default=None, metavar="FILE",
                   help="observation statistics of an agent trained under VecNormalize: .npz or .json with mean, "
                        "var (optional clip_obs, epsilon); a .pkl only with --trust-agent (default: none)")
    g.add_argument("--discrete-output", choices=OUTPUT_KINDS, default=None,
                   help="a Discrete-action agent's explained outputs: probs (action probabilities) or logits "
                        "(log-probabilities) of a PPO/A2C agent; a DQN's are always its Q-values (q); a deployed "
                        "model or callable says which its outputs are (default: probs for PPO/A2C, q for DQN, the "
                        "sidecar's for a deployed model)")
    g.add_argument("--trust-agent", action="store_true",
                   help="load an SB3 zip (and a .pkl --obs-norm) with stable-baselines3's own loader, which "
                        "unpickles (runs) code in the file: only for files you made or trust; a run folder's "
                        "trust_agent needs it again, with --agent naming the file (default: the safe loader)")
    return parser


OWN_AGENT_OPTIONS = ("gym_id", "agent", "algo", "features", "actions", "control_period", "state_bounds", "obs_norm",
            "trust_agent", "discrete_output")


#: the options that may confirm a run folder's recipe (:func:`check_recorded`); the others come from the recipe
CONFIRMING = ("--gym-id", "--agent", "--obs-norm", "--trust-agent")


def given_own_agent_options(args: argparse.Namespace) -> list[str]:
    """The options of :func:`add_own_agent_options` given on the command line, as flags (``--gym-id``, ...)."""
    return [f"--{k.replace('_', '-')}" for k in OWN_AGENT_OPTIONS if getattr(args, k, None) not in (None, False)]


def own_agent_requested(args: argparse.Namespace) -> bool:
    """True when any own-agent option is given: :func:`resolve_args` then builds it or says what is missing."""
    return bool(given_own_agent_options(args))


def resolve_args(args: argparse.Namespace, seed: int | None = None,
                 register: bool = True) -> tuple[GymAdapter, BlackBox, EnvSpec]:
    """:func:`resolve` from the options of :func:`add_own_agent_options`; bad input is a ``UsageError``."""

    gid, agent = getattr(args, "gym_id", None), getattr(args, "agent", None)
    given, one = given_own_agent_options(args), len(given_own_agent_options(args)) == 1
    if gid is None and agent is None:
        raise UsageError(f"{', '.join(given)} need{'s' * one} --gym-id and --agent (your own agent); leave "
                         f"{'it' if one else 'them'} out otherwise" if given else "give --gym-id and --agent")
    if gid is None or agent is None:
        raise UsageError("--gym-id needs --agent" if agent is None else "--agent needs --gym-id")
    if not MODULE_FUNCTION_PATTERN.fullmatch(agent) or Path(agent).exists():
        readable_file(agent, "agent file --agent")
    if getattr(args, "obs_norm", None) is not None:
        readable_file(args.obs_norm, "--obs-norm file")
    try:
        return resolve(gid, agent, algo=args.algo, features=args.features, control_period_s=args.control_period,
                       state_bounds=args.state_bounds or "space", trust_agent=bool(args.trust_agent),
                       seed=int(seed if seed is not None else getattr(args, "seed", None) or 0),
                       actions=getattr(args, "actions", None), obs_norm=getattr(args, "obs_norm", None),
                       register=register, discrete_output=getattr(args, "discrete_output", None))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
