"""Trust-driven tree repair on docking: one repair round from a run's untrusted states (xaiframe_lmt.repair).

1. ``compare("docking", ["lmt"])`` through the library: the docking-default LMT explains ``--episodes`` seeded
   episodes (seeds ``--seed`` ...); its records say which steps were untrusted (tree further than
   ``--threshold`` % of the action range from the agent on any output).
2. One repair round: the tree is rebuilt on the same data (same random states, same fit trajectories) plus the
   untrusted states, each counted ``--copies`` times (itself and neighbours at ``--radius``).
3. Old and new tree on the run's own states, on ``--heldout`` episodes with seeds ``--heldout-seed`` ... (used
   neither in training nor in the run) and on the build's held-out test states.

    OMP_NUM_THREADS=1 python benchmarks/bench_trust_repair.py [--episodes 5] [--heldout 20] [--copies 20]
        [--radius 0.01] [--variants 1:0,20:0,20:0.01] [--json out.json]

``--variants COPIES:RADIUS,...`` repeats step 2-3 for each setting (one ~30 s build each) to compare them.

Since issue 25 the docking default is on-policy: at seed 0 step 1 loads the shipped on-policy tree and each
repair rebuilds it on-policy with the untrusted states added (the rollouts take minutes); the figures in
benchmarks/README.md are of the sampled-state default before it (``benchmarks/bench_lmt_on_policy.py``
measures the on-policy trees).
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from xaiframe.core.rollout import run_episode, rollout_states  # noqa: E402
from xaiframe.run.runner import compare  # noqa: E402
from xaiframe_envs.docking.spec import DOCKING_SPEC  # noqa: E402
from xaiframe_lmt.repair import (RunStates, episode_fidelity, format_repair, read_run_states,  # noqa: E402
                                 repair_tree)
from xaiframe_lmt.serialize import load_tree  # noqa: E402


def heldout_states(env, agent, n: int, seed: int) -> RunStates:
    """The agent's states and actions on ``n`` seeded episodes, as a RunStates (no tree predictions)."""
    X = np.concatenate([run_episode(env, agent, seed + i).states for i in range(n)])
    A = agent(X)
    no = len(env.action_names)
    return RunStates(Path("heldout"), "docking", tuple(env.feature_names), tuple(env.action_names),
                     np.asarray(env.action_low, float), np.asarray(env.action_high, float), np.zeros(len(X), int),
                     np.arange(len(X)), X, A, np.full((len(X), no), np.nan), np.zeros(len(X), bool), 5.0, "none")


