"""Docking surrogate fidelity: LMT (OFS, docking defaults) vs the shipped PPO agent (issue 5 targets).

Prints, for an LMT fitted with the docking defaults (or loaded with ``--tree``):

* the action MAE per output in % of range on held-out states (80 % random,
  20 % agent trajectories; target <= 3 % on all five actions with <= 300 leaves);
* the MAE of the resulting forces and moment (eq. 13–15) on the same kind of states;
* the path comparison: agent and tree each drive the vessel from the same
  ``--episodes`` held-out starts (target: tree success within 10 points of the agent's).

    OMP_NUM_THREADS=1 python benchmarks/bench_docking_fidelity.py [--episodes 100] [--tree tree.json] [--json out.json]
        [--plot paths.png]
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from xaiframe.core.explainer import FitData  # noqa: E402
from xaiframe.core.rollout import rollout_states  # noqa: E402
from xaiframe_envs.docking import DockingEnv  # noqa: E402
from xaiframe_envs.docking.evaluate import HELD_OUT_SEED  # noqa: E402
from xaiframe_envs.docking.fidelity import force_moment_errors, path_comparison  # noqa: E402
from xaiframe_envs.docking.spec import DOCKING_SPEC  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=100, help="held-out starts for the path comparison")
    p.add_argument("--traj-episodes", type=int, default=DOCKING_SPEC.fit_episodes,
                   help="agent episodes for trajectory states (default: the docking fit_episodes)")
    p.add_argument("--unweighted", action="store_true", help="all outputs weigh 1 in the split loss")
    p.add_argument("--traj-share", type=float, help="trajectory share of the training data (default: docking's)")
    p.add_argument("--random-state", type=int, help="the LMT's seed (default: docking's, 0)")
    p.add_argument("--no-clip", action="store_true", help="do not clip tree actions to the action range")
    p.add_argument("--tree", help="use this saved tree instead of fitting one")
    p.add_argument("--save-tree", help="save the fitted tree here (JSON)")
    p.add_argument("--json", help="also write the figures to this JSON file")
    p.add_argument("--plot", help="draw agent and tree paths from the same starts into this PNG")
    p.add_argument("--agent", help="agent files (path without suffix); default: the shipped agent")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(1)
    from xaiframe_lmt.explainer import LMTExplainer

    env = DockingEnv()
    if args.agent:
        from xaiframe_envs.agent import policy_black_box

        agent = policy_black_box(args.agent, env, name="docking PPO")
    else:
        agent = DOCKING_SPEC.load_agent()
    t0 = time.perf_counter()
    traj = rollout_states(env, agent, args.traj_episodes, seed=HELD_OUT_SEED + 100_000)
    params = {**DOCKING_SPEC.explainer_defaults["lmt"], "use_shipped": False, "progress": not args.no_progress}
    if args.unweighted:
        params["output_weights"] = None
    if args.traj_share is not None:
        params["trajectory_fraction"] = args.traj_share
    if args.random_state is not None:
        params["random_state"] = args.random_state
    if args.no_clip:
        params["clip_to_action_range"] = False
    if args.tree:
        params["tree_path"] = args.tree
    lmt = LMTExplainer(**params).fit(agent, FitData(domain=env, trajectory_states=traj, env_name="docking"))
    build_s = time.perf_counter() - t0
    tree = lmt.surrogate_black_box()
    if args.save_tree:
        from xaiframe_lmt.serialize import save_tree

        save_tree(args.save_tree, lmt.tree_model_, metadata={"env": "docking", "explainer_params": {
            k: v for k, v in lmt.get_params().items() if k != "progress"}, "fidelity": lmt.fidelity_})

    # forces/moment on fresh held-out states: 80 % random, 20 % from trajectories of other starts
    rng = np.random.default_rng(12345)
    test_traj = rollout_states(env, agent, 10, seed=HELD_OUT_SEED + 200_000)
    n_rand = 8000
    pick = rng.choice(len(test_traj), min(len(test_traj), n_rand // 4), replace=False)
    X = np.concatenate([env.sample_states(n_rand, rng), test_traj[pick]])
    forces = force_moment_errors(agent, tree, X)
    paths = path_comparison(agent, tree, episodes=args.episodes, seed=HELD_OUT_SEED, env=env,
                            progress=not args.no_progress, keep_paths=bool(args.plot))
    if args.plot:
        from xaiframe_envs.docking.fidelity import path_comparison_figure

        path_comparison_figure(paths).savefig(args.plot)
        paths.pop("paths")
    paths.pop("per_episode")
    res = {"lmt_structure": {k: lmt.fidelity_.get(k) for k in ("leaves", "min_depth", "max_depth")},
           "lmt_build_s": round(build_s, 1),
           "action_mae_pct": {k: round(v["mae_pct"], 3) for k, v in lmt.fidelity_["outputs"].items()},
           "action_mae": {k: round(v["mae"], 3) for k, v in lmt.fidelity_["outputs"].items()},
           "n_test_actions": lmt.fidelity_["n_test"],
           "forces": forces, "paths": paths}
    print(json.dumps(res, indent=2))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)


if __name__ == "__main__":
    main()
