"""Explanation latency of the LMT: one step (traversal, eq. 8/12 attributions, path, record) and batches.

Two trees: the pendulum agent's (3 features -> torque; the shipped tree, or a
fresh 220-leaf one with ``--leaves 220``) and a docking-shaped one (64 leaves,
9 features -> 5 outputs, fitted on the random 9-400-400-5 MLP). Figures:
``explain(x)`` p50/p95/p99 over ``--steps`` calls (after warm-up), the
vectorised ``explain_arrays`` and the record-building ``explain_batch`` in
states per second on 100 000 states. Thesis reference: 1.2 ms per LMT
explanation (Paper B Table 3).

Then the issue's batch target: ``explain_arrays`` (best of 5, 100 000 states)
of the docking tree that ``bench_lmt_lightgbm.py`` fits (300 leaves, docking
OFS, the shipped agent's actions on sampled docking states; the states are
cached in ``--cache``) against >= 2 M states/s (``--skip-docking`` to leave it out).

    python benchmarks/bench_lmt_explain.py [--steps 20000] [--leaves 220] [--skip-docking]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from bench_lmt_data import docking_data, random_mlp, random_mlp_data  # noqa: E402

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
    fn(X[:1000])  # compiled kernels load (or compile) on first use: not timed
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
    ap.add_argument("--skip-docking", action="store_true", help="leave out the 300-leaf docking tree's batch rate")
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "xaiframe-bench-docking"),
                    help="where the sampled docking states are kept between runs (shared with bench_lmt_lightgbm.py)")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from xaiframe import BlackBox, BoxDomain, FitData
    from xaiframe.plugins import get_environment
    from xaiframe.core.rollout import rollout_states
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
    if not args.skip_docking:
        docking_rate(args.cache)
    return 0


def docking_rate(cache: str) -> float:
    """``explain_arrays`` of bench_lmt_lightgbm.py's docking tree on 100 000 docking states vs the 2 M/s target."""
    from xaiframe_envs.docking.spec import DOCKING_SPEC
    from xaiframe_lmt.attributions import explain_arrays
    from xaiframe_lmt.tree import LinearModelTree

    X, Y, Xt, _ = docking_data(100_000, 20_000, cache=cache)
    d = DOCKING_SPEC.explainer_defaults["lmt"]
    tree = LinearModelTree(max_leaves=300, ofs=d["ofs"], exclude_features=d["exclude_features"],
                           feature_names=list(DOCKING_SPEC.make_env().feature_names), random_state=0).fit(X, Y)
    const = ~np.any(tree.tree_.coef != 0.0, axis=2)[tree.tree_.apply(Xt)]
    Xd = np.concatenate([Xt] * (100_000 // len(Xt) + 1))[:100_000]
    rate = throughput(lambda A: explain_arrays(tree.trees_, A), Xd, repeats=5)
    print(f"\ndocking tree ({tree.structure()['leaves']} leaves, 5 outputs, {100 * const.mean():.0f} % constant leaf "
          f"functions): explain_arrays {rate / 1e6:.2f} M states/s (best of 5, 100 000 states) -> target >= 2 M "
          f"states/s: {'PASS' if rate >= 2e6 else 'FAIL'}")
    return rate


if __name__ == "__main__":
    raise SystemExit(main())
