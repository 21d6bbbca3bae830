"""Shapley estimators at equal black-box rows on the MuJoCo agents (issue 26 item 2).

For each agent of ``bench_mujoco_agents.py`` (Hopper 11, HalfCheetah 17, Ant 27 and Ant 105 observations) a
seeded deterministic episode gives the explained states and a ``k``-state background (other states of the
same episode); the game is ``v(S) = mean_k f(x_S, c_k)`` with ``f`` the clipped action mean (NumPy copy of
the actor, ``shapley_game.py``). At each budget of coalitions (game rows; ``k`` black-box rows each) it runs

* ours (``xaiframe_shap.estimators``): ``kernel``, ``leverage``, ``neyman``, ``cubic`` (``neyman`` draws with the
  cubic regression adjustment), ``permutation``; each told which players are null (``active``: a feature equal
  to the background state's value, per background state for ``/bg``, in every state for the shared draw;
  shap's ``KernelExplainer`` drops the latter too);
* shap's ``KernelExplainer`` (``nsamples``, ``l1_reg=False``: its default feature selection below 20 % of the coalitions made it worse) and ``PermutationExplainer`` (``max_evals``), rows counted at the
  model;
* shapiq's ``KernelSHAP``, ``UnbiasedKernelSHAP``, ``PermutationSamplingSV``, ``SVARM`` in their own venv
  (``--shapiq-python``, ``shapiq_runner.py`` on the saved game; one scalar game per action, the same seed, so
  the coalitions are the same for every action and counted once);

and prints the mean relative L2 error ``‖φ̂ - φ‖ / ‖φ‖`` (all actions and features of a state; mean over
states and seeds) against a reference: exact enumeration up to 17 features, else the mean of ``--ref-reps``
independent ``cubic/bg`` runs of ``--ref-coalitions`` each (its standard error from their spread is printed).
Then the ratio of our default to the best peer at 2 000 and 20 000 coalitions, and a plot (``--plot``).

    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python benchmarks/bench_shapley_estimators.py --plot docs/shapley_estimators.png
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import shapley_game

from xaiframe_shap.estimators import ESTIMATORS, estimate, per_background
from xaiframe_shap.sampled import exact_map

HERE = Path(__file__).resolve().parent
AGENTS = HERE / "agents"
TASKS = ("hopper", "halfcheetah", "ant27", "ant105")
SHAP_METHODS = ("shap.Kernel", "shap.Permutation")
#: ours: each estimator on the shared draw (one coalition = k rows) and per background row ("/bg")
OURS = tuple(ESTIMATORS) + tuple(f"{e}/bg" for e in ESTIMATORS)


def make_game(task: str, n_states: int, k: int, out: Path, agents: Path, seed: int = 7) -> Path:
    """Roll the agent out (deterministic, seeded) and save its game file; the path."""
    import gymnasium as gym
    from stable_baselines3 import PPO

    meta = json.loads((agents / f"{task}_ppo.json").read_text())
    model = PPO.load(agents / f"{task}_ppo.zip", device="cpu")
    env = gym.make(meta["gym_id"], **meta["make_kwargs"])
    obs, _ = env.reset(seed=seed)
    states = [obs]
    for _ in range(999):
        action, _ = model.predict(obs, deterministic=True)
        obs, _, term, trunc, _ = env.step(action)
        if term or trunc:
            break
        states.append(obs)
    S = np.asarray(states, dtype=np.float64)
    rng = np.random.default_rng(seed)
    pick = rng.permutation(len(S))
    if len(S) < n_states + k:
        raise SystemExit(f"{task}: the episode has {len(S)} states, fewer than {n_states} + {k}")
    net = model.policy.mlp_extractor.policy_net
    linears = [m for m in net if hasattr(m, "weight")] + [model.policy.action_net]
    data = {f"W{i}": lin.weight.detach().numpy().T.astype(np.float64) for i, lin in enumerate(linears)}
    data.update({f"b{i}": lin.bias.detach().numpy().astype(np.float64) for i, lin in enumerate(linears)})
    data.update(low=env.action_space.low, high=env.action_space.high, states=S[pick[:n_states]],
                background=S[pick[n_states:n_states + k]])
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{task}_game.npz"
    np.savez(path, **data)
    return path


def reference(game, rows_game, m: int, delta: np.ndarray, deltas: np.ndarray, n_ref: int, reps: int,
              seed: int, active: np.ndarray | None = None, estimator: str = "cubic") -> tuple[np.ndarray, np.ndarray]:
    """``(φ, its standard error)``: exact up to 17 players, else the mean of ``reps`` ``estimator``/bg runs of
    ``n_ref`` (``--ref-estimator``: ``cubic``, the most accurate measured, or e.g. ``neyman``, a reference that
    shares nothing with the winner's regression adjustment).

    On seeds no benchmarked run uses; its standard error is the spread of
    the replicates over ``√reps``. Errors are also reported with the reference's variance taken out
    (``‖φ̂ - φ_ref‖² - ‖se_ref‖²``: the two are independent).
    """
    if m <= 17:
        Z, L, a = exact_map(m)
        phi = (L @ game(Z) + np.outer(a, delta)).T
        return phi, np.zeros_like(phi)
    k = len(deltas)
    runs = [per_background(estimator, rows_game, m, np.ones(k), deltas, n_ref,
                           np.random.default_rng(10_000 + seed * 100 + r), active=active).phi for r in range(reps)]
    R = np.stack(runs)
    return R.mean(axis=0), R.std(axis=0, ddof=1) / np.sqrt(reps)


def run_shap(name: str, f, x: np.ndarray, bg: np.ndarray, n: int, seed: int) -> tuple[np.ndarray, int]:
    """shap's estimate ``(n_out, m)`` at ``n`` coalitions and the coalitions it spent (model rows / k)."""
    import shap

    k, m = bg.shape
    counter = shapley_game.Policy.__new__(shapley_game.Policy)
    counter.__dict__.update(f.__dict__)
    counter.rows = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if name == "shap.Kernel":
            ex = shap.KernelExplainer(counter, bg, link="identity")
            counter.rows = 0
            np.random.seed(seed)
            phi = np.asarray(ex.shap_values(x, nsamples=n, l1_reg=False, silent=True)).reshape(m, -1).T
        else:
            ex = shap.PermutationExplainer(counter, shap.maskers.Independent(bg, max_samples=k), seed=seed)
            np.random.seed(seed)
            counter.rows = 0
            phi = np.asarray(ex(x[None, :], max_evals=n, silent=True).values)[0].reshape(m, -1).T
    return phi, int(round(counter.rows / k))


def run_shapiq(python: str, game_path: Path, budgets: list[int], seeds: int, out: Path, variants: str) -> dict:
    """shapiq's approximators in their venv: ``{method: {budget: [[state][seed] -> (n_out, m)]}}``."""
    cmd = [python, str(HERE / "shapiq_runner.py"), str(game_path), ",".join(map(str, budgets)), str(seeds), str(out),
           variants]
    subprocess.run(cmd, check=True)
    return json.loads(out.read_text())


def rel_err(est: np.ndarray, ref: np.ndarray) -> float:
    return float(np.linalg.norm(est - ref) / np.linalg.norm(ref))


def corrected(e: float, ref_rel_se: float) -> float:
    """The relative error with the reference's own variance removed (independent errors add in squares)."""
    return float(np.sqrt(max(e * e - ref_rel_se * ref_rel_se, 0.0)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", default=",".join(TASKS))
    ap.add_argument("--states", type=int, default=5)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--background", type=int, default=8, help="k: background states (black-box rows per coalition)")
    ap.add_argument("--budgets", default="500,1000,2000,5000,10000,20000")
    ap.add_argument("--ref-coalitions", type=int, default=100_000)
    ap.add_argument("--ref-reps", type=int, default=6)
    ap.add_argument("--ref-estimator", default="cubic", help="estimator of the reference beyond 17 features")
    ap.add_argument("--shapiq-python", default="/tmp/shapiq-venv/bin/python", help="'' skips shapiq")
    ap.add_argument("--shapiq-variants", default="", help="comma-separated (shapiq_runner.VARIANTS); '' = all")
    ap.add_argument("--agents", default=str(AGENTS), help="where the agents' zips and JSON sidecars are")
    ap.add_argument("--work", default="/tmp/shapley_bench", help="game files and shapiq's results")
    ap.add_argument("--plot", default="", help="PNG of the error-vs-rows curves")
    ap.add_argument("--json", default="", help="write every figure here")
    ap.add_argument("--from-json", default="", help="comma-separated --json files: print and plot them, run nothing")
    args = ap.parse_args()
    budgets = [int(b) for b in args.budgets.split(",")]
    if args.from_json:
        results = {}
        for p in args.from_json.split(","):
            results.update(json.loads(Path(p).read_text()))
        for task, r in results.items():
            for key in [k for k in ("err", "coalitions", "err_corrected") if k in r]:
                r[key] = {mt: {int(b): v for b, v in d.items()} for mt, d in r[key].items()}
            report(task, r, sorted(next(iter(r["err"].values()))))
        if args.plot:
            plot(results, None, args.plot)
        return
    work = Path(args.work)
    results: dict = {}
    for task in args.tasks.split(","):
        t0 = time.perf_counter()
        path = make_game(task, args.states, args.background, work, Path(args.agents))
        f, bg, states = shapley_game.load(str(path))
        m = bg.shape[1]
        methods = list(OURS) + list(SHAP_METHODS)
        err = {meth: {b: [] for b in budgets} for meth in methods}
        spent = {meth: {b: [] for b in budgets} for meth in methods}
        err_c = {meth: {b: [] for b in budgets} for meth in methods}  # the reference's variance taken out
        cover = {meth: [] for meth in OURS}  # |error| / standard error, ours
        refs, ref_se = [], []
        for i, x in enumerate(states):
            game, delta = shapley_game.value_function(f, x, bg)
            rows_game, deltas = shapley_game.row_games(f, x, bg)
            active = x[None, :] != bg  # (k, m): a feature equal to the background state's value is a null player
            ref, ref_sd = reference(game, rows_game, m, delta, deltas, args.ref_coalitions, args.ref_reps, i, active,
                                    args.ref_estimator)
            refs.append(ref)
            ref_se.append(float(np.linalg.norm(ref_sd) / np.linalg.norm(ref)))
            print(f"{task}: state {i + 1}/{len(states)}: reference done ({time.perf_counter() - t0:.0f} s)", flush=True)
            for b in budgets:
                for s in range(args.seeds):
                    for meth in OURS:
                        rng = np.random.default_rng(1000 * s + i)
                        if meth.endswith("/bg"):
                            r = per_background(meth[:-3], rows_game, m, np.ones(len(bg)), deltas, b, rng,
                                               active=active)
                        else:
                            r = estimate(meth, game, m, delta, b, rng, active=active.any(axis=0))
                        err[meth][b].append(rel_err(r.phi, ref))
                        err_c[meth][b].append(corrected(err[meth][b][-1], ref_se[-1]))
                        spent[meth][b].append(r.n_coalitions)
                        ok = r.std_errors > 0
                        cover[meth].extend((np.abs(r.phi - ref)[ok] / r.std_errors[ok]).tolist())
                    for meth in SHAP_METHODS:
                        phi, n_used = run_shap(meth, f, x, bg, b, 1000 * s + i)
                        err[meth][b].append(rel_err(phi, ref))
                        err_c[meth][b].append(corrected(err[meth][b][-1], ref_se[-1]))
                        spent[meth][b].append(n_used)
        if args.shapiq_python:
            sq = run_shapiq(args.shapiq_python, path, budgets, args.seeds, work / f"{task}_shapiq.json",
                            args.shapiq_variants)
            for meth in [k for k in sq if k != "spent"]:
                err[meth] = {b: [] for b in budgets}
                err_c[meth] = {b: [] for b in budgets}
                spent[meth] = {b: [] for b in budgets}
                for b in budgets:
                    for i, per_seed in enumerate(sq[meth][str(b)]):
                        for phi in per_seed:
                            err[meth][b].append(rel_err(np.asarray(phi), refs[i]))
                            err_c[meth][b].append(corrected(err[meth][b][-1], ref_se[i]))
                    spent[meth][b].extend(sq["spent"][meth][str(b)])
        results[task] = {"m": m, "k": int(bg.shape[0]), "ref_rel_se_mean": float(np.mean(ref_se)),
                         "err": {mt: {b: float(np.mean(v)) for b, v in d.items()} for mt, d in err.items()},
                         "err_corrected": {mt: {b: float(np.mean(v)) for b, v in d.items()} for mt, d in err_c.items()},
                         "coalitions": {mt: {b: float(np.mean(v)) for b, v in d.items()} for mt, d in spent.items()},
                         "z_within_1": {mt: float(np.mean(np.asarray(v) <= 1.0)) for mt, v in cover.items()},
                         "z_within_2": {mt: float(np.mean(np.asarray(v) <= 2.0)) for mt, v in cover.items()},
                         "wall_s": round(time.perf_counter() - t0, 1)}
        report(task, results[task], budgets)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    if args.plot:
        plot(results, budgets, args.plot)


def report(task: str, r: dict, budgets: list[int]) -> None:
    """Print one task's error table, the standard-error coverage and the ratios at 2 000 and 20 000."""
    print(f"\n## {task}: {r['m']} features, k = {r['k']} background states; reference relative SE "
          f"{r['ref_rel_se_mean']:.2e}; {r['wall_s']} s")
    print("method".ljust(22) + "".join(f"{b:>10}" for b in budgets) + "   (mean relative L2 error at n coalitions)")
    for meth, d in r["err"].items():
        print(meth.ljust(22) + "".join(f"{d[b]:10.4f}" for b in budgets))
    print("coalitions spent: " + "; ".join(f"{mt} {r['coalitions'][mt][budgets[-1]]:.0f}" for mt in r["err"]))
    print("|error| <= 1 SE / 2 SE (ours): " + "; ".join(
        f"{mt} {r['z_within_1'][mt]:.2f}/{r['z_within_2'][mt]:.2f}" for mt in r["z_within_1"]))
    peers = [mt for mt in r["err"] if mt not in OURS]
    for b in (2000, 20000):
        if b not in budgets:
            continue
        best_peer = min(peers, key=lambda mt: r["err"][mt][b])
        best_ours = min(OURS, key=lambda mt: r["err"][mt][b])
        line = "; ".join(f"{mt} {r['err'][mt][b] / r['err'][best_peer][b]:.3f}" for mt in OURS)
        print(f"at {b}: best peer {best_peer} {r['err'][best_peer][b]:.4f}; ours/best peer: {line} "
              f"(best ours {best_ours})")
        if r["ref_rel_se_mean"] > 0 and "err_corrected" in r:
            ec = r["err_corrected"]
            bp = min(peers, key=lambda mt: ec[mt][b])
            print(f"  reference variance removed: best peer {bp} {ec[bp][b]:.4f}; ours/best peer: " + "; ".join(
                f"{mt} {ec[mt][b] / ec[bp][b]:.3f}" for mt in OURS))


def plot(results: dict, budgets: list[int] | None, path: str) -> None:
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(4.2 * len(results), 4.6), squeeze=False)
    colours = plt.get_cmap("tab20").colors
    handles = {}
    names = list(dict.fromkeys(mt for r in results.values() for mt in r["err"]))  # one colour per method
    for ax, (task, r) in zip(axes[0], results.items()):
        bs = budgets or sorted(next(iter(r["err"].values())))
        for meth, d in r["err"].items():
            j = names.index(meth)
            ours = meth in OURS
            (line,) = ax.loglog([r["coalitions"][meth][b] for b in bs], [d[b] for b in bs],
                                "-o" if ours else "--x", lw=2 if ours else 1, ms=3, color=colours[j % 20], label=meth)
            handles.setdefault(meth, line)
        ax.set_title(f"{task} ({r['m']} features)")
        ax.set_xlabel(f"coalitions (× {r['k']} black-box rows)")
        ax.grid(True, which="both", alpha=0.3)
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    axes[0][0].set_ylabel("mean relative L2 error")
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=6, fontsize=7)
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
