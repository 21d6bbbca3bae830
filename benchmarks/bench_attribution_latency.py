"""Per-step latency of the Kernel SHAP and LIME explainers on one seeded Pendulum episode.

The shipped agent drives ``PendulumEnv`` from ``reset(seed)``; every visited
state is explained by each method with its default configuration. Prints fit
time (library import excluded), and mean / p50 / p95 / max explanation time per step, plus the largest
efficiency gap for SHAP (``|sum φ - (f(x) - E[f])|``) and the median LIME fit
score. Single-threaded unless told otherwise::

    OMP_NUM_THREADS=1 python benchmarks/bench_attribution_latency.py [--steps 200] [--seed 1000]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import lime.lime_tabular  # noqa: E402,F401  (imported up front so fit times exclude import time)
import numpy as np  # noqa: E402
import shap  # noqa: E402,F401
import torch  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from xaiframe import FitData  # noqa: E402
from xaiframe.core.rollout import run_episode  # noqa: E402
from xaiframe_envs.plugin import PENDULUM_SPEC  # noqa: E402
from xaiframe_lime.explainer import LimeExplainer  # noqa: E402
from xaiframe_shap.explainer import KernelShapExplainer  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=200, help="episode steps to explain (default: the whole episode)")
    p.add_argument("--seed", type=int, default=1000, help="episode seed")
    p.add_argument("--random-state", type=int, default=0, help="explainers' random_state")
    p.add_argument("--methods", default="shap_kernel,lime")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    env = PENDULUM_SPEC.make_env()
    agent = PENDULUM_SPEC.load_agent()
    states = run_episode(env, agent, seed=args.seed, max_steps=args.steps).states
    data = FitData(env, env_name="pendulum")
    makers = {"shap_kernel": KernelShapExplainer, "lime": LimeExplainer}
    results = {}
    for name in [m.strip() for m in args.methods.split(",") if m.strip()]:
        if name not in makers:
            p.error(f"unknown method {name!r}; choose from {sorted(makers)}")
        t0 = time.perf_counter()
        est = makers[name](random_state=args.random_state).fit(agent, data)
        fit_s = time.perf_counter() - t0
        times, extra = [], []
        for x in tqdm(states, desc=name, file=sys.stderr, disable=args.no_progress, leave=False):
            t = time.perf_counter()
            e = est.explain(x)
            times.append(time.perf_counter() - t)
            if name == "shap_kernel":
                extra.append(float(np.max(np.abs(e.attributions.sum(1) - (e.prediction - e.base_values)))))
            else:
                extra.append(float(np.min(e.extras["score"])))
        t = np.asarray(times)
        results[name] = {
            "fit_s": fit_s, "steps": len(t), "total_s": float(t.sum()), "mean_s": float(t.mean()),
            "p50_s": float(np.percentile(t, 50)), "p95_s": float(np.percentile(t, 95)), "max_s": float(t.max()),
            **({"max_efficiency_gap": max(extra)} if name == "shap_kernel" else {"median_local_r2": float(np.median(extra))}),
        }
    if args.json:
        print(json.dumps({"env": "pendulum", "seed": args.seed, "threads": torch.get_num_threads(), **results}))
        return 0
    print(f"pendulum, episode seed {args.seed}, {len(states)} steps, torch threads {torch.get_num_threads()}")
    print(f"{'method':<13}{'fit':>9}{'mean':>10}{'p50':>10}{'p95':>10}{'max':>10}{'total':>9}  note")
    for name, r in results.items():
        note = (f"max |efficiency gap| {r['max_efficiency_gap']:.1e}" if "max_efficiency_gap" in r
                else f"median local R² {r['median_local_r2']:.3f}")
        print(f"{name:<13}{r['fit_s']:>8.2f}s{r['mean_s'] * 1e3:>8.1f}ms{r['p50_s'] * 1e3:>8.1f}ms"
              f"{r['p95_s'] * 1e3:>8.1f}ms{r['max_s'] * 1e3:>8.1f}ms{r['total_s']:>8.2f}s  {note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
