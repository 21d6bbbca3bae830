"""explain-dataset throughput on docking states: the in-process loop vs 1 and 2 Ray workers, and a cost model.

Generates ``--states`` docking trajectory states by running the shipped agent (seeded episodes from 500000,
away from the fit episodes), fits each method once as ``xaiframe explain-dataset`` does (the docking defaults,
seed 0, the docking fit episodes; ``--fit-episodes`` shrinks them for a quick run), then measures in one run:

* ``shap_kernel`` (default parameters) over all the states with :func:`xaiframe.dataset.explain_dataset` --
  the whole path, parquet shards and manifest included -- on the local backend (the in-process loop), on an
  embedded Ray with 1 worker and with 2 workers, taking turns on ``--rounds`` slices of the states so a load
  change hits the three alike (Ray start-up is timed apart, not in the throughput);
* Ray's overhead per state: (1-worker time - in-process time) / states, and in % of the in-process time;
* Ray's per-task overhead: the round trip of an empty task (1 worker, ``--empty-tasks`` tasks);
* each method's per-state cost (lmt, cfe, lime, shap_kernel): the median ``latency_s`` of an in-process
  explain-dataset run over the first ``--cost-states`` states;

and from those a cost model (:func:`cost_model`, at explain-dataset's default chunk of 1000 states): states
per hour per core for each method (3600 s / (per-state cost + task overhead / chunk)), and the cores that
explain one million docking states in one hour, at perfect scaling and at the 2-worker efficiency measured
here. ``--model-from out.json`` prints the model of an earlier run's figures. Everything single-threaded (BLAS and torch), like Ray's workers::

    python benchmarks/bench_explain_dataset.py [--states 20000] [--chunk 1000] [--json out.json]
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import json
import math
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from xaiframe.cli.common import make_explainer
from xaiframe.dataset import DEFAULT_CHUNK, explain_dataset, read_results
from xaiframe.distributed import open_backend
from xaiframe.core.explainer import FitData
from xaiframe.plugins import get_environment
from xaiframe.core.rollout import run_episode
from xaiframe.core.threads import limit_threads

METHODS = ("lmt", "cfe", "lime", "shap_kernel")
STATE_SEED = 500_000


def _noop(task, shared):
    return task


def docking_states(env, agent, n: int) -> np.ndarray:
    """The first ``n`` states of seeded agent episodes (seeds 500000, 500001, ...)."""
    parts, total, seed = [], 0, STATE_SEED
    while total < n:
        ep = run_episode(env, agent, seed)
        parts.append(ep.states)
        total += len(ep.states)
        seed += 1
    return np.concatenate(parts)[:n]


def timed_run(X, explainer, backend, chunk: int, out: Path) -> float:
    t0 = time.perf_counter()
    m = explain_dataset(X, explainer, out, backend=backend, chunk=chunk, progress=False, log=lambda _m: None)
    dt = time.perf_counter() - t0
    bad = [s for s in m["shards"] if s["status"] != "done"]
    if bad:
        raise SystemExit(f"{len(bad)} shards failed: {bad[0]['error']}")
    return dt


def cost_model(res: dict, chunk: int) -> dict:
    """States per hour per core and cores for 1 M states in 1 h, per method, from the measured figures.

    A core explains a state in its per-state cost plus its share of the task's round trip (``empty_task_s /
    chunk``): ``3600 / that`` states per hour. The cores for 10^6 states in 3600 s are ``10^6 / (states per hour
    per core x efficiency)``, rounded up, at a perfect efficiency and at the 2-worker efficiency measured here
    (speedup of 2 workers over 1, divided by 2).
    """
    efficiency = min(1.0, res["speedup_2_vs_1"] / 2)
    methods = {}
    for m, c in res["per_state_s"].items():
        per_state = c + res["empty_task_s"] / chunk
        per_hour_core = 3600 / per_state
        methods[m] = {"per_state_s": per_state, "states_per_hour_per_core": per_hour_core,
                      "cores_for_1M_per_hour_ideal": math.ceil(1e6 / per_hour_core),
                      "cores_for_1M_per_hour_measured": math.ceil(1e6 / (per_hour_core * efficiency))}
    return {"chunk": chunk, "task_overhead_s": res["empty_task_s"], "scaling_efficiency": efficiency,
            "methods": methods}


def print_cost_model(model: dict) -> None:
    print(f"cost model (chunk {model['chunk']}: task overhead {model['task_overhead_s'] * 1e3:.2f} ms / "
          f"{model['chunk']} states; 2-worker scaling efficiency {model['scaling_efficiency']:.2f}):")
    for m, v in model["methods"].items():
        print(f"  {m:12s} {v['per_state_s'] * 1e3:9.3f} ms/state {v['states_per_hour_per_core']:>14,.0f} states/h/core"
              f" -> {v['cores_for_1M_per_hour_ideal']:>5,} cores for 1 M states in 1 h "
              f"({v['cores_for_1M_per_hour_measured']:,} at the measured efficiency)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--states", type=int, default=20_000, help="docking states for the shap_kernel throughput")
    p.add_argument("--chunk", type=int, default=None, help="states per shard (default: states / (20 x rounds), 10 to 1000)")
    p.add_argument("--cost-states", type=int, default=200, help="states per method for the per-state costs")
    p.add_argument("--empty-tasks", type=int, default=400, help="empty Ray tasks for the per-task overhead")
    p.add_argument("--fit-episodes", type=int, default=None, help="fit episodes (default: docking's own, 200)")
    p.add_argument("--rounds", type=int, default=3,
                   help="slices of the states; in-process, 1 and 2 Ray workers take turns on each (default 3)")
    p.add_argument("--model-chunk", type=int, default=DEFAULT_CHUNK,
                   help=f"chunk size the cost model assumes (default {DEFAULT_CHUNK}, explain-dataset's default)")
    p.add_argument("--model-from", type=Path, default=None, metavar="JSON",
                   help="print the cost model of an earlier run's --json figures and stop")
    p.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    args = p.parse_args()
    if args.model_from is not None:
        print_cost_model(cost_model(json.loads(args.model_from.read_text()), args.model_chunk))
        return
    limit_threads(1)
    chunk = args.chunk or max(10, min(1000, args.states // (20 * args.rounds)))
    spec = get_environment("docking")
    env, agent = spec.make_env(), spec.load_agent()
    fit_episodes = spec.fit_episodes if args.fit_episodes is None else args.fit_episodes
    t0 = time.perf_counter()
    X = docking_states(env, agent, max(args.states, args.cost_states))
    print(f"{len(X):,} docking states from agent episodes in {time.perf_counter() - t0:.1f} s")
    from xaiframe.core.rollout import rollout_states

    traj = rollout_states(env, agent, fit_episodes, seed=100_000) if fit_episodes else None
    fitted = {}
    for m in METHODS:
        e = make_explainer(spec, m, {}, seed=0, domain=env)
        t0 = time.perf_counter()
        e.fit(agent, FitData(domain=env, trajectory_states=traj, env_name=spec.name))
        fitted[m] = e
        print(f"fitted {m} in {time.perf_counter() - t0:.1f} s")
    res: dict = {"states": args.states, "chunk": chunk, "fit_episodes": fit_episodes,
                 "load_average_start": os.getloadavg()[0], "per_state_s": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        with open_backend("local") as local:
            for m in METHODS:  # per-state costs, in process
                timed_run(X[:args.cost_states], fitted[m], local, chunk, tmp / f"cost-{m}")
                lat = read_results(tmp / f"cost-{m}")["latency_s"]  # the explain call alone
                res["per_state_s"][m] = float(statistics.median(lat))
                print(f"{m:12s} per state {res['per_state_s'][m] * 1e3:9.3f} ms (median of {len(lat)})")
        res.update(local_s=0.0, ray1_s=0.0, ray2_s=0.0, ray1_start_s=[], ray2_start_s=[])
        equal = True
        for r, part in enumerate(np.array_split(np.arange(args.states), args.rounds)):
            Xs = X[part]  # the three take turns on each slice, so a load change hits them alike
            with open_backend("local") as local:
                res["local_s"] += timed_run(Xs, fitted["shap_kernel"], local, chunk, tmp / f"local{r}")
            for workers in (1, 2):
                t0 = time.perf_counter()
                with open_backend("ray", workers=workers) as ray_backend:
                    res[f"ray{workers}_start_s"].append(time.perf_counter() - t0)
                    if workers == 1 and r == 0:
                        list(ray_backend.run(_noop, list(range(20))))  # the worker process is up and warm
                        t0 = time.perf_counter()
                        outs = list(ray_backend.run(_noop, list(range(args.empty_tasks))))
                        res["empty_task_s"] = (time.perf_counter() - t0) / len(outs)
                        print(f"empty Ray task round trip: {res['empty_task_s'] * 1e3:.2f} ms")
                    res[f"ray{workers}_s"] += timed_run(Xs, fitted["shap_kernel"], ray_backend, chunk,
                                                        tmp / f"ray{workers}-{r}")
            a = read_results(tmp / f"local{r}").drop(columns=["latency_s", "worker"])
            b = read_results(tmp / f"ray2-{r}").drop(columns=["latency_s", "worker"])
            equal = equal and bool(a.equals(b))
            print(f"round {r + 1}/{args.rounds} ({len(Xs)} states): in process {res['local_s']:.1f} s, Ray 1 worker "
                  f"{res['ray1_s']:.1f} s, Ray 2 workers {res['ray2_s']:.1f} s so far")
        res["ray_equals_local"] = equal
    res["load_average_end"] = os.getloadavg()[0]
    n = args.states
    res["throughput_states_per_s"] = {"in_process": n / res["local_s"], "ray_1": n / res["ray1_s"],
                                      "ray_2": n / res["ray2_s"]}
    res["speedup_2_vs_1"] = res["ray1_s"] / res["ray2_s"]
    res["ray_overhead_per_state_s"] = (res["ray1_s"] - res["local_s"]) / n
    res["ray_overhead_pct"] = 100 * (res["ray1_s"] - res["local_s"]) / res["local_s"]
    res["cost_model"] = cost_model(res, args.model_chunk)
    t = res["throughput_states_per_s"]
    print(f"\nthroughput (states/s): in process {t['in_process']:.2f}, Ray 1 worker {t['ray_1']:.2f}, "
          f"Ray 2 workers {t['ray_2']:.2f}; 2 workers / 1 = {res['speedup_2_vs_1']:.2f}x")
    print(f"Ray overhead per state: {res['ray_overhead_per_state_s'] * 1e3:+.2f} ms = {res['ray_overhead_pct']:+.1f} % "
          f"of the in-process time; results Ray == local: {res['ray_equals_local']}")
    print_cost_model(res["cost_model"])
    print(f"load average: {res['load_average_start']:.2f} at the start, {res['load_average_end']:.2f} at the end "
          f"({os.cpu_count()} CPUs)")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
