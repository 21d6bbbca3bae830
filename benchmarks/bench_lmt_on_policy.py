"""Pareto curve of on-policy linear model trees: leaves -> untrusted share on held-out episodes -> step p50 -> build.

For one environment (``--env docking`` or ``pendulum``) and its shipped agent:

1. 20 held-out episodes (seeds ``--heldout-seed`` = 2 000 000 ...): the agent's states and actions there;
   and held-out fidelity states in the explainer's 80/20 mix (random states from their own stream, plus a
   quarter as many from the held-out episodes).
2. The on-policy training set (``xaiframe_lmt.on_policy.collect_on_policy``: agent, action-noise, kick and
   state-noise rows) is collected once, with the environment's on-policy settings (``--on-policy K=V,...``
   overrides them), next to ``--samples`` random states (default: the environment's ``n_samples``).
3. For each ``--leaves`` count: ``build_on_policy`` with the environment's other LMT defaults (OFS, weights,
   clipping), i.e. what ``LMTExplainer(on_policy=...)`` builds; then the share of held-out-episode steps where
   the tree is off by more than ``--threshold`` % of an action's range on any output, the held-out MAE (% of
   range) per output, ``explain(x)`` p50 over held-out states (the tree loaded into ``LMTExplainer``, as a run
   uses it) and the build time (refinement rounds included; the collection is printed once).
4. ``--baseline``: the same figures for today's default (no on-policy data: ``n_samples`` random states plus
   ``fit_episodes`` agent episodes), the step-latency peer of the same run. ``--tree T.json`` (repeatable):
   the same figures for saved trees, e.g. the shipped one.

    OMP_NUM_THREADS=1 python benchmarks/bench_lmt_on_policy.py --env docking --leaves 50,100,200,500,1000,2000,5000
        [--baseline [--baseline-params max_leaves=300,n_samples=150000]] [--tree plugins/lmt/trees/docking.json]
        [--on-policy episodes=400] [--json out.json]
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from xaiframe.core.explainer import FitData  # noqa: E402
from xaiframe.core.rollout import rollout_states, run_episode  # noqa: E402
from xaiframe.plugins import get_environment  # noqa: E402
from xaiframe_lmt.cli import parse_on_policy  # noqa: E402
from xaiframe_lmt.explainer import LMTExplainer  # noqa: E402
from xaiframe_lmt.heldout import held_out_rng  # noqa: E402
from xaiframe_lmt.on_policy import build_on_policy, collect_on_policy, resolve_on_policy  # noqa: E402
from xaiframe_lmt.serialize import load_tree, save_tree  # noqa: E402


def step_p50_us(tree, params: dict, agent, env, X: np.ndarray, steps: int) -> float:
    """``explain(x)`` median over ``steps`` held-out states, the tree loaded as a run loads it."""
    with tempfile.TemporaryDirectory() as d:
        p = save_tree(Path(d) / "t.json", tree)
        e = LMTExplainer(tree_path=str(p), n_samples=1000, feature_groups=params.get("feature_groups"),
                         clip_to_action_range=params.get("clip_to_action_range", True)).fit(agent, FitData(env))
    for x in X[:300]:
        e.explain(x)
    out = np.empty(steps)
    for i in range(steps):
        x = X[i % len(X)]
        t0 = time.perf_counter_ns()
        e.explain(x)
        out[i] = time.perf_counter_ns() - t0
    return float(np.median(out) / 1e3)


def evaluate(tree, held: tuple, mix: tuple, span: np.ndarray, threshold: float) -> dict:
    X, A = held
    gap = np.abs(tree.predict(X) - A) / span * 100.0
    Xm, Am = mix
    mae = (np.abs(tree.predict(Xm) - Am) / span * 100.0).mean(axis=0)
    st = tree.structure()
    return {"untrusted": float((gap > threshold).any(axis=1).mean()), "per_output": (gap > threshold).mean(0).tolist(),
            "gap_mean": float(gap.max(axis=1).mean()), "mae_pct": mae.tolist(), "leaves": st["leaves"],
            "min_depth": st["min_depth"], "max_depth": st["max_depth"]}


def row(label: str, r: dict, outs: tuple) -> str:
    per = " ".join(f"{o} {100 * v:.1f}" for o, v in zip(outs, r["per_output"]))
    mae = " ".join(f"{v:.2f}" for v in r["mae_pct"])
    return (f"| {label} | {r['leaves']} | {r['min_depth']}-{r['max_depth']} | **{100 * r['untrusted']:.1f} %** | {per} "
            f"| {mae} | {r['p50_us']:.1f} | {r['build_s']:.1f} |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="docking")
    p.add_argument("--leaves", default="50,100,200,500,1000,2000,5000")
    p.add_argument("--on-policy", default="", help="OnPolicySpec overrides, e.g. 'episodes=400,rounds=2'")
    p.add_argument("--samples", type=int, help="random training states (default: the environment's n_samples)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--heldout", type=int, default=20)
    p.add_argument("--heldout-seed", type=int, default=2_000_000)
    p.add_argument("--threshold", type=float, default=5.0, help="trust threshold, %% of the action range")
    p.add_argument("--steps", type=int, default=3000, help="explain() calls for the step p50")
    p.add_argument("--baseline", action="store_true", help="also the tree without on-policy data")
    p.add_argument("--baseline-params", default="", help="the baseline's LMT parameters over the environment's, "
                   "e.g. 'max_leaves=300,n_samples=150000' (docking before on-policy data)")
    p.add_argument("--tree", action="append", default=[], help="also measure this saved tree (repeatable)")
    p.add_argument("--json", help="write the figures to this JSON file")
    args = p.parse_args()
    torch.set_num_threads(1)
    print(f"load average at start: {os.getloadavg()}")
    spec = get_environment(args.env)
    env, agent = spec.make_env(), spec.load_agent()
    defaults = {**LMTExplainer().get_params(), **spec.explainer_defaults.get("lmt", {})}
    op = resolve_on_policy({**(defaults.get("on_policy") if isinstance(defaults.get("on_policy"), dict) else {}),
                            **parse_on_policy(args.on_policy)})
    n_rand = args.samples if args.samples is not None else int(defaults["n_samples"])
    low, high = np.asarray(env.action_low, float), np.asarray(env.action_high, float)
    span = np.where(high - low > 0, high - low, 1.0)
    outs = tuple(env.action_names)
    t0 = time.perf_counter()
    Xh = np.concatenate([run_episode(env, agent, args.heldout_seed + i).states for i in range(args.heldout)])
    held = (Xh, agent(Xh))
    n_mix = max(1000, int(round(0.2 * int(defaults["n_samples"]))))
    Xr_test = np.atleast_2d(env.sample_states(n_mix, held_out_rng(987_654)))
    pick = np.random.default_rng(1).choice(len(Xh), min(len(Xh), n_mix // 4), replace=False)
    Xm = np.concatenate([Xr_test, Xh[np.sort(pick)]])
    mix = (Xm, agent(Xm))
    print(f"{args.env}: {len(Xh)} held-out steps of {args.heldout} episodes (seeds {args.heldout_seed}...), "
          f"{len(Xm)} held-out fidelity states (80/20): {time.perf_counter() - t0:.1f} s")
    results: list[dict] = []
    header = ("| tree | leaves | depth | untrusted | untrusted per output % | held-out MAE % of range | "
              "step p50 µs | build s |\n| --- | --- | --- | --- | --- | --- | --- | --- |")
    lines = []

    def record(label: str, tree, build_s: float, extra: dict) -> None:
        r = {"tree": label, **evaluate(tree, held, mix, span, args.threshold), "build_s": build_s, **extra}
        r["p50_us"] = step_p50_us(tree, defaults, agent, env, Xh, args.steps)
        results.append(r)
        lines.append(row(label, r, outs))
        print(lines[-1], flush=True)

    if args.baseline:
        over = {k: int(v) for k, v in (kv.split("=") for kv in args.baseline_params.split(",") if kv.strip())}
        base = LMTExplainer(**{**spec.explainer_defaults.get("lmt", {}), "on_policy": None, "use_shipped": False,
                               "random_state": args.seed, **over})
        traj = rollout_states(env, agent, spec.fit_episodes, seed=args.seed + 100_000)
        t0 = time.perf_counter()
        base.fit(agent, FitData(env, trajectory_states=traj, env_name=args.env))
        record(f"no on-policy ({spec.fit_episodes} fit episodes{', ' + args.baseline_params if over else ''})",
               base.tree_model_,
               time.perf_counter() - t0, {"kind": "baseline"})
    for path in args.tree:
        tree, meta = load_tree(path, with_metadata=True)
        record(f"{path}", tree, float(meta.get("build_seconds", float("nan"))), {"kind": "saved",
                                                                                 "command": meta.get("command")})
    leaves = [int(v) for v in args.leaves.split(",") if v.strip()]
    if leaves:
        Xr = np.atleast_2d(env.sample_states(n_rand, np.random.default_rng(args.seed)))
        Yr = agent(Xr)
        fn = tuple(env.feature_names)
        frozen = [fn.index(f) for f in (defaults.get("exclude_features") or []) if f in fn]
        t0 = time.perf_counter()
        initial = collect_on_policy(env, agent, op, args.seed, frozen)
        collect_s = time.perf_counter() - t0
        print(f"on-policy collection: {len(initial[0])} states ({initial[0].summary()}) in {collect_s:.1f} s; "
              f"{n_rand} random states; spec {op}")
        for L in leaves:
            e = LMTExplainer(**{**defaults, "max_leaves": L, "tree_path": None})
            t0 = time.perf_counter()
            res = build_on_policy(agent, env, lambda e=e: e.make_tree(fn, outs, args.seed, (low, high)), op,
                                  args.seed, Xr, Yr, frozen=frozen, initial=initial)
            record(f"on-policy {L}", res.tree, time.perf_counter() - t0,
                   {"kind": "on_policy", "best_round": res.best_round, "history": res.history,
                    "collect_s": collect_s, "n_train": len(res.data)})
    print(f"\n{args.env}, threshold {args.threshold:g} %, {args.heldout} held-out episodes; MAE columns: "
          f"{', '.join(outs)}\n{header}\n" + "\n".join(lines))
    print(f"load average at end: {os.getloadavg()}")
    if args.json:
        Path(args.json).write_text(json.dumps({"env": args.env, "threshold_pct": args.threshold, "spec": vars(op),
                                               "n_random": n_rand, "results": results}, indent=1))


if __name__ == "__main__":
    main()
