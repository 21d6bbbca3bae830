"""Fidelity of the LMT on the shipped Pendulum agent (Paper C Table 7 form), held-out states.

Fits fresh trees (never the shipped one) on 40 000 sampled states plus
trajectory states of 20 agent episodes (80/20 mix, Paper D §5.2) and reports
torque MAE and error std in N·m and % of the torque range on held-out random
states and trajectory states of later episodes. Configurations: the default
(128 leaves), 220 leaves (the thesis' pendulum tree size), and 220 leaves
with 3 rounds of iterative building (Paper C Algorithm 2). Target: torque MAE
<= 2 % of the range with <= 220 leaves.

    python benchmarks/bench_lmt_fidelity.py [--quick]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import bench_lmt_data  # noqa: E402,F401  (single-threaded setup)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only the 220-leaf tree")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from xaiframe.core.explainer import FitData
    from xaiframe.plugins import get_environment
    from xaiframe.core.rollout import rollout_states
    from xaiframe_lmt.explainer import LMTExplainer
    from xaiframe_lmt.fidelity import format_fidelity

    spec = get_environment("pendulum")
    env = spec.make_env()
    agent = spec.load_agent()
    traj = rollout_states(env, agent, 20, seed=100_000)
    data = FitData(env, traj, env_name="pendulum")
    configs = [("220 leaves", {"max_leaves": 220})]
    if not args.quick:
        configs = [("default (128 leaves)", {}), *configs, ("220 leaves, 3 iterations", {"max_leaves": 220, "iterations": 3})]
    worst = 0.0
    for label, params in configs:
        t0 = time.perf_counter()
        e = LMTExplainer(use_shipped=False, **params).fit(agent, data)
        dt = time.perf_counter() - t0
        fid = e.fidelity_
        print(f"\n{label}: fit {dt:.2f} s (tree build {e.tree_model_.fit_time_s_:.2f} s) on {e.n_train_} states")
        print(format_fidelity(fid, env.action_units))
        if e.history_:
            print("  iterations: " + ", ".join(f"#{h['iteration']} n={h['n_train']} score={h['score']:.5f}"
                                            for h in e.history_) + f" -> kept #{e.best_iteration_}")
        if fid["leaves"] <= 220:
            worst = max(worst, fid["outputs"]["torque"]["mae_pct"])
    print(f"\ntarget: torque MAE <= 2 % of range with <= 220 leaves -> worst {worst:.2f} %: "
          f"{'PASS' if worst <= 2.0 else 'FAIL'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
