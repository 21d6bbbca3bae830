"""Counterfactual explanations (``cfe``, Paper E): latency, validity and feasibility against the issue's targets.

Pendulum (the shipped PPO agent; trees of ``--leaves`` leaves, 220 as in the
thesis) in three set-ups: the tree on engineered features ``(theta,
theta_dot)`` (feature map ``pendulum_angle``), the tree on ``(x, y,
theta_dot)`` with the circle constraint enforced, and the same tree with the
constraint only checked. The states explained are drawn from the agent's own
trajectories (seeds not used for fitting). A docking-shaped case: a 300-leaf
tree over 9 features and 5 outputs fitted to the random 9-400-400-5 MLP of
``bench_lmt_data.py`` (standing in for the docking policy), explaining states
drawn uniformly in its box. Docking with the shipped agent (issue 25 item 3): the
cfe as ``xaiframe compare --env docking`` fits it (the environment's defaults,
its 200 fit episodes from seed 100 000), explaining ``--states`` states drawn
from the held-out episodes 2 000 000-2 000 019, once with the local
correction (the default) and once without (``correction_rounds=0``).

Figures per set-up: wall-clock latency per ``explain(x)`` with one valid
counterfactual requested (p50/p95/p99/max over the states, after a warm-up;
everything included: black-box calls, search, record), the CPU time's p50
(the machine is shared, see the load average printed), leaves searched,
validity share (default threshold: 10 % of the action range), feasibility
share (``x^2 + y^2 = 1`` within 1e-6), and whether every reported
counterfactual action equals the black box's at the counterfactual state.
Thesis reference (Paper E Table 1): 0.21 s (pendulum, 220 leaves) and
0.036 s (docking, 312 leaves) per counterfactual on an i9-9980HK.

Also printed: the distance of the best counterfactual (L1 in units of each
feature's range, the objective's, in the black box's features) and which stage
found it (``tree``: the leaf's own function; ``correction``: the local model of
the black box, :mod:`xaiframe_cfe.correction`).

    python benchmarks/bench_cfe.py [--states 200] [--leaves 220] [--no-docking]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from bench_lmt_data import random_mlp  # noqa: E402  (sets the single-thread variables)

import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

from xaiframe import BlackBox, BoxDomain, FitData  # noqa: E402
from xaiframe.plugins import get_environment  # noqa: E402
from xaiframe.core.rollout import rollout_states  # noqa: E402
from xaiframe.run.trust import gaps  # noqa: E402
from xaiframe_cfe import CounterfactualExplainer  # noqa: E402

TARGET_P50_MS, TARGET_P95_MS, TARGET_VALIDITY = 5.0, 20.0, 0.95
#: issue 25 item 3: docking counterfactual validity (today 43-47 %) and latency
TARGET_DOCKING_VALIDITY, TARGET_DOCKING_P50_MS = 0.90, 5.0


def run(est: CounterfactualExplainer, black_box: BlackBox, X: np.ndarray, warmup: int = 20) -> dict:
    for x in X[:warmup]:
        est.explain(x)
    wall, cpu, found, feasible, leaves, own, on_circle, moves_tip = [], [], [], [], [], [], [], []
    dist, stage, bb_states = [], [], []
    span = np.asarray(black_box_span(est), dtype=np.float64)
    atol = np.maximum(1e-5 * (est.action_high_ - est.action_low_), 1e-6)
    for x in X:
        t0, c0 = time.perf_counter(), time.process_time()
        ex = est.explain(x)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        found.append(ex.found)
        leaves.append(ex.extras["leaves_searched"])
        bb_states.append(ex.extras["black_box_states"])
        if ex.found:
            dist.append(float(np.sum(np.abs(ex.best.delta_state) / span)))
            stage.append(ex.extras["details"][0]["stage"])
        for c in ex.counterfactuals:
            # to 1e-5 of the action range: the float32 docking agent's answer depends on the batch it is in
            # (up to 1.5e-6 of the range between a one-row and a batched call)
            own.append(np.allclose(c.cf_action, black_box(c.cf_state)[0], rtol=1e-5, atol=atol))
        if ex.found:
            feasible.append(ex.best.feasible)
            if black_box.n_features == 3:
                s = ex.best.cf_state
                on_circle.append(abs(s[0] ** 2 + s[1] ** 2 - 1.0) <= 1e-6)
                moves_tip.append(bool(np.any(np.abs(ex.best.delta_state[:2]) > 1e-9)))
    wall_ms = np.array(wall) * 1e3
    return {"p50": np.percentile(wall_ms, 50), "p95": np.percentile(wall_ms, 95), "p99": np.percentile(wall_ms, 99),
            "max": wall_ms.max(), "cpu_p50": np.percentile(np.array(cpu) * 1e3, 50), "validity": np.mean(found),
            "feasibility": np.mean(feasible) if feasible else float("nan"),
            "on_circle": np.mean(on_circle) if on_circle else float("nan"), "leaves": np.mean(leaves),
            "moves_tip": np.mean(moves_tip) if moves_tip else float("nan"),
            "tip_on_circle": (np.mean(np.array(on_circle)[np.array(moves_tip)]) if any(moves_tip) else float("nan")),
            "black_box_own": bool(all(own)), "n": len(X), "n_cf": len(own),
            "dist_median": float(np.median(dist)) if dist else float("nan"),
            "corrected": float(np.mean([s == "correction" for s in stage])) if stage else float("nan"),
            "bb_states": float(np.mean(bb_states))}


def black_box_span(est: CounterfactualExplainer) -> np.ndarray:
    """Each black-box feature's range (the domain's box), the unit of the reported distances."""
    return np.maximum(est.state_high_ - est.state_low_, 1e-12)


def report(name: str, r: dict, n_leaves: int, check_latency: bool = True) -> list[tuple[str, bool]]:
    print(f"\n{name}  (tree: {n_leaves} leaves)")
    print(f"  latency per counterfactual: p50 {r['p50']:.2f} ms, p95 {r['p95']:.2f} ms, p99 {r['p99']:.2f} ms, "
          f"max {r['max']:.2f} ms (CPU p50 {r['cpu_p50']:.2f} ms) over {r['n']} states")
    print(f"  leaves searched (mean) {r['leaves']:.2f}; valid {100 * r['validity']:.1f} %; "
          f"feasible (flag) {100 * r['feasibility']:.1f} %"
          + (f"; on the circle within 1e-6 {100 * r['on_circle']:.1f} %" if np.isfinite(r["on_circle"]) else ""))
    print(f"  distance (L1, feature ranges) median {r['dist_median']:.3f}; found by the local correction "
          f"{100 * r['corrected']:.1f} %; black-box states per explanation {r['bb_states']:.1f}")
    print(f"  every reported counterfactual action is the black box's own: {r['black_box_own']} ({r['n_cf']} checked)")
    checks = [(f"{name}: black-box actions", r["black_box_own"])]
    if check_latency:
        checks += [(f"{name}: p50 <= {TARGET_P50_MS:g} ms", r["p50"] <= TARGET_P50_MS),
                   (f"{name}: p95 <= {TARGET_P95_MS:g} ms", r["p95"] <= TARGET_P95_MS)]
    return checks


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=200)
    ap.add_argument("--leaves", type=int, default=220)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-docking", action="store_true", help="skip the docking agent (200 fit episodes, ~1 min)")
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores (single-threaded run)")
    checks: list[tuple[str, bool]] = []

    # ---------------------------------------------------------------- pendulum
    spec = get_environment("pendulum")
    env, bb = spec.make_env(), spec.load_agent()
    fit_traj = rollout_states(env, bb, 5, seed=100_000)
    pool = rollout_states(env, bb, 10, seed=5_000)
    X = pool[np.random.default_rng(args.seed).choice(len(pool), args.states, replace=False)]
    data = FitData(env, fit_traj, "pendulum")
    setups = [
        ("pendulum, engineered features (theta, theta_dot)",
         dict(feature_map="pendulum_angle", check_constraints="pendulum_circle")),
        ("pendulum, (x, y, theta_dot) + circle constraint enforced", dict(constraints="pendulum_circle")),
        ("pendulum, (x, y, theta_dot), constraint only checked", dict(check_constraints="pendulum_circle")),
    ]
    results = {}
    for name, params in setups:
        t0 = time.perf_counter()
        est = CounterfactualExplainer(max_leaves=args.leaves, random_state=args.seed, **params).fit(bb, data)
        fit_s = time.perf_counter() - t0
        r = run(est, bb, X)
        results[name] = r
        checks += report(name + f", fit {fit_s:.1f} s", r, est.index_.n_leaves)
        checks.append((f"{name}: validity >= {100 * TARGET_VALIDITY:g} %", r["validity"] >= TARGET_VALIDITY))
    eng, con, raw = (results[n] for n, _ in setups)
    checks.append(("pendulum feasibility 100 % with engineered features", eng["on_circle"] == 1.0))
    checks.append(("pendulum feasibility 100 % with the constraint", con["on_circle"] == 1.0))
    print(f"\n  infeasible share without map or constraint: {100 * (1 - raw['on_circle']):.1f} % of the "
          f"counterfactuals; {100 * raw['moves_tip']:.1f} % of them move the tip (x or y), and of those "
          f"{100 * (1 - raw['tip_on_circle']):.1f} % are infeasible (thesis: most are infeasible); the rest "
          "change only theta_dot")

    # ------------------------------------------------------- docking-shaped MLP
    names, outs = tuple(f"s{i}" for i in range(9)), tuple(f"a{i}" for i in range(5))
    mlp = BlackBox.from_callable(random_mlp(0), names, outs, name="random 9-400-400-5 MLP")
    dom = BoxDomain(names, outs, -np.ones(9), np.ones(9), -np.ones(5), np.ones(5))
    t0 = time.perf_counter()
    est = CounterfactualExplainer(max_leaves=300, random_state=args.seed).fit(mlp, FitData(dom))
    fit_s = time.perf_counter() - t0
    Xm = dom.sample_states(args.states, np.random.default_rng(args.seed + 1))
    r = run(est, mlp, Xm)
    checks += report(f"9 -> 5 random MLP, fit {fit_s:.1f} s", r, est.index_.n_leaves)

    if not args.no_docking:
        checks += docking(args)

    print()
    for what, ok in checks:
        print(f"{'PASS' if ok else 'FAIL'}  {what}")
    return 0 if all(ok for _, ok in checks) else 1


def docking(args) -> list[tuple[str, bool]]:
    """The shipped docking agent, cfe fitted as ``compare`` fits it; with and without the local correction."""
    spec = get_environment("docking")
    env, bb = spec.make_env(), spec.load_agent()
    t0 = time.perf_counter()
    data = FitData(env, rollout_states(env, bb, spec.fit_episodes, seed=100_000), "docking")
    pool = rollout_states(env, bb, 20, seed=2_000_000)
    X = pool[np.random.default_rng(args.seed).choice(len(pool), min(args.states, len(pool)), replace=False)]
    est = CounterfactualExplainer(random_state=args.seed, **spec.explainer_defaults.get("cfe", {})).fit(bb, data)
    print(f"\ndocking: {spec.fit_episodes} fit episodes and the fit took {time.perf_counter() - t0:.1f} s; states "
          f"outside the domain's box in some feature: {100 * np.mean(np.any((X < env.state_low) | (X > env.state_high), axis=1)):.0f} %")
    checks: list[tuple[str, bool]] = []
    r = run(est, bb, X)
    checks += report("docking agent, local correction on (default)", r, est.index_.n_leaves, check_latency=False)
    checks += [(f"docking: validity >= {100 * TARGET_DOCKING_VALIDITY:g} %", r["validity"] >= TARGET_DOCKING_VALIDITY),
               (f"docking: p50 <= {TARGET_DOCKING_P50_MS:g} ms", r["p50"] <= TARGET_DOCKING_P50_MS)]
    print(f"  tree: {est.summary_extras()['tree_source']}, {untrusted_share(est, bb, env, X):.1f} % of the states "
          "untrusted (tree off the agent by > 5 % of an action's range)")
    est.set_params(correction_rounds=0)
    r0 = run(est, bb, X)
    checks += report("docking agent, correction off (correction_rounds=0)", r0, est.index_.n_leaves,
                     check_latency=False)
    # the tree cfe searched before it took lmt's shipped one: 64 leaves of sampled and trajectory states
    own = CounterfactualExplainer(random_state=args.seed, use_shipped=False,
                                  **spec.explainer_defaults.get("cfe", {})).fit(bb, data)
    r1 = run(own, bb, X)
    report("docking agent, its own 64-leaf tree (use_shipped=False; the default before)", r1, own.index_.n_leaves,
           check_latency=False)
    print(f"  tree: {own.summary_extras()['tree_source']}, {untrusted_share(own, bb, env, X):.1f} % of the states "
          "untrusted")
    return checks


def untrusted_share(est: CounterfactualExplainer, bb, env, X: np.ndarray) -> float:
    """% of the states where the searched tree (clipped to the action range) is off the agent by more than 5 % of
    an action's range: the trust monitor's test at the factual state."""
    lo, hi = np.asarray(env.action_low), np.asarray(env.action_high)
    _, pct = gaps(np.clip(est.tree_.predict(X), lo, hi), bb(X), lo, hi)
    return 100 * float(np.mean(pct.max(axis=1) > 5.0))


if __name__ == "__main__":
    raise SystemExit(main())