def line(label: str, fb: dict, fa: dict) -> str:
    worst_b, worst_a = fb["worst_output"], fa["worst_output"]
    per = ", ".join(f"{o} {fb['outputs'][o]['mae_pct']:.2f}->{fa['outputs'][o]['mae_pct']:.2f}" for o in fb["outputs"])
    return (f"{label}: untrusted {100 * fb['untrusted_share']:.1f} % -> {100 * fa['untrusted_share']:.1f} %; worst "
            f"output MAE {worst_b} {fb['outputs'][worst_b]['mae_pct']:.2f} % -> {worst_a} "
            f"{fa['outputs'][worst_a]['mae_pct']:.2f} %; per output (% of range) {per}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=5, help="episodes of the run the untrusted states come from")
    p.add_argument("--seed", type=int, default=0, help="the run's seed (its episodes: seed, seed+1, ...)")
    p.add_argument("--heldout", type=int, default=20, help="held-out episodes for before/after")
    p.add_argument("--heldout-seed", type=int, default=2_000_000)
    p.add_argument("--threshold", type=float, default=5.0, help="trust threshold, %% of the action range")
    p.add_argument("--copies", type=int, default=None, help="extra_copies (default: the repair's)")
    p.add_argument("--radius", type=float, default=None, help="extra_radius (default: the repair's)")
    p.add_argument("--variants", help="COPIES:RADIUS,... settings to compare (instead of --copies/--radius)")
    p.add_argument("--run", help="reuse this run folder instead of running compare")
    p.add_argument("--json", help="write the figures to this JSON file")
    args = p.parse_args()
    torch.set_num_threads(1)
    from xaiframe_lmt import repair as rp

    env = DOCKING_SPEC.make_env()
    agent = DOCKING_SPEC.load_agent()
    t0 = time.perf_counter()
    if args.run:
        run_dir = Path(args.run)
    else:
        run_dir = Path(tempfile.mkdtemp(prefix="bench-trust-")) / "run"
        compare("docking", ["lmt"], episodes=args.episodes, seed=args.seed, out_dir=run_dir, progress=False,
                log=lambda m: None)
    run_s = time.perf_counter() - t0
    meta = json.loads((run_dir / "run.json").read_text())
    run = read_run_states(run_dir, threshold_pct=args.threshold)
    print(f"run {run_dir}: {len(run.states)} steps of {args.episodes} episode(s), {int(run.untrusted.sum())} "
          f"untrusted at {args.threshold:g} % ({100 * run.untrusted_share:.1f} %); compare took {run_s:.0f} s "
          f"(lmt fit {meta['methods']['lmt'].get('fit_time_s', float('nan')):.1f} s)")
    t0 = time.perf_counter()
    held = heldout_states(env, agent, args.heldout, args.heldout_seed)
    # the runner's fit trajectories (seed + 100000 + j, fit_episodes of them): the rebuild sees the same data
    traj = rollout_states(env, agent, int(meta["fit_episodes"]), seed=int(meta["seed"]) + 100_000,
                          max_steps=meta.get("max_steps"))
    print(f"{len(held.states)} held-out states of {args.heldout} episodes (seeds {args.heldout_seed}...), "
          f"{len(traj)} fit-trajectory states: {time.perf_counter() - t0:.0f} s")
    old_tree = load_tree(rp.old_tree_of_run(run_dir))
    if args.variants:
        variants = [(int(c), float(r)) for c, r in (v.split(":") for v in args.variants.split(","))]
    else:
        variants = [(args.copies if args.copies is not None else rp.DEFAULT_EXTRA_COPIES,
                     args.radius if args.radius is not None else rp.DEFAULT_EXTRA_RADIUS)]
    hb = episode_fidelity(old_tree, held, args.threshold)
    results = []
    for copies, radius in variants:
        res = repair_tree(agent, env, [run_dir], old_tree=old_tree, params=rp.tree_params_of(
            load_tree(rp.old_tree_of_run(run_dir), with_metadata=True)[1]), trajectory_states=traj,
            env_name="docking", threshold_pct=args.threshold, extra_copies=copies, extra_radius=radius)
        ha = episode_fidelity(res.explainer.tree_model_, held, args.threshold)
        print(f"\n=== extra_copies {copies}, extra_radius {radius:g}: {res.n_added} states added, rebuild "
              f"{res.build_seconds:.1f} s (tree {res.explainer.tree_model_.fit_time_s_:.1f} s); old tree "
              f"reproduces the run's predictions: {res.recorded_match}")
        print(format_repair(res, env.action_units))
        print(line("run episodes", res.episodes_before, res.episodes_after))
        print(line(f"held-out episodes ({args.heldout})", hb, ha))
        hob, hoa = res.heldout_before["outputs"], res.heldout_after["outputs"]
        print("held-out test states (MAE % of range): " + ", ".join(
            f"{o} {hob[o]['mae_pct']:.2f}->{hoa[o]['mae_pct']:.2f}" for o in hob))
        results.append({"extra_copies": copies, "extra_radius": radius, **res.as_dict(), "heldout_episodes_before": hb,
                        "heldout_episodes_after": ha})
    if args.json:
        Path(args.json).write_text(json.dumps({"run": str(run_dir), "compare_s": run_s, "results": results}, indent=1))


if __name__ == "__main__":
    main()
