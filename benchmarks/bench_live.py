"""Live mode against the targets of issue 12: the loop's clock with explainers attached, coverage, staleness,
deadline-aware explainers, and the honesty of Kernel SHAP's standard-error estimate.

Every run is :func:`xaiframe.live.loop.run_live` (what ``xaiframe live`` runs), explainers built and fitted
as ``compare`` builds them, into a run folder under ``--out``:

(a) pendulum in real time (20 Hz, speed 1), all four built-ins (lmt, cfe, shap_kernel, lime):
    ``--baseline-seconds`` of the loop alone, then ``--pendulum-seconds`` attached: the loop's period error
    p99 alone and attached and their difference, per method coverage and staleness p95 against the period.
(b) docking at ``--docking-speed`` (10: a 100 ms period), all four with ``time_budget_s="auto"`` (each
    worker's budget = 80 % of the period / workers per core): coverage, staleness p95, budgets met.
(c) the same docking run without budgets (the trees of (b) reused): how many steps each method misses
    (not explained, or explained later than one period).
(d) SHAP's standard error: on up to ``--max-shap-states`` states of run (b) (evenly spaced), Kernel SHAP is
    recomputed offline with ``time_budget_s=None`` (shap's full enumeration of the 2^9 - 2 coalitions: the
    exact Shapley values of the same background game; the same background is checked through the base
    value) and the true RMS error of (b)'s budgeted attributions is set beside their estimate
    (``extras.quality.std_error``, the RMS of the per-attribution standard errors): the share of steps
    with true error <= 2 x estimate (an exact answer counts when its true error is below 1e-9).
(e) ``nproc``, and on the pendulum 1 worker per core (2 explainers: lmt, shap_kernel) against
    oversubscription (the 4 of (a)).
(f) (a) again with a CPU reserved for the control loop (``loop_cpu``: the loop on the first usable CPU, the
    four workers and the session's collector on the others; needs two CPUs).

Usage: ``python benchmarks/bench_live.py [--pendulum-seconds 30] [--baseline-seconds 20]
[--docking-seconds 30] [--parts a,b,c,d,e,f] [--out DIR]``. Other processes on the machine disturb the
loop too: each phase's 1-minute load average is printed with it.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from xaiframe.live.loop import run_live

ALL = ["lmt", "cfe", "shap_kernel", "lime"]


def ms(v) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v * 1e3:.2f} ms"


def pct(v) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f} %"


def quiet(msg: str) -> None:
    print(f"    [{msg}]", file=sys.stderr)


def loop_lines(summary: dict) -> list[str]:
    loop = summary["live"]["loop"]
    out = []
    for phase in ("baseline", "attached"):
        ph = loop.get(phase)
        if not ph:
            continue
        pe = ph["period_error_s"]
        out.append(f"  loop {phase:8s}: {ph['ticks']:5d} ticks, period error p50 {ms(pe['p50'])}, p99 {ms(pe['p99'])}, "
                   f"max {ms(pe['max'])}; lateness p99 {ms(ph['lateness_s']['p99'])}; overruns {ph['overruns']}; "
                   f"load avg {ph.get('loadavg_1min')}")
        if "tick_period_error_s" in ph:
            tp, fw = ph["tick_period_error_s"], ph["agent_forward_s"]
            out.append(f"  {'':14s}the clock alone (wake-ups): period error p99 {ms(tp['p99'])}, max {ms(tp['max'])}; "
                       f"agent forward p50 {ms(fw['p50'])}, p99 {ms(fw['p99'])}")
    if "baseline" in loop:
        d = loop["attached"]["period_error_s"]["p99"] - loop["baseline"]["period_error_s"]["p99"]
        out.append(f"  period error p99 attached - alone: {d * 1e3:+.2f} ms")
    return out


def method_lines(summary: dict) -> list[str]:
    period = summary["live"]["period_s"]
    out = [f"  {'method':12s} {'coverage':>9s} {'stale p50':>10s} {'p95':>10s} {'max':>10s} {'> period':>9s} "
           f"{'skipped':>8s} {'not expl.':>9s} {'budget':>9s} {'met':>7s}"]
    for name, m in summary["methods"].items():
        if m.get("fit_error"):
            out.append(f"  {name:12s} failed to fit: {m['fit_error']}")
            continue
        lv = m["live"]
        st = lv["staleness_s"]
        b = lv.get("budget") or {}
        not_explained = summary["steps"] - m["n"]
        out.append(f"  {name:12s} {pct(lv['coverage']):>9s} {ms(st['p50']):>10s} {ms(st['p95']):>10s} "
                   f"{ms(st['max']):>10s} {pct(lv['deadline_miss_rate']):>9s} {lv['skipped']:>8d} "
                   f"{not_explained:>9d} {ms(b.get('time_budget_s')) if b else '-':>9s} "
                   f"{pct(b.get('met_rate')) if b else '-':>7s}")
    out.append(f"  period (deadline) {ms(period)}; steps {summary['steps']}")
    return out


def pendulum_targets(summary: dict) -> list[str]:
    loop = summary["live"]["loop"]
    period = summary["live"]["period_s"]
    p99 = loop["attached"]["period_error_s"]["p99"]
    lines = [f"  target loop p99 <= 2 ms: {ms(p99)} -> {'met' if p99 <= 2e-3 else 'NOT met'}"]
    if "baseline" in loop:
        d = p99 - loop["baseline"]["period_error_s"]["p99"]
        lines.append(f"  target within 0.5 ms of the baseline (action times): {d * 1e3:+.2f} ms -> "
                     f"{'met' if d <= 0.5e-3 else 'NOT met'}")
        if "tick_period_error_s" in loop["attached"] and "tick_period_error_s" in loop["baseline"]:
            dt = loop["attached"]["tick_period_error_s"]["p99"] - loop["baseline"]["tick_period_error_s"]["p99"]
            lines.append(f"  ... the loop's clock alone (wake-ups): {dt * 1e3:+.2f} ms -> "
                         f"{'met' if dt <= 0.5e-3 else 'NOT met'}")
    for name in ("lmt", "cfe", "shap_kernel"):
        m = summary["methods"].get(name)
        if m and "live" in m:
            c = m["live"]["coverage"]
            lines.append(f"  target coverage 100 % for {name}: {pct(c)} -> {'met' if c >= 0.9995 else 'NOT met'}")
    for name, m in summary["methods"].items():
        if "live" in m:
            p95 = m["live"]["staleness_s"]["p95"]
            lines.append(f"  target staleness p95 <= period for {name}: {ms(p95)} -> "
                         f"{'met' if p95 <= period else 'NOT met'}")
    return lines


def run(label: str, out: Path, **kw) -> tuple[dict, Path]:
    t0 = time.monotonic()
    print(f"\n== {label}", flush=True)
    summary, run_dir = run_live(out_dir=out, overwrite=True, progress=False, log=quiet, **kw)
    print(f"  (run folder {run_dir}, {time.monotonic() - t0:.0f} s including fitting)")
    return summary, run_dir


def shap_honesty(run_dir: Path, max_states: int, seed: int) -> list[str]:
    """Part (d): the budgeted SHAP attributions of a run against full enumeration on the same states."""
    from xaiframe.core.explainer import FitData
    from xaiframe.plugins import get_environment
    from xaiframe.run.records import read_run
    from xaiframe.core.rollout import rollout_states
    from xaiframe.run.runner import build_explainers

    meta, _, records = read_run(run_dir)
    df = records.get("shap_kernel")
    if df is None:
        return ["  not available: run (b) has no shap_kernel records"]
    df = df[df["ok"].astype(int) == 1]
    extras = [json.loads(t) if isinstance(t, str) and t else {} for t in df["extras"]]
    has = [isinstance(e.get("quality"), dict) and "std_error" in e["quality"] for e in extras]
    if not any(has):
        return ["  not available: the shap_kernel records carry no quality.std_error (no time-budget extras)"]
    feats, outs = meta["feature_names"], meta["action_names"]
    idx = np.flatnonzero(has)
    if len(idx) > max_states:
        idx = idx[np.linspace(0, len(idx) - 1, max_states).round().astype(int)]
    spec = get_environment(meta["env"])
    env = spec.make_env()
    agent = spec.load_agent()
    traj = rollout_states(env, agent, int(meta.get("fit_episodes", spec.fit_episodes)), seed=seed + 100_000)
    params = {"shap_kernel": {"time_budget_s": None}}
    shap = build_explainers(spec, ["shap_kernel"], params, seed)["shap_kernel"]
    t0 = time.monotonic()
    shap.fit(agent, FitData(domain=env, trajectory_states=traj, env_name=spec.name))
    fit_s = time.monotonic() - t0
    ev_live = meta["methods"]["shap_kernel"]["extras"].get("expected_value")
    ev_off = shap.summary_extras().get("expected_value")
    same = ev_live is not None and ev_off is not None and np.allclose(ev_live, ev_off, rtol=0, atol=1e-9)
    cols = [f"attr.{o}.{f}" for o in outs for f in feats]
    true_rms, est, exact = [], [], []
    t0 = time.monotonic()
    for i in idx:
        row = df.iloc[int(i)]
        x = row[[f"state.{f}" for f in feats]].to_numpy(dtype=np.float64)
        ref = shap.explain(x).attributions.reshape(-1)
        got = row[cols].to_numpy(dtype=np.float64)
        true_rms.append(float(np.sqrt(np.mean((got - ref) ** 2))))
        q = extras[int(i)]["quality"]
        est.append(float(q["std_error"]))
        exact.append(bool(q.get("exact")))
    ex_s = time.monotonic() - t0
    true_rms, est, exact = np.array(true_rms), np.array(est), np.array(exact)
    within = np.where(exact | (est == 0), true_rms <= 1e-9, true_rms <= 2 * est)
    sampled = ~exact & (est > 0)
    ratio = true_rms[sampled] / est[sampled] if sampled.any() else np.zeros(0)
    n_coal = [extras[int(i)]["quality"].get("n_coalitions") for i in idx]
    lines = [f"  {len(idx)} states of run (b) (of {len(df)} explained); offline fit {fit_s:.0f} s, "
             f"{ex_s / max(1, len(idx)) * 1e3:.0f} ms per full enumeration; same background (base value "
             f"equal): {same}",
             f"  budgeted answers exact (every coalition in budget): {int(exact.sum())}; sampled: "
             f"{int(sampled.sum())}; coalitions per answer median {np.median([c for c in n_coal if c is not None]):.0f}",
             f"  true RMS error p50 {np.median(true_rms):.4g}, estimate (std_error) p50 {np.median(est):.4g} "
             f"(action units)",
             f"  true error within 2x the estimate on {pct(float(within.mean()))} of the steps "
             f"(target >= 90 %) -> {'met' if within.mean() >= 0.9 else 'NOT met'}"]
    if ratio.size:
        lines.append(f"  true / estimate on the sampled answers: p50 {np.median(ratio):.2f}, p90 "
                     f"{np.percentile(ratio, 90):.2f}, max {ratio.max():.2f}")
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pendulum-seconds", type=float, default=30.0, help="attached phase of (a) and (e), s")
    ap.add_argument("--baseline-seconds", type=float, default=20.0, help="loop-alone phase of (a) and (e), s")
    ap.add_argument("--docking-seconds", type=float, default=30.0, help="each docking run (b), (c), s")
    ap.add_argument("--docking-speed", type=float, default=10.0, help="speed of the docking runs")
    ap.add_argument("--max-shap-states", type=int, default=150, help="states of (b) recomputed in (d)")
    ap.add_argument("--parts", default="a,b,c,d,e,f", help="which parts to run")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="folder for the run folders (default: a temporary one)")
    ap.add_argument("--run-b", default=None, help="reuse this run folder of (b) for (d) instead of running (b)")
    args = ap.parse_args()
    parts = set(args.parts.split(","))
    base = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-live-"))
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:
        cpus = os.cpu_count()
    print(f"nproc {os.cpu_count()} (usable {cpus}); load avg {os.getloadavg()}; python {sys.version.split()[0]}")
    pend4 = None
    if "a" in parts or "e" in parts:
        pend4, _ = run(f"(a) pendulum, real time, all four ({', '.join(ALL)}), {args.baseline_seconds:g} s alone "
                       f"then {args.pendulum_seconds:g} s attached", base / "a-pendulum-4", env="pendulum",
                       explainers=ALL, speed=1.0, duration_s=args.pendulum_seconds,
                       baseline_seconds=args.baseline_seconds, seed=args.seed)
        print("\n".join(loop_lines(pend4) + method_lines(pend4) + pendulum_targets(pend4)))
    run_b = Path(args.run_b) if args.run_b else None
    if "b" in parts or ("d" in parts and run_b is None):
        s_b, run_b = run(f"(b) docking at speed {args.docking_speed:g}, all four with time_budget_s=auto",
                         base / "b-docking-auto", env="docking", explainers=ALL,
                         params={m: {"time_budget_s": "auto"} for m in ALL}, speed=args.docking_speed,
                         duration_s=args.docking_seconds, seed=args.seed)
        print(f"  auto budget per worker {ms(s_b['live'].get('auto_budget_s'))}")
        print("\n".join(loop_lines(s_b) + method_lines(s_b)))
        for name, m in s_b["methods"].items():
            lv = m.get("live", {})
            if lv:
                ok = lv["coverage"] >= 0.95 and lv["staleness_s"]["p95"] <= s_b["live"]["period_s"]
                print(f"  target {name}: coverage >= 95 % and staleness p95 <= period -> {'met' if ok else 'NOT met'}")
    if "c" in parts:
        params = {}
        if run_b is not None:  # the trees of (b): the same surrogates, and no second 45 s tree build
            meta_b = json.loads((run_b / "run.json").read_text())
            for m in ("lmt", "cfe"):
                rp = (meta_b["methods"].get(m) or {}).get("reload_params") or {}
                if rp.get("tree_path"):
                    params[m] = {"tree_path": str((run_b / rp["tree_path"]).resolve())}
        s_c, _ = run(f"(c) docking at speed {args.docking_speed:g}, all four without budgets",
                     base / "c-docking-nobudget", env="docking", explainers=ALL, params=params,
                     speed=args.docking_speed, duration_s=args.docking_seconds, seed=args.seed)
        print("\n".join(loop_lines(s_c) + method_lines(s_c)))
        for name, m in s_c["methods"].items():
            lv = m.get("live")
            if lv:
                missed = s_c["steps"] - m["n"] + round(lv["deadline_miss_rate"] * m["n"])
                print(f"  {name}: misses {missed} of {s_c['steps']} steps (not explained {s_c['steps'] - m['n']}, "
                      f"explained after the deadline {round(lv['deadline_miss_rate'] * m['n'])})")
    if "d" in parts:
        print("\n== (d) SHAP standard-error honesty: run (b)'s budgeted attributions against full enumeration")
        print("\n".join(shap_honesty(run_b, args.max_shap_states, args.seed)))
    if "e" in parts:
        s2, _ = run(f"(e) pendulum, real time, 1 worker per core: lmt, shap_kernel ({cpus} CPUs)",
                    base / "e-pendulum-2", env="pendulum", explainers=["lmt", "shap_kernel"], speed=1.0,
                    duration_s=args.pendulum_seconds, baseline_seconds=args.baseline_seconds, seed=args.seed)
        print("\n".join(loop_lines(s2) + method_lines(s2)))
        print(f"\n== (e) 1 worker per core vs oversubscription on {cpus} CPUs (pendulum, real time)")
        for label, s in (("2 workers (lmt, shap_kernel)", s2), ("4 workers (all four, run (a))", pend4)):
            loop = s["live"]["loop"]
            d = loop["attached"]["period_error_s"]["p99"] - loop["baseline"]["period_error_s"]["p99"]
            per = ", ".join(f"{n} cov {pct(m['live']['coverage'])} p95 {ms(m['live']['staleness_s']['p95'])}"
                            for n, m in s["methods"].items() if "live" in m)
            print(f"  {label}: loop p99 {ms(loop['attached']['period_error_s']['p99'])} ({d * 1e3:+.2f} ms vs "
                  f"alone); {per}")
    if "f" in parts:
        if cpus < 2:
            print("\n== (f) skipped: reserving a CPU for the loop needs two usable CPUs")
        else:
            loop_cpu = sorted(os.sched_getaffinity(0))[0]
            s_f, _ = run(f"(f) pendulum, real time, all four, CPU {loop_cpu} reserved for the loop (workers on the "
                         f"other {cpus - 1})", base / "f-pendulum-4-loop-cpu", env="pendulum", explainers=ALL,
                         speed=1.0, duration_s=args.pendulum_seconds, baseline_seconds=args.baseline_seconds,
                         seed=args.seed, loop_cpu=loop_cpu)
            print("\n".join(loop_lines(s_f) + method_lines(s_f) + pendulum_targets(s_f)))
    print(f"\nrun folders in {base}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
