"""The LMT builder beside LightGBM's linear trees, measured in the same run (issue 15, part 4).

Every measurement runs in its own fresh Python process (one thread), so CPU
time and peak RSS (the process's ``VmHWM``) are the method's own:

* **docking data**: ``--n`` (100 000) states drawn with the docking
  environment's ``sample_states``, labelled by the shipped agent (5 actions),
  20 000 held-out states of the same kind; ``--leaves`` (300) leaves. The
  LMT with its defaults (``screen_features="auto"``: 4 of the 9 features get
  the full search at each node) and exhaustive (``screen_features=None``)
  against LightGBM. Figures: CPU seconds (best of ``--repeats``),
  held-out MAE in % of each output's range (mean and per output), ratios.
* **30 features**: the same data plus 21 uniform noise features.
* **1 M rows**: peak RSS of a fit on 1 000 000 rows of the docking-shaped
  random 9-400-400-5 MLP (``bench_lmt_data``; sampling 1 M docking states
  would take minutes), next to the RSS with only the data loaded.
* **batch explanations**: ``explain_arrays`` states/s of a docking tree (the
  docking OFS, ``l`` excluded, 300 leaves, fitted here) on 100 000 docking
  states beside the shipped pendulum tree on 100 000 pendulum states.

LightGBM (``pip install lightgbm`` into the venv; not a project dependency):
with ``linear_tree=True`` its first tree has constant leaves, so one real
linear tree is a negligible first tree (learning rate 1e-10) and one tree
fitted from it (learning rate 1); one model per output; ``num_leaves`` =
``--leaves``, ``min_data_in_leaf`` 20, one thread. Its leaf models use only
the features split on along the branch.

Before the timed fits, each LMT child fits a 4-leaf tree on 2 000 rows (not
timed): it imports numba and loads the compiled split kernels
(``xaiframe_lmt.split_kernels``; the first build ever on a machine compiles
them, about a second per kernel, cached on disk afterwards).

``--compare-src DIR`` also times the LMT of another checkout (``DIR/plugins/lmt``,
e.g. ``git worktree add /tmp/before <commit>``) in the same run: before/after.

    python benchmarks/bench_lmt_lightgbm.py [--repeats 3] [--skip-1m] [--compare-src /tmp/before] [--exhaustive-30]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from bench_lmt_data import docking_data, mae_pct, random_mlp_data_chunked  # noqa: E402

import numpy as np  # noqa: E402

#: the child process: fit one method on saved arrays, print CPU seconds (best of repeats), predictions, peak RSS
CHILD = r"""
import json, os, resource, sys, time
sys.path[:0] = json.loads(os.environ["BENCH_SYS_PATH"])
import numpy as np
def hwm_mib():
    # this process's own peak RSS: ru_maxrss would also carry the parent's peak at fork (Linux keeps it across exec)
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
spec = json.loads(sys.argv[1])
d = spec["dir"]
X = np.load(os.path.join(d, spec["x"]))
Y = np.load(os.path.join(d, spec["y"]))
Xt = np.load(os.path.join(d, spec["xt"])) if spec.get("xt") else None
loaded = hwm_mib()
if spec["method"] == "lmt":
    from xaiframe_lmt.tree import LinearModelTree
    import scipy.sparse  # noqa: F401 - the first node search of older checkouts imports it; not the fit's cost
    # warm-up, not timed: loads numba and the split kernels (the first build on a machine also compiles them,
    # ~1 s per kernel, then cached on disk) - a per-process start-up cost, like LightGBM's import
    LinearModelTree(max_leaves=4, random_state=0, **spec.get("params", {})).fit(X[:2000], Y[:2000])
    def fit():
        return LinearModelTree(max_leaves=spec["leaves"], random_state=0, **spec.get("params", {})).fit(X, Y)
    predict = lambda m, A: m.predict(A)
else:
    import lightgbm as lgb
    def fit():
        models = []
        for o in range(Y.shape[1]):
            params = {"objective": "regression", "linear_tree": True, "num_leaves": spec["leaves"],
                      "min_data_in_leaf": 20, "num_threads": 1, "verbose": -1, "seed": 0}
            models.append(lgb.train(params, lgb.Dataset(X, Y[:, o], params={"verbose": -1}), num_boost_round=2,
                                    callbacks=[lgb.reset_parameter(learning_rate=[1e-10, 1.0])]))
        return models
    predict = lambda ms, A: np.column_stack([m.predict(A) for m in ms])
best = float("inf")
for _ in range(spec["repeats"]):
    c = time.process_time()
    model = fit()
    best = min(best, time.process_time() - c)
