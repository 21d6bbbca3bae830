"""Amortized SHAP (``shap_amortized``) against exact native Kernel SHAP (``shap_kernel``) on docking.

On held-out docking agent-trajectory states (episodes with seeds ``900000 + j``, never trained on), in one
process, single-threaded (torch and BLAS):

* the step time of ``explain`` (p50 over ``--runs`` rounds of every state) of ``shap_amortized`` taking turns
  with the floor under it, the one-row black-box call ``f(x)`` that its efficiency normalisation needs, and
  then of ``shap_kernel`` (native backend, exact: 254 coalitions x 100 centres) on its own;
* the error of ``shap_amortized`` against ``shap_kernel``'s exact attributions on the same states: the mean
  absolute error as a percentage of the exact attributions' mean L1 norm (the issue's target, <= 5 %) and
  the L1 error (per state and output, the sum over features of the absolute errors, as a percentage of the
  same norm);
* with ``--train``: the training from scratch (``xaiframe train-amortized --env docking``'s recipe, seed 0)
  on one core, its wall and CPU time (issue target: <= 5 min), instead of loading the shipped weights.

The machine these figures come from is shared with other jobs: compare the ratios measured in the same run,
and read absolute times as upper bounds::

    python benchmarks/bench_shap_amortized.py [--states 100] [--runs 5] [--train] [--json]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from xaiframe_shap.explainer import KernelShapExplainer
from xaiframe_shap_amortized.cli import HOLDOUT_SEED_OFFSET
from xaiframe_shap_amortized.train_command import train_for_env
from xaiframe_shap_amortized.explainer import AmortizedShapExplainer
from xaiframe_shap_amortized.train import accuracy_report

from xaiframe import FitData
from xaiframe.plugins import get_environment
from xaiframe.core.rollout import rollout_states


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="docking", help="environment (default docking)")
    ap.add_argument("--states", type=int, default=100, help="held-out trajectory states (default 100)")
    ap.add_argument("--runs", type=int, default=5, help="timing rounds over all states, >= 3 (default 5)")
    ap.add_argument("--train", action="store_true", help="train from scratch on one core instead of loading")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args(argv)
    if args.runs < 3 or args.states < 1:
        ap.error("--runs must be at least 3 and --states at least 1")
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # only --train needs torch
        pass

    spec = get_environment(args.env)
    env, agent = spec.make_env(), spec.load_agent()
    training = None
    if args.train:
        cpu0, t0 = time.process_time(), time.perf_counter()
        amortized, _ = train_for_env(args.env, 0, progress=None)
        training = {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - cpu0,
                    "fit_wall_s": amortized.training_["total_time_s"],
                    "train_loop_s": amortized.training_["train_time_s"],
                    "n_states": amortized.training_["n_states"], "held_out": amortized.accuracy_}
    else:
        amortized = AmortizedShapExplainer(random_state=0).fit(agent, FitData(env, None, args.env))
    kernel = KernelShapExplainer(random_state=0).fit(agent, FitData(env))

    held = rollout_states(env, agent, 5, seed=HOLDOUT_SEED_OFFSET + 77)  # not the report's episodes either
    X = held[np.sort(np.random.default_rng(1).choice(len(held), min(args.states, len(held)), replace=False))]
    exact = np.stack([kernel.explain(x).attributions for x in X])  # (n, outputs, features)
    approx = np.stack([amortized.explain(x).attributions for x in X])
    report = accuracy_report(np.transpose(approx, (0, 2, 1)), np.transpose(exact, (0, 2, 1)), agent.output_names,
                             f"{len(X)} held-out {args.env} trajectory states")

    # the fast two take turns with each other, the exact one runs on its own: its 25 400-row batches evict the
    # agent's weights (640 KiB) from the caches, which would slow whatever is timed right after it
    groups = [{"shap_amortized": amortized.explain, "f(x) alone": lambda x: agent(x[None, :])},
              {"shap_kernel": kernel.explain}]
    times: dict[str, list[float]] = {k: [] for g in groups for k in g}
    for calls in groups:
        for _ in range(args.runs):
            for x in X:
                for name, fn in calls.items():
                    t = time.perf_counter_ns()
                    fn(x)
                    times[name].append((time.perf_counter_ns() - t) / 1e3)
    p50 = {k: statistics.median(v) for k, v in times.items()}
    out = {"env": args.env, "states": len(X), "runs": args.runs, "source": amortized.source_,
           "p50_us": p50, "kernel_over_amortized": p50["shap_kernel"] / p50["shap_amortized"],
           "amortized_over_fx": p50["shap_amortized"] / p50["f(x) alone"],
           "mae_pct_of_mean_l1": report["mae_pct_of_mean_l1"], "l1_error_pct": report["l1_error_pct"],
           "shipped_held_out": amortized.accuracy_, "training": training,
           "load_average": os.getloadavg()[0]}
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"{args.env}: {len(X)} held-out trajectory states, {args.runs} rounds, one thread "
          f"(load average {out['load_average']:.1f} on {os.cpu_count()} cores)")
    print(f"  step p50: shap_amortized {p50['shap_amortized']:.1f} µs, shap_kernel (native, exact) "
          f"{p50['shap_kernel']:.0f} µs ({out['kernel_over_amortized']:.0f}x); f(x) alone {p50['f(x) alone']:.1f} µs "
          f"(amortized = {out['amortized_over_fx']:.2f}x f(x))")
    print(f"  error vs exact Kernel SHAP: MAE {report['mae_pct_of_mean_l1']:.2f} % of the mean L1 norm "
          f"(target <= 5 %), L1 error {report['l1_error_pct']:.2f} %")
    if amortized.accuracy_:
        print(f"  the weights file's own held-out report: MAE {amortized.accuracy_['mae_pct_of_mean_l1']:.2f} %, "
              f"L1 error {amortized.accuracy_['l1_error_pct']:.2f} % ({amortized.accuracy_['n_states']} states)")
    if training:
        print(f"  training from scratch: {training['wall_s']:.0f} s wall, {training['cpu_s']:.0f} s CPU "
              f"(one thread; target <= 300 s), of which the network {training['train_loop_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
