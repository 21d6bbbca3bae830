"""Native LIME against the lime package and against the model-evaluation limit, on docking (issue 15, part 2).

The shipped docking agent (``xaiframe.plugins.load_agent("docking")``), the
explainer fitted with the environment's LIME defaults (5 000 samples, 2 000
background states, trajectory states from ``--fit-episodes`` seeded
episodes). Per state, each of the three is timed ``--repeats`` times (median
taken), in the same process, one thread:

* ``native``: ``LimeExplainer(backend="native")`` (the default) — one
  neighbourhood for all outputs, one forward, one ridge solve for all outputs;
* ``lime``: ``LimeExplainer(backend="lime")`` — the lime package's
  ``explain_instance`` once per output, xaiframe's wrapper sharing one
  neighbourhood (and one forward) among the outputs;
* ``lime direct``: the lime package as a user calls it: a
  ``LimeTabularExplainer`` on the same background and settings,
  ``explain_instance`` once per output with a predict function for that output
  (regression mode explains one output a call), so one neighbourhood and one
  forward per output;
* ``limit``: what any LIME must do — one forward of a 5 000-row neighbourhood
  (the one native drew for that state) through the black box, plus one
  weighted ridge solve per output (centring, weighted Gram, ``np.linalg.solve``),
  i.e. 5 solves for docking's 5 outputs.

Prints the median over states of the per-state medians and the ratios
``native / limit`` (target ≤ 1.3) and ``lime direct / native`` (target ≥ 5)::

    python benchmarks/bench_lime_native.py [--states 20] [--repeats 3] [--json]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from xaiframe import FitData  # noqa: E402
from xaiframe.plugins import get_environment, get_explainer, load_agent  # noqa: E402
from xaiframe.core.rollout import rollout_states, run_episode  # noqa: E402


def _median_time(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def _limit(bb, states: np.ndarray, Z: np.ndarray, w: np.ndarray) -> None:
    """One forward of the neighbourhood plus one weighted ridge solve (alpha 1, intercept) per output."""
    Y = np.asarray(bb(states), dtype=np.float64)
    sw = w.sum()
    for o in range(Y.shape[1]):
        zbar, ybar = (w @ Z) / sw, (w @ Y[:, o]) / sw
        Zc = Z - zbar
        WZ = Zc * w[:, None]
        np.linalg.solve(Zc.T @ WZ + np.eye(Z.shape[1]), WZ.T @ (Y[:, o] - ybar))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--states", type=int, default=20, help="docking steps explained (spread over one episode)")
    p.add_argument("--repeats", type=int, default=3, help="runs per state and method (median taken; ≥ 3)")
    p.add_argument("--seed", type=int, default=1000, help="episode seed")
    p.add_argument("--fit-episodes", type=int, default=3, help="episodes whose states the explainers fit on")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    repeats = max(3, args.repeats)

    spec = get_environment("docking")
    env, bb = spec.make_env(), load_agent("docking")
    traj = rollout_states(env, bb, args.fit_episodes, seed=args.seed + 100_000)
    data = FitData(domain=env, trajectory_states=traj, env_name="docking")
    ep = run_episode(env, bb, seed=args.seed).states
    X = ep[np.linspace(0, len(ep) - 1, min(args.states, len(ep))).astype(int)]
    cls = get_explainer("lime")
    kwargs = {**spec.explainer_defaults.get("lime", {}), "random_state": 0}
    native = cls(**kwargs, backend="native").fit(bb, data)
    lime = cls(**kwargs, backend="lime").fit(bb, data)
    n = int(native.num_samples)
    say = (lambda *a: None) if args.json else (lambda *a: print(*a, file=sys.stderr, flush=True))
    say(f"docking: {len(X)} states, {n} samples, {len(bb.output_names)} outputs, {len(bb.feature_names)} features; "
        f"{repeats} runs per state; torch threads {torch.get_num_threads()}")

    from lime.lime_tabular import LimeTabularExplainer

    direct = LimeTabularExplainer(native.background_, mode="regression", feature_names=list(bb.feature_names),
                                  feature_selection="none", random_state=0)
    outputs = [lambda S, o=o: bb(S)[:, o] for o in range(len(bb.output_names))]

    def lime_direct(x: np.ndarray) -> None:
        for f in outputs:
            direct.explain_instance(x, f, num_features=len(bb.feature_names), num_samples=n)

    rows = {"native": [], "lime": [], "lime_direct": [], "limit": []}
    for x in X:
        Z, states = native.native_.draw(np.random.default_rng(0), x, n)
        w = native.native_.kernel(np.sqrt(((Z - Z[0]) ** 2).sum(axis=1)))
        rows["limit"].append(_median_time(lambda: _limit(bb, states, Z, w), repeats))
        rows["native"].append(_median_time(lambda: native.explain(x), repeats))
        rows["lime"].append(_median_time(lambda: lime.explain(x), repeats))
        rows["lime_direct"].append(_median_time(lambda: lime_direct(x), repeats))
    med = {k: float(np.median(v)) for k, v in rows.items()}
    out = {"env": "docking", "n_states": int(len(X)), "num_samples": n, "repeats": repeats,
           "loadavg_1min": os.getloadavg()[0], "nproc": os.cpu_count(),
           "median_s": med, "native_over_limit": med["native"] / med["limit"],
           "lime_over_native": med["lime"] / med["native"],
           "lime_direct_over_native": med["lime_direct"] / med["native"],
           "targets": {"native_over_limit": 1.3, "lime_direct_over_native": 5.0}}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for k in ("limit", "native", "lime", "lime_direct"):
            print(f"{k:11s} {med[k] * 1e3:8.2f} ms per explanation (median of per-state medians)")
        print(f"native / limit = {out['native_over_limit']:.2f}x (target <= 1.3x); "
              f"lime direct / native = {out['lime_direct_over_native']:.1f}x (target >= 5x); "
              f"lime backend / native = {out['lime_over_native']:.1f}x; "
              f"1-min load {out['loadavg_1min']:.2f} on {out['nproc']} cores")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
