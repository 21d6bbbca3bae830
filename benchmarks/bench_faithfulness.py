"""Faithfulness and robustness (xaiframe.run.faithfulness) of shap_kernel, lime and lmt on the shipped agents, with Quantus as a peer.

For each environment the shipped agent drives one seeded episode; the first
``--states`` consecutive states are explained by every method (explainers
built and fitted as ``xaiframe/runner.py`` does), then - after the timed
explanations - :func:`xaiframe.run.faithfulness.evaluate_state` measures every
method on the black box with common random numbers (seed
``step_seed(0, x)``), level ``full``; the fast part and the
max-sensitivity part are timed separately. :func:`action_smoothness` runs on
the episode's arrays. Baseline = mean of 2000 ``sample_states`` (seed 0).

Quantus peer (optional, never a dependency of xaiframe): run in its own
venv ``benchmarks/.venv-quantus`` (``python -m venv benchmarks/.venv-quantus &&
benchmarks/.venv-quantus/bin/pip install quantus==0.6.0 -c constraints/cpu.txt
torch``), as a subprocess of this script (``--quantus-python`` to use another
interpreter; skipped with a note when missing). Quantus is written for image
classifiers, so the worker wraps the policy as a ``torch.nn.Module`` whose
"logits" are the actions (``y_batch`` = the output explained; one Quantus run
per output), inputs as ``(n, 1, n_features)`` "images" in range-normalised
coordinates ``z = (x - low) / range`` (so Quantus's absolute uniform noise is
relative to the feature ranges, like ours). The module calls back into this
process through a pipe for every batch (and for re-explanations), so Quantus
sees exactly the same black box and explainers. Definitions and how they differ:

* ``FaithfulnessCorrelation``: ``perturb_func`` = replacement by our baseline,
  ``normalise=False``, ``abs=False``, ``nr_runs=100``; Quantus draws subsets
  of one fixed size (``subset_size``, here ``n_features // 2``, at least 1)
  from its global NumPy generator, ours all proper subsets (pendulum) or
  Bernoulli(1/2) masks (docking).
* ``PixelFlipping`` (deletion): removes features by *signed* attribution,
  most positive first, and returns the raw output curve (AUC by trapezoid,
  lower = better); ours orders by ``|phi|`` with sign-weighted steps,
  normalised (higher = better). Values are not comparable, so agreement is
  the share of method pairs ordered alike per state.
* ``MaxSensitivity``: ``nr_samples=10``, uniform noise of half-width
  ``0.05`` in ``z`` (= 5 % of each range), Frobenius norms, relative to
  ``||phi(x)||``, ``normalise=False`` - the same definition as ours, other draws.
* ``Infidelity`` is not run: in Quantus 0.6 it perturbs square image
  patches (2-D inputs only) and reads attributions as gradients (``a * Δx``).

Run (about 4 minutes on a 2-core machine)::

    OMP_NUM_THREADS=1 python benchmarks/bench_faithfulness.py [--envs pendulum,docking] [--states-pendulum 100]
        [--states-docking 30] [--docking-tree /tmp/dock_tree.json] [--no-quantus] [--json out.json]

``--docking-tree``: a tree saved by ``xaiframe build-tree --env docking --out
/tmp/dock_tree.json`` (the LMT's docking fit otherwise takes about a minute).
"""
from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
METHODS = ("shap_kernel", "lime", "lmt")
QUANTUS_PY = HERE / ".venv-quantus" / "bin" / "python"


# ---------------------------------------------------------------------------- the pipe protocol (no pickle)
def _send(fd: int, tag: bytes, header: dict, arr: np.ndarray | None = None) -> None:
    h = json.dumps(header).encode()
    body = b"" if arr is None else np.ascontiguousarray(arr, dtype=np.float64).tobytes()
    shape = [] if arr is None else list(np.shape(arr))
    meta = json.dumps({"h": header, "shape": shape}).encode()
    del h
    frame = tag + struct.pack("<II", len(meta), len(body)) + meta + body
    view = memoryview(frame)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def _read_exact(fd: int, n: int) -> bytes:
    out = bytearray()
    while len(out) < n:
        chunk = os.read(fd, n - len(out))
        if not chunk:
            raise EOFError("pipe closed")
        out += chunk
    return bytes(out)


