"""Own agents end to end: SAC and TD3 trained on two gymnasium tasks, loaded safely, explained for one episode.

For each (algorithm, task): train with stable-baselines3 (fixed seeds), save the zip, load it with
``xaiframe.from_gym`` (the safe loader: nothing unpickled), check it acts like SB3's own ``predict`` on
1000 states, then ``run_explained`` with lmt, shap_kernel, cfe and lime for one episode and print the
LMT's fidelity (held-out and on the episode) and each method's latency p50.

    python benchmarks/bench_own_agent.py [--steps 30000] [--out bench-own-agent] [--only sac:Pendulum-v1]

Trained zips are kept in ``OUT/agents`` and reused when present (delete them to retrain).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch

TASKS = ("Pendulum-v1", "MountainCarContinuous-v0")
ALGOS = ("sac", "td3")


def train(algo: str, gym_id: str, steps: int, path: Path, seed: int = 0) -> Path:
    import gymnasium as gym
    import stable_baselines3 as sb3
    from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

    torch.manual_seed(seed)
    env = gym.make(gym_id)
    n_act = env.action_space.shape[0]
    kw: dict = dict(seed=seed, device="cpu", verbose=0, learning_starts=1000)
    if gym_id.startswith("MountainCar"):
        # sparse reward: SAC needs gSDE and TD3 wide, correlated noise to find the goal in a few 10 k steps (RL Zoo's settings)
        kw.update(policy_kwargs=dict(net_arch=[64, 64]))
        if algo == "sac":
            kw.update(use_sde=True, policy_kwargs=dict(log_std_init=-3.67, net_arch=[64, 64]), learning_rate=3e-4,
                      batch_size=512, buffer_size=50000, ent_coef=0.1, train_freq=32, gradient_steps=32,
                      gamma=0.9999, tau=0.01)
        else:  # temporally correlated noise, or TD3 settles on "do nothing" (RL Zoo's choice for this task)
            kw.update(action_noise=OrnsteinUhlenbeckActionNoise(np.zeros(n_act), 0.5 * np.ones(n_act)))
    else:
        kw.update(policy_kwargs=dict(net_arch=[64, 64]))
        if algo == "td3":
            kw.update(action_noise=NormalActionNoise(np.zeros(n_act), 0.1 * np.ones(n_act)))
    model = {"sac": sb3.SAC, "td3": sb3.TD3}[algo]("MlpPolicy", env, **kw)
    t0 = time.perf_counter()
    model.learn(steps)
    model.save(path)
    print(f"  trained {algo} on {gym_id} for {steps} steps in {time.perf_counter() - t0:.0f} s", flush=True)
    return path.with_suffix(".zip")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30000, help="training steps per agent (default 30000)")
    ap.add_argument("--out", default="bench-own-agent", help="folder for agents and runs")
    ap.add_argument("--only", action="append", help="ALGO:GYM_ID to run (repeatable; default all four)")
    ap.add_argument("--lmt-leaves", type=int, default=64)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    import stable_baselines3 as sb3

    import xaiframe
    from xaiframe.plugins import get_explainer
    from xaiframe.run.runner import run_explained

    out = Path(args.out)
    (out / "agents").mkdir(parents=True, exist_ok=True)
    pairs = [(a, t) for t in TASKS for a in ALGOS]
    if args.only:
        pairs = [tuple(s.split(":", 1)) for s in args.only]
    results = []
    for algo, gym_id in pairs:
        print(f"== {algo} on {gym_id}", flush=True)
        zp = out / "agents" / f"{algo}_{gym_id.lower().replace('-', '_')}.zip"
        if not zp.exists():
            train(algo, gym_id, args.steps, zp.with_suffix(""))
        env, bb = xaiframe.from_gym(gym_id, zp, seed=0)
        # the safe loader against SB3's own
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = {"sac": sb3.SAC, "td3": sb3.TD3}[algo].load(zp, device="cpu")
        X = env.sample_states(1000, np.random.default_rng(0))
        ref, _ = model.predict(X.astype(np.float32), deterministic=True)
        max_diff = float(np.max(np.abs(bb(X) - ref)))
        from xaiframe.core.rollout import run_episode

        returns = [run_episode(env, bb, 1000 + i).ret for i in range(5)]
        explainers = {"lmt": get_explainer("lmt")(max_leaves=args.lmt_leaves), "shap_kernel": get_explainer(
            "shap_kernel")(), "cfe": get_explainer("cfe")(max_leaves=args.lmt_leaves), "lime": get_explainer("lime")()}
        run_dir = out / "runs" / f"{algo}_{env.own_agent_spec.name}"
        t0 = time.perf_counter()
        summary = run_explained(env, bb, explainers, run_dir, episodes=1, seed=0, progress=False, overwrite=True,
                                log=lambda m: None)
        wall = time.perf_counter() - t0
        meth = summary["methods"]
        lmt = meth.get("lmt", {})
        ep_fid = lmt.get("episode_fidelity") or {}
        held = lmt.get("fidelity") or {}
        row = {
            "algo": algo, "gym_id": gym_id, "env": summary["env"], "steps": summary["steps"],
            "control_period_s": summary["control_period_s"], "safe_vs_sb3_max_abs_diff": max_diff,
            "return_mean_5ep": round(float(np.mean(returns)), 1), "bounds": env.describe()["bounds_source"],
            "wall_s": round(wall, 1),
            "lmt_episode_mae_pct": ep_fid.get("worst_mae_pct"),
            "lmt_episode_untrusted_share": ep_fid.get("untrusted_share"),
            "lmt_episode_max_pct": max((o.get("max_pct", float("nan")) for o in ep_fid.get("outputs", {}).values()),
                                       default=None),
            "lmt_heldout_mae_pct": {o: v.get("mae_pct") for o, v in (held.get("outputs") or {}).items()},
            "lmt_leaves": held.get("leaves"),
            "p50_ms": {m: round(1e3 * v["latency_s"]["p50"], 3) for m, v in meth.items() if "latency_s" in v},
            "errors": {m: v.get("errors") for m, v in meth.items()},
        }
        results.append(row)
        print(json.dumps(row, indent=1, default=str), flush=True)
    (out / "results.json").write_text(json.dumps(results, indent=1, default=str))
    print("\nalgo  task                       return  steps  LMT MAE % held-out  LMT MAE % (ep)  untrusted  max %   p50: "
          "lmt / shap_kernel / cfe / lime (ms)")
    for r in results:
        p = r["p50_ms"]
        held = max(r["lmt_heldout_mae_pct"].values(), default=float("nan"))
        print(f"{r['algo']:5s} {r['gym_id']:26s} {r['return_mean_5ep']:7.1f} {r['steps']:5d}  {held:18.2f}  "
              f"{r['lmt_episode_mae_pct'] or float('nan'):13.2f}  "
              f"{100 * (r['lmt_episode_untrusted_share'] or 0):8.1f}%  {r['lmt_episode_max_pct'] or float('nan'):6.1f}"
              f"  {p.get('lmt')} / {p.get('shap_kernel')} / {p.get('cfe')} / {p.get('lime')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
