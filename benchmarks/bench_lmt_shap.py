"""``lmt_shap`` on docking: step latency, distance to ``shap_kernel`` (exact, on the agent) and faithfulness.

One ``compare`` run through the library with ``lmt``, ``lmt_shap`` and ``shap_kernel`` on the same episode(s):
each gets the environment's defaults as ``compare`` gives them: on docking ``lmt`` its shipped 1 000-leaf tree and
``lmt_shap`` its own shipped tree (5 000 leaves, trained on interventional hybrids too; ``--tree`` gives both one
file), ``lmt_shap`` also ``shap_kernel``'s docking background parameters (the same weighted k-means background:
same states, seed and k-means), ``shap_kernel`` enumerates every coalition (its default ``nsamples="auto"`` at 9
features). Printed, with the machine's load:

* step p50/p95 of each method (the runner's timed ``explain``), and ``lmt_shap`` / ``lmt``, ``shap_kernel`` /
  ``lmt_shap`` ratios from the same run (target: ``lmt_shap`` p50 <= 50 us);
* relative L1 distance ``sum |phi_lmt_shap - phi_shap_kernel| / sum |phi_shap_kernel|`` over the steps where
  ``lmt_shap`` is trusted (its tree within ``--threshold`` % of the agent's action range on every output):
  pooled over those steps and the median step (target <= 5 %), and on every step;
* the faithfulness correlation on the black box of each method (``--metrics fast``; target: ``lmt_shap``
  within 0.05 of ``shap_kernel``);
* how often ``lmt_shap`` enumerated clipped games (the saturation that costs it time) and whether every step
  was exact.

    OMP_NUM_THREADS=1 python benchmarks/bench_lmt_shap.py [--seed 1000000] [--episodes 1] [--steps N]
        [--tree TREE.json] [--out DIR] [--json out.json] [--from-run DIR]
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from xaiframe.plugins import get_environment  # noqa: E402
from xaiframe.run.runner import compare  # noqa: E402
from xaiframe_lmt import load_tree  # noqa: E402



def shapley_from_game(v: np.ndarray, F: int) -> np.ndarray:
    """Shapley values ``(O, F)`` of a game given on every coalition ``v (2^F, O)`` (bit ``f`` = feature ``f``)."""
    masks = (np.arange(1 << F)[:, None] >> np.arange(F)) & 1
    size = masks.sum(axis=1)
    fact = np.array([math.factorial(k) for k in range(F + 1)], dtype=float)
    phi = np.zeros((v.shape[1], F))
    for i in range(F):
        S = np.flatnonzero(masks[:, i] == 0)
        phi[:, i] = (fact[size[S]] * fact[F - size[S] - 1] / fact[F]) @ (v[S | (1 << i)] - v[S])
    return phi


def game_check(run_dir: Path, env: str, rec: dict, n_check: int, threshold: float) -> dict:
    """Brute force on ``n_check`` of the run's states: the tree's and the agent's game on every coalition x the
    saved background, against ``lmt_shap``'s and ``shap_kernel``'s records, and how often the tree is trusted on
    the hybrid points the game evaluates."""
    spec = get_environment(env)
    agent = spec.load_agent()
    tree = load_tree(run_dir / "fitted" / "lmt_shap.tree.json")
    lmt_tree = load_tree(run_dir / "fitted" / "lmt.tree.json")
    same_tree = all(np.array_equal(a.coef, b.coef) and np.array_equal(a.threshold, b.threshold, equal_nan=True)
                    for a, b in zip(tree.trees_, lmt_tree.trees_))
    with np.load(run_dir / "fitted" / "lmt_shap.background.npz") as z:
        bg, w = np.asarray(z["data"]), np.asarray(z["weights"])
    w = w / w.sum()
    features, outputs = list(tree.feature_names_), list(tree.output_names_)
    F = len(features)
    m = spec.make_env()
    span = np.asarray(m.action_high, float) - np.asarray(m.action_low, float)
    steps = np.unique(np.linspace(0, len(rec["lmt_shap"]) - 1, n_check).astype(int))
    err_tree, l1_agent, untrusted = [], [], []
    masks = ((np.arange(1 << F)[:, None] >> np.arange(F)) & 1).astype(bool)
    for r in steps:
        x = rec["lmt_shap"].loc[r, [f"state.{f}" for f in features]].to_numpy(dtype=float)
        Z = np.where(masks[:, None, :], x[None, None, :], bg[None]).reshape(-1, F)
        Yt, Ya = tree.predict(Z), agent(Z)
        untrusted.append(float((np.abs(Yt - Ya) / span > threshold).any(axis=1).mean()))
        phi_t = shapley_from_game(np.einsum("skO,k->sO", Yt.reshape(1 << F, len(bg), -1), w), F)
        phi_a = shapley_from_game(np.einsum("skO,k->sO", Ya.reshape(1 << F, len(bg), -1), w), F)
        err_tree.append(float(np.abs(phi_t - attributions(rec["lmt_shap"].loc[[r]], outputs, features)[0]).max()))
        sk = attributions(rec["shap_kernel"].loc[[r]], outputs, features)[0]
        l1_agent.append(float(np.abs(phi_a - sk).sum() / max(np.abs(sk).sum(), 1e-300)))
    return {"checked_steps": len(steps), "same_tree_as_lmt": bool(same_tree),
            "lmt_shap_vs_brute_force_max_abs": max(err_tree),
            "shap_kernel_vs_brute_force_agent_rel_l1_max": max(l1_agent),
            "hybrid_points_untrusted_share": float(np.mean(untrusted))}


def params_for(env: str, tree: str | None) -> dict[str, dict]:
    """Parameters over the environment's defaults: ``lmt_shap`` takes ``lmt``'s tree parameters and
    ``shap_kernel``'s background there, then its own section (``EnvSpec.defaults_for``; docking: its own shipped
    tree with hybrids); ``--tree`` gives both tree methods one file."""
    return {} if tree is None else {"lmt_shap": {"tree_path": tree}, "lmt": {"tree_path": tree}}


def attributions(rec: pd.DataFrame, outputs: list[str], features: list[str]) -> np.ndarray:
    return rec[[f"attr.{o}.{f}" for o in outputs for f in features]].to_numpy().reshape(len(rec), len(outputs), -1)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="docking", help="environment (default docking; pendulum works too)")
    p.add_argument("--seed", type=int, default=1_000_000, help="seed of the first episode and of the explainers")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--steps", type=int, default=None, help="at most this many steps per episode (default: all)")
    p.add_argument("--tree", default=None, help="a saved tree for lmt and lmt_shap (default: the environment's)")
    p.add_argument("--threshold", type=float, default=5.0, help="trust threshold, %% of an action's range")
    p.add_argument("--out", default=None, help="run folder (default: a temporary one)")
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")
    p.add_argument("--check-steps", type=int, default=10, help="states checked by brute force (0: none)")
    p.add_argument("--from-run", default=None, help="read the figures of a run folder this script made, no new run")
    args = p.parse_args()

    t0 = time.perf_counter()
    if args.from_run:
        run_dir = Path(args.from_run)
        summary = json.loads((run_dir / "summary.json").read_text())
    else:
        out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_lmt_shap_"))
        summary, run_dir = compare(args.env, ["lmt", "lmt_shap", "shap_kernel"], params=params_for(args.env, args.tree),
                                   out_dir=out, seed=args.seed, episodes=args.episodes, max_steps=args.steps,
                                   trust_threshold=args.threshold / 100.0, metrics="fast", progress=False,
                                   overwrite=True)
    wall = time.perf_counter() - t0
    load = os.getloadavg()
    rec = {m: pd.read_csv(run_dir / "records" / f"{m}.csv") for m in ("lmt", "lmt_shap", "shap_kernel")}
    run = json.loads((run_dir / "run.json").read_text())
    features, outputs = list(run["feature_names"]), list(run["action_names"])
    a_ls = attributions(rec["lmt_shap"], outputs, features)
    a_sk = attributions(rec["shap_kernel"], outputs, features)
    trusted = rec["lmt_shap"]["trusted"].to_numpy() == 1
    diff = np.abs(a_ls - a_sk).sum(axis=(1, 2))
    norm = np.abs(a_sk).sum(axis=(1, 2))
    per_step = np.divide(diff, norm, out=np.full_like(diff, np.nan), where=norm > 0)
    methods = summary["methods"]
    lat = {m: methods[m]["latency_s"] for m in rec}
    faith = {m: (methods[m].get("faithfulness") or {}).get("correlation", float("nan")) for m in rec}
    extras = [json.loads(e) if isinstance(e, str) and e else {} for e in rec["lmt_shap"]["extras"]]
    enumerated = np.array([e.get("enumerated_points", np.nan) for e in extras], dtype=float)
    exact = all(e.get("exact", False) for e in extras)
    tree = methods["lmt"].get("tree", {})
    fig = {
        "env": args.env, "seed": args.seed, "episodes": args.episodes, "steps": len(trusted), "wall_s": wall,
        "load_avg_1_5_15": load, "tree": {"source": tree.get("source"), **(methods["lmt"].get("fidelity") or {})
                                          .get("structure", {})},
        "p50_us": {m: 1e6 * lat[m]["p50"] for m in lat}, "p95_us": {m: 1e6 * lat[m]["p95"] for m in lat},
        "trusted_share": float(trusted.mean()),
        "rel_l1_trusted_pooled": float(diff[trusted].sum() / norm[trusted].sum()) if trusted.any() else float("nan"),
        "rel_l1_trusted_median": float(np.nanmedian(per_step[trusted])) if trusted.any() else float("nan"),
        "rel_l1_all_pooled": float(diff.sum() / norm.sum()),
        "faithfulness_correlation": faith, "enumerated_points_per_step": float(np.nanmean(enumerated)),
        "every_step_exact": bool(exact), "run_dir": str(run_dir),
    }
    if args.check_steps > 0:
        fig["brute_force"] = game_check(run_dir, args.env, rec, args.check_steps, args.threshold / 100.0)
    p50 = fig["p50_us"]
    print(f"{args.env}, seed {args.seed}, {fig['steps']} steps, {wall:.0f} s wall, load {load[0]:.2f} {load[1]:.2f} "
          f"{load[2]:.2f}; tree: {fig['tree']}")
    for m in rec:
        print(f"  {m:12s} step p50 {p50[m]:10.1f} us   p95 {fig['p95_us'][m]:10.1f} us   "
              f"faithfulness corr {faith[m]:.3f}")
    print(f"  ratios (same run): lmt_shap / lmt {p50['lmt_shap'] / p50['lmt']:.1f}x, "
          f"shap_kernel / lmt_shap {p50['shap_kernel'] / p50['lmt_shap']:.1f}x")
    print(f"  lmt_shap trusted on {100 * fig['trusted_share']:.1f} % of steps; relative L1 to shap_kernel on them: "
          f"pooled {100 * fig['rel_l1_trusted_pooled']:.1f} %, median step {100 * fig['rel_l1_trusted_median']:.1f} %"
          f" (all steps pooled {100 * fig['rel_l1_all_pooled']:.1f} %)")
    print(f"  clipped games enumerated per step: {fig['enumerated_points_per_step']:.0f}; every step exact: {exact}")
    if "brute_force" in fig:
        b = fig["brute_force"]
        print(f"  brute force on {b['checked_steps']} states (2^{len(features)} coalitions x the "
              f"background): lmt_shap vs the tree's game max |diff| {b['lmt_shap_vs_brute_force_max_abs']:.2e}; "
              f"shap_kernel vs the agent's game max rel L1 {b['shap_kernel_vs_brute_force_agent_rel_l1_max']:.2e}; "
              f"same tree as lmt: {b['same_tree_as_lmt']}; the tree is off the agent by more than the threshold on "
              f"{100 * b['hybrid_points_untrusted_share']:.1f} % of the hybrid points the game evaluates")
    verdicts = [("step p50 <= 50 us", p50["lmt_shap"] <= 50.0),
                ("relative L1 on trusted steps <= 5 %", fig["rel_l1_trusted_pooled"] <= 0.05),
                ("faithfulness correlation within 0.05 of shap_kernel",
                 abs(faith["lmt_shap"] - faith["shap_kernel"]) <= 0.05)]
    for what, ok in verdicts:
        print(f"  {'PASS' if ok else 'FAIL'}: {what}")
    if args.json:
        Path(args.json).write_text(json.dumps(fig, indent=2, default=float))


if __name__ == "__main__":
    main()
