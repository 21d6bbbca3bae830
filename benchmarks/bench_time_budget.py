"""Deadline-aware explainers on docking: what each built-in does with ``time_budget_s`` of 20 and 50 ms.

States: ``--states`` steps spread over one seeded episode of the shipped
docking agent; explainers fitted with the environment's defaults
(``spec.explainer_defaults``, trajectory states from ``--fit-episodes``
seeded episodes). Per budget it prints, per method, the mean and p95 of the
explanation's own elapsed time against the budget and the share of
explanations that met it (10 % + 2 ms, :mod:`xaiframe.core.budget`); for
``shap_kernel`` the coalitions evaluated and the honesty of the standard
error: the true RMS error against full enumeration (the no-budget shap
answer on the same state) divided by the estimate, and the share of states
where that ratio lies in [0.5, 2]; for ``lime`` the samples drawn and the
local fit's R²; for ``cfe`` how many searches completed and found a valid
counterfactual. The no-budget latency of each method is printed first for
contrast. Single-threaded (torch and BLAS), as a live worker is::

    python benchmarks/bench_time_budget.py [--states 50] [--budgets 0.02,0.05] [--json]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from xaiframe import FitData  # noqa: E402
from xaiframe.plugins import get_environment, get_explainer  # noqa: E402
from xaiframe.core.rollout import rollout_states, run_episode  # noqa: E402

METHODS = ("shap_kernel", "lime", "cfe", "lmt")


def _fit(name: str, spec, bb, data):
    cls = get_explainer(name)
    kwargs = {**spec.explainer_defaults.get(name, {})}
    if "random_state" in cls.param_names() and name in ("shap_kernel", "lime"):
        kwargs.setdefault("random_state", 0)
    t = time.perf_counter()
    est = cls(**kwargs).fit(bb, data)
    return est, time.perf_counter() - t


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--states", type=int, default=50, help="docking steps explained (spread over one episode)")
    p.add_argument("--budgets", default="0.02,0.05", help="comma-separated budgets in seconds")
    p.add_argument("--seed", type=int, default=1000, help="episode seed")
    p.add_argument("--fit-episodes", type=int, default=3, help="episodes whose states the explainers fit on")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1: as a live worker)")
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    budgets = [float(b) for b in args.budgets.split(",") if b]
    methods = [m for m in args.methods.split(",") if m]

    spec = get_environment("docking")
    env, bb = spec.make_env(), spec.load_agent()
    traj = rollout_states(env, bb, args.fit_episodes, seed=args.seed + 100_000)
    data = FitData(domain=env, trajectory_states=traj, env_name="docking")
    ep = run_episode(env, bb, seed=args.seed).states
    X = ep[np.linspace(0, len(ep) - 1, min(args.states, len(ep))).astype(int)]
    say = (lambda *a: None) if args.json else (lambda *a: print(*a, file=sys.stderr, flush=True))
    say(f"docking: {len(X)} states from a {len(ep)}-step episode; nproc {os.cpu_count()}, torch threads "
        f"{torch.get_num_threads()}")

    out: dict = {"env": "docking", "n_states": int(len(X)), "nproc": os.cpu_count(),
                 "torch_threads": torch.get_num_threads(), "no_budget": {}, "budgets": {}}
    fitted, reference = {}, {}
    for name in methods:
        est, fit_s = _fit(name, spec, bb, data)
        fitted[name] = est
        t = time.perf_counter()
        reference[name] = [est.explain(x) for x in X]
        per = (time.perf_counter() - t) / len(X)
        out["no_budget"][name] = {"mean_s": per, "fit_s": fit_s}
        say(f"{name:12s} fitted in {fit_s:.1f} s; no budget: {per * 1e3:.1f} ms per explanation")

    for budget in budgets:
        res: dict = {}
        for name in methods:
            est = fitted[name].set_params(time_budget_s=budget)  # on the fitted explainer, as a live engine does
            expls = [est.explain(x) for x in X]
            est.set_params(time_budget_s=None)
            el = np.array([e.extras["elapsed_s"] for e in expls])
            row = {"mean_elapsed_s": float(el.mean()), "p95_elapsed_s": float(np.percentile(el, 95)),
                   "max_elapsed_s": float(el.max()),
                   "budget_met_rate": float(np.mean([e.extras["budget_met"] for e in expls]))}
            q = [e.extras["quality"] for e in expls]
            if name == "shap_kernel":
                est_se = np.array([d["std_error"] for d in q])
                true = np.array([np.sqrt(np.mean((e.attributions - r.attributions) ** 2))
                                 for e, r in zip(expls, reference[name])])
                exact = np.array([d["exact"] for d in q])
                ratio = np.where(est_se > 0, true / np.where(est_se > 0, est_se, 1.0), np.nan)
                sampled = ~exact
                row.update({"coalitions_mean": float(np.mean([d["n_coalitions"] for d in q])),
                            "coalitions_min": int(min(d["n_coalitions"] for d in q)),
                            "coalitions_max": int(max(d["n_coalitions"] for d in q)),
                            "exact_rate": float(exact.mean()),
                            "std_error_mean": float(est_se.mean()), "true_error_mean": float(true.mean()),
                            "ratio_median": float(np.nanmedian(ratio)) if sampled.any() else None,
                            "honest_rate": float(np.mean((ratio[sampled] >= 0.5) & (ratio[sampled] <= 2.0)))
                            if sampled.any() else None,
                            "exact_error_max": float(true[exact].max()) if exact.any() else None})
            elif name == "lime":
                row.update({"samples_mean": float(np.mean([d["n_samples"] for d in q])),
                            "samples_min": int(min(d["n_samples"] for d in q)),
                            "r2_mean": float(np.mean([np.mean(d["r2"]) for d in q])),
                            "r2_no_budget_mean": float(np.mean([np.mean(r.extras["score"]) for r in reference[name]])),
                            "coef_se_median": float(np.median([np.median(d["coef_std_error"]) for d in q]))})
            elif name == "cfe":
                row.update({"complete_rate": float(np.mean([d["complete"] for d in q])),
                            "found_rate": float(np.mean([e.found for e in expls])),
                            "found_no_budget_rate": float(np.mean([r.found for r in reference[name]])),
                            "leaves_searched_mean": float(np.mean([d["leaves_searched"] for d in q]))})
            res[name] = row
        out["budgets"][f"{budget:g}"] = res

    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    for b, res in out["budgets"].items():
        print(f"\nbudget {float(b) * 1e3:g} ms")
        for name, r in res.items():
            head = (f"  {name:12s} elapsed mean {r['mean_elapsed_s'] * 1e3:6.1f} ms  p95 {r['p95_elapsed_s'] * 1e3:6.1f} ms"
                    f"  max {r['max_elapsed_s'] * 1e3:6.1f} ms  met {r['budget_met_rate']:.0%}")
            if name == "shap_kernel":
                honest = "-" if r["honest_rate"] is None else f"{r['honest_rate']:.0%}"
                med = "-" if r["ratio_median"] is None else f"{r['ratio_median']:.2f}"
                head += (f"\n               coalitions {r['coalitions_mean']:.0f} ({r['coalitions_min']}-{r['coalitions_max']}),"
                         f" exact {r['exact_rate']:.0%}; SE estimate {r['std_error_mean']:.4g} vs true RMS error "
                         f"{r['true_error_mean']:.4g}; true/estimate median {med}, within 2x on {honest} of states")
            elif name == "lime":
                head += (f"\n               samples {r['samples_mean']:.0f} (min {r['samples_min']}), R² {r['r2_mean']:.3f} "
                         f"(no budget {r['r2_no_budget_mean']:.3f}), median coefficient SE {r['coef_se_median']:.3g}")
            elif name == "cfe":
                head += (f"\n               complete {r['complete_rate']:.0%}, found {r['found_rate']:.0%} (no budget "
                         f"{r['found_no_budget_rate']:.0%}), leaves searched {r['leaves_searched_mean']:.1f}")
            print(head)
    return 0


if __name__ == "__main__":
    sys.exit(main())
