"""``xaiframe export-agent``: write the ONNX model (and its sidecar) a robot runs, checked against the source."""
from __future__ import annotations

import argparse
import json
import sys

from xaiframe.agents.discrete import OUTPUT_KINDS
from xaiframe.core.argtypes import names, text
from xaiframe.core.errors import UsageError

HELP = ("write the ONNX model a robot runs (the deterministic action; a discrete agent's outputs and their argmax) "
        "and its sidecar JSON, from a run folder, an SB3/TQC zip, a torch policy or a shipped agent's files; its "
        "outputs are checked against the source's (docs/own-agent.md)")


def export_agent_options(p: argparse.ArgumentParser) -> None:
    """Arguments of ``xaiframe export-agent``."""
    p.add_argument("source", metavar="RUN_OR_AGENT", type=text("a run folder or agent file"),
                   help="a run folder of your own agent, an SB3/TQC .zip or torch policy .json (with --gym-id), or a "
                        "shipped agent's xaiframe-policy .json (with --env)")
    p.add_argument("--onnx", type=text("a path"), required=True, metavar="OUT.onnx",
                   help="the ONNX file to write; its sidecar is OUT.onnx.json (no default)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT.onnx and its sidecar if they exist")
    p.add_argument("--gym-id", type=text("a gymnasium id"), default=None, metavar="ID",
                   help="the gymnasium environment of an agent file: its spaces (default: none)")
    p.add_argument("--env", type=text("an environment name"), default=None,
                   help="the installed environment of a shipped agent's files: its action bounds (default: none)")
    p.add_argument("--algo", default=None, help="algorithm of an SB3 zip (default: inferred from the zip)")
    p.add_argument("--obs-norm", type=text("a file"), default=None, metavar="FILE",
                   help="VecNormalize statistics (.npz/.json) the network normalises with (default: none)")
    p.add_argument("--discrete-output", choices=OUTPUT_KINDS, default=None,
                   help="a PPO/A2C discrete agent's outputs in the model: probs or logits (default: probs; a DQN's "
                        "are its Q-values)")
    p.add_argument("--features", type=names, default=None, metavar="A,B,...",
                   help="feature names for the sidecar (default: obs0, obs1, ...)")
    p.add_argument("--actions", type=names, default=None, metavar="A,B,...",
                   help="action names for the sidecar (default: act0, ... or the discrete actions' numbers)")
    p.add_argument("--seed", type=int, default=0, help="seed of the states the export is checked on")
    p.add_argument("--json", action="store_true", help="print what was written as one JSON object")


def cmd_export_agent(args: argparse.Namespace) -> int:
    from pathlib import Path

    from xaiframe.agents.export_agent import export_agent  # lazy: torch, onnx, onnxruntime

    out = Path(args.onnx)
    sidecar = out.with_name(out.name + ".json")
    if not args.overwrite and (out.exists() or sidecar.exists()):
        raise UsageError(f"--onnx {out}: {out if out.exists() else sidecar} exists; give --overwrite to replace it")
    try:
        res = export_agent(args.source, out, gym_id=args.gym_id, env_name=args.env, algo=args.algo,
                           obs_norm=args.obs_norm, discrete_output=args.discrete_output, features=args.features,
                           actions=args.actions, seed=args.seed)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.json:
        print(json.dumps(res))
    else:
        c = res["check"]
        print(f"wrote {res['onnx']} and {res['sidecar']}: outputs {', '.join(res['outputs'])}; equal to the source's "
              f"on {c['states']} states within {c['max_rel_diff']:.2g} of their range (float32 rounding: at most "
              f"{c['tolerance']:g})",
              file=sys.stdout)
    return 0