if Xt is not None:
    np.save(os.path.join(d, spec["out"]), predict(model, Xt))
print(json.dumps({"cpu": best, "loaded_mib": loaded, "peak_mib": hwm_mib()}))
"""


def run_child(spec: dict, src: str | None = None) -> dict:
    """One fit in a fresh single-threaded process; ``src``: a checkout whose ``plugins/lmt`` is imported instead."""
    paths: list[str] = []
    if src is not None:
        shadow = Path(spec["dir"]) / f"shadow-{abs(hash(src))}"
        shadow.mkdir(exist_ok=True)
        link = shadow / "xaiframe_lmt"
        if not link.exists():
            link.symlink_to(Path(src).resolve() / "plugins" / "lmt")
        paths.append(str(shadow))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
           "BENCH_SYS_PATH": json.dumps(paths)}
    res = subprocess.run([sys.executable, "-c", CHILD, json.dumps(spec)], capture_output=True, text=True, env=env)
    if res.returncode != 0:
        raise RuntimeError(f"{spec['method']} child failed:\n{res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def fit_row(label: str, spec: dict, Yt: np.ndarray, src: str | None = None) -> dict:
    spec = {**spec, "out": f"pred-{abs(hash(label))}.npy"}
    r = run_child(spec, src)
    r["mae"] = mae_pct(Yt, np.load(Path(spec["dir"]) / spec["out"]))
    r["label"] = label
    return r


def print_rows(title: str, rows: list[dict], peer: dict | None) -> None:
    print(f"\n{title}")
    print(f"  {'method':<46}{'cpu s':>8}{'x LightGBM':>12}{'MAE %':>8}   per output")
    for r in rows:
        ratio = f"{r['cpu'] / peer['cpu']:.2f}x" if peer is not None else "-"
        print(f"  {r['label']:<46}{r['cpu']:>8.2f}{ratio:>12}{r['mae'].mean():>8.3f}   "
              + " ".join(f"{v:5.2f}" for v in r["mae"]))


def explain_rate(trees, X: np.ndarray, repeats: int = 5) -> float:
    import time

    from xaiframe_lmt.attributions import explain_arrays

    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        explain_arrays(trees, X)
        best = min(best, time.perf_counter() - t)
    return len(X) / best


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--leaves", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--noise-features", type=int, default=21)
    ap.add_argument("--rows-1m", type=int, default=1_000_000)
    ap.add_argument("--skip-1m", action="store_true")
    ap.add_argument("--skip-30", action="store_true")
    ap.add_argument("--exhaustive-30", action="store_true", help="also the LMT without screening at 30 features")
    ap.add_argument("--compare-src", help="another checkout whose LMT is timed too (before/after)")
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "xaiframe-bench-docking"),
                    help="where the sampled docking states are kept between runs")
    args = ap.parse_args()
    try:
        import lightgbm  # noqa: F401
        have_lgb = True
    except ImportError:
        have_lgb = False
        print("LightGBM is not installed (pip install lightgbm into the venv; not a project dependency): "
              "only the LMT is measured")

    X, Y, Xt, Yt = docking_data(args.n, 20_000, cache=args.cache)
    print(f"docking data: {len(X)} training / {len(Xt)} held-out states (sample_states, shipped agent), "
          f"{X.shape[1]} features -> {Y.shape[1]} actions, {args.leaves} leaves; one thread per method, "
          f"CPU s best of {args.repeats}; every method in its own process")
    with tempfile.TemporaryDirectory() as tmp:
        np.save(Path(tmp) / "X.npy", X)
        np.save(Path(tmp) / "Y.npy", Y)
        np.save(Path(tmp) / "Xt.npy", Xt)
        base = {"dir": tmp, "x": "X.npy", "y": "Y.npy", "xt": "Xt.npy", "leaves": args.leaves,
                "repeats": args.repeats}
        rows = [fit_row("LMT (defaults)", {**base, "method": "lmt"}, Yt),
                fit_row("LMT, exhaustive (screen_features=None)",
                        {**base, "method": "lmt", "params": {"screen_features": None}}, Yt)]
        if args.compare_src:
            rows.append(fit_row(f"LMT of {args.compare_src}", {**base, "method": "lmt"}, Yt, args.compare_src))
        peer = fit_row("LightGBM, one linear tree per output", {**base, "method": "lgb"}, Yt) if have_lgb else None
        print_rows("docking data", rows + ([peer] if peer else []), peer)
        if peer:
            r = rows[0]
            print(f"  target: LMT <= 1.5x LightGBM's time -> {r['cpu'] / peer['cpu']:.2f}x; "
                  f"mean MAE {r['mae'].mean():.3f} % (LightGBM {peer['mae'].mean():.3f} %)")

        if not args.skip_30:
            rng = np.random.default_rng(5)
            Xn = np.hstack([X, rng.uniform(-1, 1, (len(X), args.noise_features))])
            Xtn = np.hstack([Xt, rng.uniform(-1, 1, (len(Xt), args.noise_features))])
            np.save(Path(tmp) / "Xn.npy", Xn)
            np.save(Path(tmp) / "Xtn.npy", Xtn)
            b30 = {**base, "x": "Xn.npy", "xt": "Xtn.npy", "repeats": 1}
            rows = [fit_row("LMT (defaults: 2 features get the full search)", {**b30, "method": "lmt"}, Yt)]
            if args.exhaustive_30:
                rows.append(fit_row("LMT, exhaustive (screen_features=None)",
                                    {**b30, "method": "lmt", "params": {"screen_features": None}}, Yt))
            if args.compare_src:
                rows.append(fit_row(f"LMT of {args.compare_src}", {**b30, "method": "lmt"}, Yt, args.compare_src))
            peer = fit_row("LightGBM, one linear tree per output", {**b30, "method": "lgb"}, Yt) if have_lgb else None
            print_rows(f"{Xn.shape[1]} features (docking + {args.noise_features} uniform noise), one fit each",
                       rows + ([peer] if peer else []), peer)
            r = rows[0]
            print(f"  target: <= 10 s -> {r['cpu']:.2f} s; MAE below LightGBM's -> {r['mae'].mean():.3f} %"
                  + (f" vs {peer['mae'].mean():.3f} %" if peer else ""))

        if not args.skip_1m:
            Xm, Ym = random_mlp_data_chunked(args.rows_1m, seed=0, data_seed=1)
            np.save(Path(tmp) / "Xm.npy", Xm)
            np.save(Path(tmp) / "Ym.npy", Ym)
            del Xm, Ym
            bm = {**base, "x": "Xm.npy", "y": "Ym.npy", "xt": None, "repeats": 1}
            rows = [dict(run_child({**bm, "method": "lmt"}), label="LMT (defaults)")]
            if args.compare_src:
                rows.append(dict(run_child({**bm, "method": "lmt"}, args.compare_src), label=f"LMT of {args.compare_src}"))
            if have_lgb:
                rows.append(dict(run_child({**bm, "method": "lgb"}), label="LightGBM, one linear tree per output"))
            print(f"\n{args.rows_1m} rows (random 9-400-400-5 MLP), {args.leaves} leaves: peak RSS of the fit's process")
            print(f"  {'method':<46}{'peak MiB':>10}{'data loaded':>13}{'cpu s':>8}")
            for r in rows:
                print(f"  {r['label']:<46}{r['peak_mib']:>10.0f}{r['loaded_mib']:>13.0f}{r['cpu']:>8.1f}")
            if have_lgb:
                print(f"  target: LMT <= 1.5x LightGBM's peak -> {rows[0]['peak_mib'] / rows[-1]['peak_mib']:.2f}x")

    # batch explanations: a docking tree (docking OFS) vs the shipped pendulum tree
    from xaiframe_envs.docking.spec import DOCKING_SPEC
    from xaiframe_lmt.serialize import load_tree
    from xaiframe_lmt.tree import LinearModelTree

    d = DOCKING_SPEC.explainer_defaults["lmt"]
    names = list(DOCKING_SPEC.make_env().feature_names)
    tree = LinearModelTree(max_leaves=args.leaves, ofs=d["ofs"], exclude_features=d["exclude_features"],
                           feature_names=names, random_state=0).fit(X, Y)
    const = ~np.any(tree.tree_.coef != 0.0, axis=2)[tree.tree_.apply(Xt)]
    pend = load_tree(Path(__file__).parents[1] / "plugins" / "lmt" / "trees" / "pendulum.json")
    Xp = np.random.default_rng(0).uniform([-1, -1, -8], [1, 1, 8], (100_000, 3))
    Xd = np.concatenate([Xt] * (100_000 // len(Xt) + 1))[:100_000]
    rd, rp = explain_rate(tree.trees_, Xd), explain_rate(pend.trees_, Xp)
    print(f"\nexplain_arrays, 100 000 states (best of 5): docking ({tree.structure()['leaves']} leaves, 5 outputs, "
          f"{100 * const.mean():.0f} % constant leaf functions) {rd / 1e6:.2f} M states/s; shipped pendulum tree "
          f"{rp / 1e6:.2f} M states/s (docking / pendulum {rd / rp:.2f}); target docking >= 2 M states/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