def _recv(fd: int) -> tuple[bytes, dict, np.ndarray | None]:
    tag = _read_exact(fd, 1)
    lm, lb = struct.unpack("<II", _read_exact(fd, 8))
    meta = json.loads(_read_exact(fd, lm))
    body = _read_exact(fd, lb)
    arr = np.frombuffer(body, dtype=np.float64).reshape(meta["shape"]).copy() if meta["shape"] else None
    return tag, meta["h"], arr


# ---------------------------------------------------------------------------- the Quantus worker (its own venv)
def quantus_worker(fd_in: int, fd_out: int, npz_path: str) -> int:
    import warnings

    warnings.filterwarnings("ignore")
    if not hasattr(np, "trapz"):  # Quantus 0.6 calls np.trapz, which NumPy 2.x removed (np.trapezoid is the same)
        np.trapz = np.trapezoid
    import quantus
    import torch

    d = np.load(npz_path, allow_pickle=False)
    states, low, rng_ = d["states"], d["low"], d["range"]
    baseline_z = (d["baseline"] - low) / rng_
    methods = [str(m) for m in d["methods"]]
    n, nf = states.shape
    n_out = int(d["n_outputs"])
    z = ((states - low) / rng_)[:, None, :]

    def predict_z(zb: np.ndarray) -> np.ndarray:
        x = low + np.asarray(zb, dtype=np.float64).reshape(len(zb), nf) * rng_
        _send(fd_out, b"P", {}, x)
        _, _, y = _recv(fd_in)
        return y

    class Policy(torch.nn.Module):
        def forward(self, t):  # noqa: D401 - Quantus calls this with (n, 1, n_features)
            return torch.from_numpy(predict_z(t.detach().double().numpy())).float()

    model = Policy().eval()

    def replace_by_baseline(arr, indices, **kwargs):  # Quantus perturb_func signature, batched (n, f)
        out = np.array(arr, copy=True)
        for i in range(out.shape[0]):
            out[i, indices[i]] = baseline_z[np.asarray(indices[i])]
        return out

    results: dict = {}
    np.random.seed(0)
    for mi, m in enumerate(methods):
        A = d[f"attr_{mi}"]  # (n, n_out, nf)
        res = {"correlation": np.full((n, n_out), np.nan), "pixel_flipping_auc": np.full((n, n_out), np.nan),
               "max_sensitivity": np.full((n, n_out), np.nan)}
        for o in range(n_out):
            a = A[:, o, :][:, None, :]
            y = np.full(n, o)
            if not np.any(a):  # Quantus refuses an all-zero batch (e.g. a saturated docking output): NaN
                continue
            fc = quantus.FaithfulnessCorrelation(nr_runs=100, subset_size=max(1, nf // 2), normalise=False,
                                                 abs=False, perturb_func=replace_by_baseline,
                                                 return_aggregate=False, disable_warnings=True)
            res["correlation"][:, o] = fc(model=model, x_batch=z.astype(np.float32), y_batch=y, a_batch=a,
                                          channel_first=True, softmax=False, device="cpu", batch_size=n)
            pf = quantus.PixelFlipping(features_in_step=1, normalise=False, abs=False,
                                       perturb_func=replace_by_baseline, return_auc_per_sample=True,
                                       disable_warnings=True)
            res["pixel_flipping_auc"][:, o] = pf(model=model, x_batch=z.astype(np.float32), y_batch=y, a_batch=a,
                                                 channel_first=True, softmax=False, device="cpu", batch_size=n)
            if bool(d["full"]):
                def explain(model, inputs, targets, _m=m, _o=o, **kw):
                    x = low + np.asarray(inputs, dtype=np.float64).reshape(len(inputs), nf) * rng_
                    _send(fd_out, b"E", {"method": _m, "output": _o}, x)
                    _, _, phi = _recv(fd_in)
                    return phi[:, None, :].astype(np.float32)

                ms = quantus.MaxSensitivity(nr_samples=10, lower_bound=0.05, normalise=False, abs=False,
                                            return_nan_when_prediction_changes=False, disable_warnings=True)
                res["max_sensitivity"][:, o] = ms(model=model, x_batch=z.astype(np.float32), y_batch=y, a_batch=a,
                                                  explain_func=explain, channel_first=True, softmax=False,
                                                  device="cpu", batch_size=n)
        results[m] = {k: v.tolist() for k, v in res.items()}
    _send(fd_out, b"R", {"results": results, "version": quantus.__version__})
    return 0


def run_quantus(python: Path, states, attributions: dict, baseline, low, rng_, n_outputs, full,
                black_box, explain_fns) -> dict | None:
    """Run the worker under ``python``, serving its black-box and explain requests; ``None`` when unavailable."""
    if not python.exists():
        print(f"  quantus: skipped ({python} not found; see the docstring for how to create it)")
        return None
    import tempfile

    tmp = tempfile.mkdtemp(prefix="xf-quantus-")
    npz = os.path.join(tmp, "inputs.npz")
    names = list(attributions)
    np.savez(npz, states=states, baseline=baseline, low=low, range=rng_, n_outputs=n_outputs, full=full,
             methods=np.array(names), **{f"attr_{i}": attributions[m] for i, m in enumerate(names)})
    to_w_r, to_w_w = os.pipe()
    from_w_r, from_w_w = os.pipe()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    proc = subprocess.Popen([str(python), __file__, "--quantus-worker", str(to_w_r), str(from_w_w), npz],
                            pass_fds=(to_w_r, from_w_w), env=env, stdout=subprocess.DEVNULL)
    os.close(to_w_r)
    os.close(from_w_w)
    evals = 0
    try:
        while True:
            try:
                tag, header, arr = _recv(from_w_r)
            except EOFError:
                proc.wait()
                print(f"  quantus: the worker ended without results (exit {proc.returncode}); skipped")
                return None
            if tag == b"P":
                evals += len(arr)
                _send(to_w_w, b"Y", {}, black_box(arr))
            elif tag == b"E":
                fn = explain_fns[header["method"]]
                phi = np.stack([fn(x)[header["output"]] for x in arr])
                _send(to_w_w, b"Y", {}, phi)
            elif tag == b"R":
                proc.wait()
                out = header["results"]
                out["_evaluations"] = evals
                out["_version"] = header["version"]
                return out
    finally:
        os.close(to_w_w)
        os.close(from_w_r)
        if proc.poll() is None:
            proc.kill()


# ---------------------------------------------------------------------------- the benchmark
def _spearman(a, b) -> float:
    a, b = np.asarray(a, float).ravel(), np.asarray(b, float).ravel()
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3:
        return float("nan")
    ra, rb = np.argsort(np.argsort(a[ok])), np.argsort(np.argsort(b[ok]))
    return float(np.corrcoef(ra, rb)[0, 1])


def _pair_agreement(ours: dict, theirs: dict, higher_better_ours: bool, higher_better_theirs: bool) -> float:
    """Share of (state, output, method pair) orderings on which the two agree (ties and NaN left out)."""
    names = list(ours)
    agree = total = 0
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            a = np.asarray(ours[names[i]]) - np.asarray(ours[names[j]])
            b = np.asarray(theirs[names[i]]) - np.asarray(theirs[names[j]])
            if not higher_better_ours:
                a = -a
            if not higher_better_theirs:
                b = -b
            ok = np.isfinite(a) & np.isfinite(b) & (a != 0) & (b != 0)
            agree += int((np.sign(a[ok]) == np.sign(b[ok])).sum())
            total += int(ok.sum())
    return agree / total if total else float("nan")


def bench_env(name: str, n_states: int, args) -> dict:
    import torch

    from xaiframe import FitData
    from xaiframe.run.faithfulness import FaithfulnessConfig, action_smoothness, aggregate, evaluate_state, step_seed
    from xaiframe.plugins import get_environment, get_explainer
    from xaiframe.core.rollout import rollout_states, run_episode

    torch.set_num_threads(1)
    spec = get_environment(name)
    env = spec.make_env()
    agent = spec.load_agent()
    fit_eps = min(spec.fit_episodes, args.fit_episodes)
    traj = rollout_states(env, agent, fit_eps, seed=100_000) if fit_eps else None
    data = FitData(domain=env, trajectory_states=traj, env_name=spec.name)
    explainers = {}
    fit_s = {}
    for m in METHODS:
        params = dict(spec.explainer_defaults.get(m, {}))
        if m == "lmt" and name == "docking" and args.docking_tree:
            params["tree_path"] = args.docking_tree
        t0 = time.perf_counter()
        explainers[m] = get_explainer(m)(**params).fit(agent, data)
        fit_s[m] = time.perf_counter() - t0
    ep = run_episode(env, agent, seed=args.seed, max_steps=n_states)
    states, actions = ep.states, ep.actions
    baseline = env.sample_states(2000, np.random.default_rng(0)).mean(axis=0)
    frange = env.state_high - env.state_low
    orange = env.action_high - env.action_low
    cfg = FaithfulnessConfig(level="full")
    attr = {m: [] for m in METHODS}
    lat = {m: [] for m in METHODS}
    results = []
    fns = {m: (lambda s, e=explainers[m]: e.explain(s).attributions) for m in METHODS}
    evals_before = agent.n_evaluations
    for x in states:
        step_attr = {}
        for m in METHODS:  # the timed explanations first, as in the runner
            t0 = time.perf_counter()
            step_attr[m] = explainers[m].explain(x).attributions
            lat[m].append(time.perf_counter() - t0)
            attr[m].append(step_attr[m])
        results.append(evaluate_state(agent, x, step_attr, baseline, frange, output_range=orange, config=cfg,
                                      seed=step_seed(0, x), explainers=fns))
    agg = aggregate(results)
    fast_s = [r.seconds - sum(r.seconds_sensitivity.values()) for r in results]
    ms_s = {m: float(np.mean([r.seconds_sensitivity[m] for r in results])) for m in METHODS}
    attr = {m: np.asarray(v) for m, v in attr.items()}
    smooth = {m: action_smoothness(np.zeros(len(states)), attr[m], actions, env.action_low, env.action_high)
              for m in METHODS}
    out = {"env": name, "states": len(states), "fit_s": fit_s, "outputs": list(env.action_names),
           "latency_p50_s": {m: float(np.median(v)) for m, v in lat.items()},
           "aggregate": agg, "smoothness": smooth,
           "cost": {"fast_s_per_step": float(np.mean(fast_s)), "fast_evaluations_per_step": agg["cost"]["evaluations_per_state"],
                    "full_extra_s_per_step": ms_s, "full_s_per_step": float(np.mean([r.seconds for r in results])),
                    "explanations_per_step": agg["cost"]["explanations_per_state"]}}
    del evals_before
    print_env(out)  # ours first; the Quantus peer (much slower: it re-explains per output) follows
    if not args.no_quantus:
        t0 = time.perf_counter()
        q = run_quantus(Path(args.quantus_python), states, attr, baseline, env.state_low, frange, len(orange), True,
                        agent, fns)
        if q is not None:
            per_state = {metric: {m: np.array([r.methods[m][metric]["per_output"] for r in results])
                                  for m in METHODS} for metric in ("correlation", "deletion", "max_sensitivity")}
            qa = {"version": q["_version"], "seconds": time.perf_counter() - t0, "evaluations": q["_evaluations"],
                  "methods": {}}
            for m in METHODS:
                qa["methods"][m] = {
                    "correlation_mean": float(np.nanmean(q[m]["correlation"])),
                    "correlation_spearman_vs_ours": _spearman(per_state["correlation"][m], q[m]["correlation"]),
                    "max_sensitivity_mean": float(np.nanmean(q[m]["max_sensitivity"])),
                    "max_sensitivity_spearman_vs_ours": _spearman(per_state["max_sensitivity"][m],
                                                                  q[m]["max_sensitivity"]),
                    "pixel_flipping_auc_mean": float(np.nanmean(q[m]["pixel_flipping_auc"])),
                }
            qa["pair_agreement"] = {
                "correlation": _pair_agreement(per_state["correlation"], {m: q[m]["correlation"] for m in METHODS},
                                               True, True),
                "deletion_vs_pixel_flipping": _pair_agreement(per_state["deletion"],
                                                              {m: q[m]["pixel_flipping_auc"] for m in METHODS},
                                                              True, False),
                "max_sensitivity": _pair_agreement(per_state["max_sensitivity"],
                                                   {m: q[m]["max_sensitivity"] for m in METHODS}, False, False),
            }
            out["quantus"] = qa
    return out


def print_env(r: dict) -> None:
    agg = r["aggregate"]["methods"]
    c = r["cost"]
    print(f"\n{r['env']}: {r['states']} consecutive agent states, outputs {', '.join(r['outputs'])}; fit "
          + ", ".join(f"{m} {s:.1f} s" for m, s in r["fit_s"].items()))
    print(f"{'method':<12}{'expl p50':>10}{'corr':>8}{'infid':>10}{'infid*':>8}{'delet':>8}{'maxsens':>9}"
          f"{'track':>8}{'Δφ/Δa':>8}{'still':>8}")
    for m in METHODS:
        a, s = agg[m], r["smoothness"][m]
        print(f"{m:<12}{r['latency_p50_s'][m] * 1e3:>8.2f}ms{a['correlation']['combined']:>8.3f}"
              f"{a['infidelity']['combined']:>10.2e}{a['infidelity_scaled']['combined']:>8.3f}"
              f"{a['deletion']['combined']:>8.3f}{a['max_sensitivity']['combined']:>9.3f}"
              f"{s['tracking']['combined']:>8.3f}{s['change_per_action']['combined']:>8.2f}"
              f"{s['still_change']['combined']:>8.3f}")
    print(f"cost per step: fast {c['fast_s_per_step'] * 1e3:.2f} ms ({c['fast_evaluations_per_step']:.0f} black-box "
          f"rows in 1 call, all 3 methods); full adds {c['explanations_per_step'] / 3:.0f} re-explanations per method: "
          + ", ".join(f"{m} {v * 1e3:.0f} ms" for m, v in c["full_extra_s_per_step"].items())
          + f" (full total {c['full_s_per_step'] * 1e3:.0f} ms)")
    if len(r["outputs"]) > 1:
        for metric in ("correlation", "deletion"):
            print(f"  {metric} per output: " + "; ".join(
                f"{m} " + " ".join(f"{v:.2f}" for v in agg[m][metric]["per_output"]) for m in METHODS))


def print_quantus(r: dict) -> None:
    agg = r["aggregate"]["methods"]
    q = r.get("quantus")
    if q:
        print(f"Quantus {q['version']} on the same states, attributions, black box and explainers "
              f"({q['seconds']:.1f} s, {q['evaluations']} black-box rows):")
        for m in METHODS:
            qm = q["methods"][m]
            print(f"  {m:<12} FaithfulnessCorrelation {qm['correlation_mean']:.3f} (ours {agg[m]['correlation']['combined']:.3f},"
                  f" Spearman over states×outputs {qm['correlation_spearman_vs_ours']:.2f}); MaxSensitivity "
                  f"{qm['max_sensitivity_mean']:.3f} (ours {agg[m]['max_sensitivity']['combined']:.3f} combined, "
                  f"Spearman {qm['max_sensitivity_spearman_vs_ours']:.2f}); PixelFlipping AUC {qm['pixel_flipping_auc_mean']:.3g}")
        pa = q["pair_agreement"]
        print(f"  method-pair order agreement per state and output: correlation {pa['correlation']:.0%}, "
              f"deletion vs PixelFlipping {pa['deletion_vs_pixel_flipping']:.0%}, max-sensitivity "
              f"{pa['max_sensitivity']:.0%}")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--quantus-worker"]:
        return quantus_worker(int(argv[1]), int(argv[2]), argv[3])
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", default="pendulum,docking")
    p.add_argument("--states-pendulum", type=int, default=100)
    p.add_argument("--states-docking", type=int, default=30)
    p.add_argument("--seed", type=int, default=1000, help="seed of the explained episode")
    p.add_argument("--fit-episodes", type=int, default=20, help="agent episodes for fitting (at most the env's default)")
    p.add_argument("--docking-tree", default=None, help="a saved docking tree for lmt (skips its fit)")
    p.add_argument("--quantus-python", default=str(QUANTUS_PY))
    p.add_argument("--no-quantus", action="store_true")
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = p.parse_args(argv)
    import warnings

    warnings.filterwarnings("ignore")
    out = []
    for name in [e.strip() for e in args.envs.split(",") if e.strip()]:
        n = args.states_pendulum if name == "pendulum" else args.states_docking
        r = bench_env(name, n, args)
        if "quantus" in r:
            print_quantus(r)
        out.append(r)
    print("\ncorr: faithfulness correlation (higher better); infid: infidelity / range² (removal: random subsets moved a U(0,1) part of the way to "
          "the baseline; lower better); infid*: scale-free infidelity with β ≥ 0 (0..1, lower better); delet: normalised signed "
          "deletion area (-1..1, higher better); maxsens: max-sensitivity, ρ = 0.05 range, 10 draws (lower = more "
          "robust); track: corr(Δφ, Δa) along the episode (higher = follows the action); Δφ/Δa: median explanation "
          "change per unit action change; still: mean Δφ on steps where the action moved < 1 % (lower better)")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
