"""Build speed of the LMT on the docking-shaped problem, beside peers measured in the same run.

100 000 states of a random 9 -> 400 -> 400 -> 5 ReLU/tanh MLP, 64 leaves, 5
outputs, one core. Peers: scikit-learn's ``DecisionTreeRegressor(max_leaf_nodes=64)``
(constant leaves, C code) and, when its separate virtual environment exists
(``LINEAR_TREE_PYTHON``, default ``/work/venv-lineartree/bin/python``), the
``linear-tree`` package (``LinearTreeRegressor``, max_depth 6 = at most 64
leaves; it needs scikit-learn < 1.6). Figures: wall and CPU seconds (best of
``--repeats``), held-out MAE in % of each output's range, ratios.

    python benchmarks/bench_lmt_build.py [--repeats 3] [--n 100000] [--no-linear-tree]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from bench_lmt_data import mae_pct, random_mlp_data  # noqa: E402

import numpy as np  # noqa: E402

LINEAR_TREE_SCRIPT = r"""
import json, sys, time, numpy as np
from sklearn.linear_model import LinearRegression
from lineartree import LinearTreeRegressor
d = np.load(sys.argv[1])
X, Y, Xt = d["X"], d["Y"], d["Xt"]
m = LinearTreeRegressor(base_estimator=LinearRegression(), max_depth=int(sys.argv[2]), min_samples_leaf=20,
                        max_bins=64)
w, c = time.perf_counter(), time.process_time()
m.fit(X, Y)
w, c = time.perf_counter() - w, time.process_time() - c
np.save(sys.argv[3], m.predict(Xt))
print(json.dumps({"wall": w, "cpu": c, "leaves": len(m.summary(only_leaves=True))}))
"""


def timed(fn, repeats: int):
    best_w = best_c = np.inf
    out = None
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        best_w = min(best_w, time.perf_counter() - w)
        best_c = min(best_c, time.process_time() - c)
    return out, best_w, best_c


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--leaves", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-linear-tree", action="store_true")
    ap.add_argument("--linear-tree-timeout", type=float, default=900.0)
    args = ap.parse_args()

    from sklearn.tree import DecisionTreeRegressor

    from xaiframe_lmt.tree import LinearModelTree

    X, Y = random_mlp_data(args.n, seed=0, data_seed=1)
    Xt, Yt = random_mlp_data(20_000, seed=0, data_seed=2)  # held-out states, same network
    print(f"data: {args.n} states, 9 features -> 5 outputs (random 9-400-400-5 ReLU/tanh MLP), "
          f"{args.leaves} leaves, one core; best of {args.repeats}")
    rows = []

    lmt, w, c = timed(lambda: LinearModelTree(max_leaves=args.leaves, random_state=0).fit(X, Y), args.repeats)
    s = lmt.structure()
    rows.append(("xaiframe LMT (H-LMT, T_s=64, T_psv=16)", w, c, mae_pct(Yt, lmt.predict(Xt)), s["leaves"]))

    ofs = {0: [0, 1, 2], 2: [7, 8], 4: [3, 4, 5]}
    lmt_ofs, w2, c2 = timed(lambda: LinearModelTree(max_leaves=args.leaves, ofs=ofs, exclude_features=[6],
                                                    random_state=0).fit(X, Y), args.repeats)
    rows.append(("xaiframe LMT + OFS (docking order, l excluded)", w2, c2, mae_pct(Yt, lmt_ofs.predict(Xt)),
                 lmt_ofs.structure()["leaves"]))

    dt, w3, c3 = timed(lambda: DecisionTreeRegressor(max_leaf_nodes=args.leaves, random_state=0).fit(X, Y),
                       args.repeats)
    rows.append(("sklearn DecisionTreeRegressor (constant leaves)", w3, c3, mae_pct(Yt, dt.predict(Xt)),
                 dt.get_n_leaves()))

    lt_python = os.environ.get("LINEAR_TREE_PYTHON", "/work/venv-lineartree/bin/python")
    if not args.no_linear_tree and Path(lt_python).is_file():
        depth = int(np.ceil(np.log2(args.leaves)))
        with tempfile.TemporaryDirectory() as tmp:
            np.savez(Path(tmp) / "d.npz", X=X, Y=Y, Xt=Xt)
            script = Path(tmp) / "lt.py"
            script.write_text(LINEAR_TREE_SCRIPT)
            env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
            try:
                res = subprocess.run([lt_python, str(script), str(Path(tmp) / "d.npz"), str(depth),
                                      str(Path(tmp) / "p.npy")], capture_output=True, text=True, env=env,
                                     timeout=args.linear_tree_timeout)
                if res.returncode == 0:
                    info = json.loads(res.stdout.strip().splitlines()[-1])
                    rows.append((f"linear-tree LinearTreeRegressor (max_depth {depth}, max_bins 64)", info["wall"],
                                 info["cpu"], mae_pct(Yt, np.load(Path(tmp) / "p.npy")), info["leaves"]))
                else:
                    print(f"linear-tree failed: {res.stderr.strip().splitlines()[-1] if res.stderr else res.returncode}")
            except subprocess.TimeoutExpired:
                print(f"linear-tree did not finish within {args.linear_tree_timeout:.0f} s")
    elif not args.no_linear_tree:
        print(f"linear-tree: no separate environment at {lt_python} (it needs scikit-learn < 1.6); skipped")

    print(f"\n{'method':<58}{'wall s':>9}{'cpu s':>9}{'leaves':>8}   held-out MAE % of range per output")
    for name, w, c, m, lv in rows:
        print(f"{name:<58}{w:>9.3f}{c:>9.3f}{lv:>8}   " + " ".join(f"{v:5.2f}" for v in m))
    base_w, base_c = rows[0][1], rows[0][2]
    print("\nratios (method time / xaiframe LMT time, CPU):")
    for name, w, c, _, _ in rows[1:]:
        print(f"  {name:<56}{c / base_c:8.2f}x")
    print(f"target: LMT build <= 3 s on one core -> CPU {base_c:.2f} s, wall {base_w:.2f} s: "
          f"{'PASS' if min(base_c, base_w) <= 3.0 else 'FAIL'}")
    print("thesis reference (Paper C Table 6): 117.91 s for a 50-leaf tree with OFS")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
