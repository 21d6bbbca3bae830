"""Explanation latency of the LMT: one step (traversal, eq. 8/12 attributions, path, record) and batches.

Two trees: the pendulum agent's (3 features -> torque; the shipped tree, or a
fresh 220-leaf one with ``--leaves 220``) and a docking-shaped one (64 leaves,
9 features -> 5 outputs, fitted on the random 9-400-400-5 MLP). Figures:
``explain(x)`` p50/p95/p99 over ``--steps`` calls (after warm-up), the
vectorised ``explain_arrays`` and the record-building ``explain_batch`` in
states per second on 100 000 states. Thesis reference: 1.2 ms per LMT
explanation (Paper B Table 3).

    python benchmarks/bench_lmt_explain.py [--steps 20000] [--leaves 220]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from bench_lmt_data import random_mlp, random_mlp_data  # noqa: E402

import numpy as np  # noqa: E402


def latency(explainer, X: np.ndarray, steps: int) -> np.ndarray:
    for x in X[:500]:
        explainer.explain(x)
    out = np.empty(steps)
    for i in range(steps):
        x = X[i % len(X)]
        t0 = time.perf_counter_ns()
        explainer.explain(x)
        out[i] = time.perf_counter_ns() - t0
    return out * 1e-3


def throughput(fn, X: np.ndarray, repeats: int = 3) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(X)
        best = min(best, time.perf_counter() - t0)
    return len(X) / best


def report(label: str, explainer, X: np.ndarray, steps: int) -> tuple[float, float]:
    lat = latency(explainer, X, steps)
    arr = throughput(explainer.explain_arrays, X)
    rec = throughput(explainer.explain_batch, X[:20_000], repeats=1)
    s = explainer.tree_model_.structure()
    print(f"{label}: {s['leaves']} leaves, depth {s['min_depth']}-{s['max_depth']}, "
          f"{explainer.tree_model_.n_outputs_} output(s)")
    print(f"  explain(x): p50 {np.percentile(lat, 50):.1f} µs, p95 {np.percentile(lat, 95):.1f} µs, "
          f"p99 {np.percentile(lat, 99):.1f} µs, mean {lat.mean():.1f} µs over {steps} calls")
    print(f"  explain_arrays: {arr:,.0f} states/s (100 000 states)   explain_batch (records): {rec:,.0f} states/s")
    return float(np.percentile(lat, 50)), arr


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--leaves", type=int, default=None, help="build a fresh pendulum tree with this many leaves")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from xaiframe import BlackBox, BoxDomain, FitData
    from xaiframe.plugins import get_environment
    from xaiframe.rollout import rollout_states
    from xaiframe_lmt.explainer import LMTExplainer

    results = []
    spec = get_environment("pendulum")
    env = spec.make_env()
    agent = spec.load_agent()
    params = {} if args.leaves is None else {"max_leaves": args.leaves}
    traj = rollout_states(env, agent, 5, seed=100_000)
    e = LMTExplainer(**params).fit(agent, FitData(env, traj, env_name="pendulum"))
    X = env.sample_states(100_000, np.random.default_rng(0))
    results.append(report(f"pendulum ({e.source_} tree)", e, X, args.steps))

    f = random_mlp(0)
    names = ("x~", "y~", "psi~", "u", "v", "r", "l", "d_obs", "psi~_obs")
    outs = ("f1", "f2", "f3", "a1", "a2")
    bb = BlackBox.from_callable(f, names, outs, name="random MLP")
    dom = BoxDomain(names, outs, [-1.0] * 9, [1.0] * 9, [-1.0] * 5, [1.0] * 5)
    d = LMTExplainer(max_leaves=64, n_samples=100_000,
                     feature_groups={"Distance": ["x~", "y~"], "Heading": ["psi~"], "Obstacle": ["d_obs", "psi~_obs"],
                                     "Velocity": ["u", "v", "r"]}).fit(bb, FitData(dom))
    Xd = random_mlp_data(100_000, data_seed=5)[0]
    results.append(report("docking-shaped (random 9-400-400-5 MLP, feature groups on)", d, Xd, args.steps))

    worst_p50 = max(r[0] for r in results)
    worst_thr = min(r[1] for r in results)
    print(f"\ntargets: one-step p50 <= 50 µs -> worst {worst_p50:.1f} µs: {'PASS' if worst_p50 <= 50 else 'FAIL'}; "
          f"batched >= 100 000 states/s -> worst {worst_thr:,.0f}/s: {'PASS' if worst_thr >= 1e5 else 'FAIL'}")
    print(f"thesis reference (Paper B Table 3): 1.2 ms per LMT explanation -> {1200 / worst_p50:.0f}x faster")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
