"""Kernel SHAP per explanation: the native backend against the shap backend and the raw forward of the same rows.

For the shipped pendulum and docking agents, ``shap_kernel`` with its defaults (``random_state=0``: the
default k-means background, ``nsamples="auto"``, i.e. full enumeration: ``(2^M - 2) x 100`` rows) explains
``--states`` states sampled from the environment, once with ``backend="native"`` and once with
``backend="shap"``. Beside them, for the very rows the native backend evaluates for those states (every
coalition row and the one-row ``f(x)``), the forward alone:

* ``blackbox``: the agent's :class:`xaiframe.BlackBox` call (the NumPy float32 forward of
  :mod:`xaiframe_envs.numpy_policy` plus input/output checks and the action scaling): what any explainer
  pays per row;
* ``torch``: the bare ``torch.nn.Module`` forward under ``no_grad`` on a float32 tensor (the agents' forward
  before they moved to NumPy);
* ``numpy f32``: the bare NumPy float32 forward (``NumpyPolicy``, activations in place) on the same rows.

On docking, ``native 2 jobs`` is the native backend with ``n_jobs=2``: its coalition rows evaluated in two
blocks on two threads (target: ≤ 0.6x the numpy forward on an idle 2-core machine).

Each figure is the median over ``--runs`` runs (≥ 3) of the time per explanation, the five taking turns
within each run. The native fit includes ``import shap`` (the first fit in the process). Single-threaded (torch
and BLAS), in one process, so the ratios compare like with like. Issue targets: pendulum native ≤ 1.5x the
forward limit, docking native ≤ 1.05x the numpy float32 forward::

    python benchmarks/bench_shap_native.py [--states 100] [--runs 5] [--json]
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

import numpy as np  # noqa: E402
import torch  # noqa: E402

from xaiframe import FitData  # noqa: E402
from xaiframe.plugins import get_environment, load_agent  # noqa: E402
from xaiframe_envs.agent import load_numpy_policy, load_policy  # noqa: E402
from xaiframe_envs.docking.spec import DOCKING_AGENT  # noqa: E402
from xaiframe_envs.plugin import PENDULUM_AGENT  # noqa: E402
from xaiframe_shap.explainer import MIN_ROWS_PER_JOB, KernelShapExplainer  # noqa: E402
from xaiframe_shap.sampled import varying_features  # noqa: E402

AGENTS = {"pendulum": PENDULUM_AGENT, "docking": DOCKING_AGENT}


def _per_explanation(works: dict, n: int, runs: int) -> dict[str, float]:
    """Median over ``runs`` of the seconds per item of each ``work()`` doing ``n`` items.

    The works take turns within each run, so a load change on the machine hits them all alike.
    """
    times: dict[str, list[float]] = {k: [] for k in works}
    for _ in range(runs):
        for key, work in works.items():
            t = time.perf_counter()
            work()
            times[key].append((time.perf_counter() - t) / n)
    return {k: statistics.median(v) for k, v in times.items()}


def bench(env_name: str, n_states: int, runs: int) -> dict:
    env = get_environment(env_name).make_env()
    bb = load_agent(env_name)
    data = FitData(domain=env, env_name=env_name)
    t = time.perf_counter()
    native = KernelShapExplainer(random_state=0).fit(bb, data)
    fit_native = time.perf_counter() - t
    t = time.perf_counter()
    ref = KernelShapExplainer(random_state=0, backend="shap").fit(bb, data)
    fit_shap = time.perf_counter() - t
    X = env.sample_states(n_states, np.random.default_rng(1))
    # the rows the native backend evaluates per state: all coalition rows, then the one-row f(x)
    rows = [native.exact_.rows(x, varying_features(x, native.background_.data)) for x in X]
    n_rows = int(np.mean([len(r) for r in rows])) + 1
    rows32 = [r.astype(np.float32) for r in rows]
    x32 = [x[None, :].astype(np.float32) for x in X]
    net, _ = load_policy(AGENTS[env_name])
    npf, _ = load_numpy_policy(AGENTS[env_name])
    # the numpy forward is the same function as the agent (float32 rounding apart)
    np.testing.assert_allclose(npf(rows32[0].copy()), net(torch.from_numpy(rows32[0])).detach().numpy(), atol=1e-4)
    for e_nat, e_ref in zip([native.explain(x) for x in X[:3]], [ref.explain(x) for x in X[:3]]):
        scale = np.abs(e_ref.attributions).max()
        assert np.allclose(e_nat.attributions, e_ref.attributions, rtol=1e-9, atol=1e-9 * scale)

    def torch_fw():
        with torch.no_grad():
            for r, x in zip(rows32, x32):
                net(torch.from_numpy(x))
                net(torch.from_numpy(r))

    def numpy_fw():
        for r, x in zip(rows, X):
            npf(x[None, :])
            npf(r)  # from float64 rows: the cast is part of a float64 caller's cost

    def bb_fw():
        for r, x in zip(rows, X):
            bb(x)
            bb(r)

    res = {"env": env_name, "states": n_states, "runs": runs, "rows_per_explanation": n_rows,
           "fit_s": {"native": fit_native, "shap": fit_shap}}
    works = {"native_s": lambda: [native.explain(x) for x in X]}
    if n_rows >= 2 * 2 * MIN_ROWS_PER_JOB:  # enough rows for two threads to split
        native2 = KernelShapExplainer(random_state=0, n_jobs=2).fit(bb, data)
        works["native_2jobs_s"] = lambda: [native2.explain(x) for x in X]
    res.update(_per_explanation({**works,
                                 "shap_s": lambda: [ref.explain(x) for x in X],
                                 "torch_forward_s": torch_fw, "numpy_f32_forward_s": numpy_fw,
                                 "blackbox_forward_s": bb_fw}, n_states, runs))
    limit = min(res["torch_forward_s"], res["numpy_f32_forward_s"])
    res["ratios"] = {"native/shap": res["native_s"] / res["shap_s"],
                     "native/torch": res["native_s"] / res["torch_forward_s"],
                     "native/numpy_f32": res["native_s"] / res["numpy_f32_forward_s"],
                     "native/blackbox": res["native_s"] / res["blackbox_forward_s"],
                     "native/limit": res["native_s"] / limit,
                     "shap/limit": res["shap_s"] / limit}
    if "native_2jobs_s" in res:
        res["ratios"]["native_2jobs/numpy_f32"] = res["native_2jobs_s"] / res["numpy_f32_forward_s"]
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--states", type=int, default=0, help="states per run (default: 200 pendulum, 10 docking)")
    p.add_argument("--runs", type=int, default=5, help="runs per figure (the median is printed; at least 3)")
    p.add_argument("--envs", default="pendulum,docking")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = p.parse_args(argv)
    if args.runs < 3:
        p.error("--runs must be at least 3")
    torch.set_num_threads(1)
    out = []
    for env_name in args.envs.split(","):
        n = args.states or (200 if env_name == "pendulum" else 10)
        out.append(bench(env_name, n, args.runs))
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"Kernel SHAP per explanation, median of {args.runs} runs, one thread (torch {torch.__version__})")
    for r in out:
        ms = {k: 1e3 * r[k] for k in ("native_s", "shap_s", "torch_forward_s", "numpy_f32_forward_s",
                                      "blackbox_forward_s")}
        print(f"\n{r['env']}: {r['states']} states, {r['rows_per_explanation']} rows per explanation; "
              f"fit native {r['fit_s']['native']:.2f} s, shap {r['fit_s']['shap']:.2f} s")
        print(f"  native backend        {ms['native_s']:9.3f} ms")
        if "native_2jobs_s" in r:
            print(f"  native, n_jobs=2      {1e3 * r['native_2jobs_s']:9.3f} ms")
        print(f"  shap backend          {ms['shap_s']:9.3f} ms")
        print(f"  forward, BlackBox     {ms['blackbox_forward_s']:9.3f} ms")
        print(f"  forward, torch        {ms['torch_forward_s']:9.3f} ms")
        print(f"  forward, numpy f32    {ms['numpy_f32_forward_s']:9.3f} ms")
        print("  ratios: " + ", ".join(f"{k} {v:.2f}x" for k, v in r["ratios"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
