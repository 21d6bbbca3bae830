"""Text tables of a run's summary: the comparison table, trust and faithfulness lines, the live table.

The command line prints them and the HTML report shows them; both import them from here, so the report
never imports the command line."""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence


def table_lines(head: Sequence[str], rows: Sequence[Sequence[str]], right: Sequence[bool] = ()) -> list[str]:
    """Plain-text columns as wide as their widest cell (long plugin names never run into the next column)."""
    widths = [max([len(h)] + [len(r[j]) for r in rows]) for j, h in enumerate(head)]
    right = list(right) + [False] * (len(head) - len(right))

    def fmt(cells: Sequence[str]) -> str:
        return "  ".join(c.rjust(w) if r else c.ljust(w) for c, w, r in zip(cells, widths, right)).rstrip()

    return [fmt(head), "-" * len(fmt(head))] + [fmt(r) for r in rows]


def fmt_s(v: float | None) -> str:
    if v is None or not isinstance(v, (int, float)) or math.isnan(v):
        return "-"
    if v < 1e-3:
        return f"{v * 1e6:.0f} µs"
    if v < 1:
        return f"{v * 1e3:.1f} ms"
    return f"{v:.2f} s"


def fmt_num(v: float | None) -> str:
    return "-" if v is None or not isinstance(v, (int, float)) or math.isnan(v) else f"{v:.3f}"


def pct(v: Any) -> str:
    return "-" if not isinstance(v, (int, float)) or math.isnan(v) else f"{v:.0%}"


def counterfactual_rates(m: dict[str, Any]) -> str:
    """One wording of a counterfactual method's rates, used by the CLI table and the HTML report."""
    return (f"found {pct(m.get('found_rate'))}, valid {pct(m.get('validity_rate'))}, "
            f"feasible {pct(m.get('feasibility_rate'))} of those found")


def pct1(v: Any) -> str:
    return "-" if not isinstance(v, (int, float)) or math.isnan(v) else f"{v:.1f} %"


def trust_line(name: str, m: dict[str, Any]) -> str:
    """A surrogate's held-out vs on-episode fidelity, its untrusted share and its fallback, in one or two lines
    (used by the CLI table and the HTML report); ``""`` for methods without ``episode_fidelity``."""
    ef = m.get("episode_fidelity")
    if not isinstance(ef, dict):
        return ""
    parts = []
    fid = m.get("fidelity")
    if isinstance(fid, dict) and isinstance(fid.get("outputs"), dict) and fid["outputs"]:
        held = {o: v.get("mae_pct", float("nan")) for o, v in fid["outputs"].items() if isinstance(v, dict)}
        finite = {o: v for o, v in held.items() if isinstance(v, (int, float)) and not math.isnan(v)}
        if finite:
            o = max(finite, key=finite.get)
            parts.append(f"held-out {pct1(finite[o])} ({o})")
    where = "on this episode" if m.get("kind") != "counterfactual" else "on this episode at the factual states"
    worst = ef.get("worst_output")
    on_episode = f"{where} {pct1(ef.get('worst_mae_pct'))}" + (f" ({worst})" if worst else "")
    outs = ef.get("outputs") if isinstance(ef.get("outputs"), dict) else {}
    peaks = {o: v.get("max_pct") for o, v in outs.items() if isinstance(v, dict)
             and isinstance(v.get("max_pct"), (int, float)) and not math.isnan(v["max_pct"])}
    if peaks:
        o = max(peaks, key=peaks.get)
        on_episode += f", worst step {pct1(peaks[o])} ({o})"
    parts.append(on_episode)
    thr = ef.get("threshold_pct")
    thr_txt = f"{thr:g} %" if isinstance(thr, (int, float)) and not isinstance(thr, bool) else "?"
    line = (f"{name} fidelity " + " · ".join(parts) + f", {pct(ef.get('untrusted_share'))} of steps untrusted "
            f"(threshold {thr_txt} of range)")
    cf = ef.get("counterfactual")
    if isinstance(cf, dict) and cf.get("n"):
        line += (f"; tree at the counterfactuals off by {pct1(cf.get('worst_mae_pct'))} ({cf.get('worst_output')}) "
                 f"on average")
    fb = m.get("fallback")
    if isinstance(fb, dict):
        if fb.get("fit_error"):
            line += f"\n{name} fallback {fb.get('method')}: failed to fit ({fb['fit_error']}); untrusted steps had none"
        else:
            lat = fb.get("latency_s", {})
            line += (f"\n{name} fallback {fb.get('method')}: ran on {fb.get('runs', 0)} step(s) "
                     f"({pct(fb.get('share'))}), p50 {fmt_s(lat.get('p50'))}, p95 {fmt_s(lat.get('p95'))}"
                     + (f", {fb['errors']} error(s)" if fb.get("errors") else ""))
    return line


def format_table(summary: dict[str, Any]) -> str:
    """The comparison table printed by ``xaiframe compare``."""
    head = ["method", "kind", "n", "err", "mean", "p50", "p95", "p99", "miss", "Δφ mean", "Lip med"]
    rows, failed = [], []
    for name, m in summary["methods"].items():
        if m.get("fit_error"):
            rows.append([name, m.get("kind", "?"), "0", "-", "-", "-", "-", "-", "-", "-", "-"])
            failed.append(f"{name}: failed to fit: {m['fit_error']}")
            continue
        lat = m["latency_s"]
        sm = m.get("smoothness", {})
        rows.append([name, m["kind"], str(m["n"]), str(m["errors"]), fmt_s(lat["mean"]), fmt_s(lat["p50"]),
                     fmt_s(lat["p95"]), fmt_s(lat["p99"]), pct(m["deadline_miss_rate"]),
                     fmt_num(sm.get("mean_abs_change")), fmt_num(sm.get("lipschitz_median"))])
        if m.get("errors") and m.get("first_error"):
            what = "failed on every step" if m.get("failed") else f"failed on {m['errors']} step(s)"
            failed.append(f"{name}: {what}; first error: {m['first_error']}")
    lines = [f"{summary['env']}: {summary['episodes']} episode(s), {summary['steps']} steps, "
             f"control period {summary['control_period_s'] * 1e3:.0f} ms"]
    lines += table_lines(head, rows, right=[False, False] + [True] * 9)
    extra = []
    for name, m in summary["methods"].items():
        fid = m.get("fidelity")
        if fid:
            outs = ", ".join(f"{o} MAE {v['mae']:.3g} ({v['mae_pct']:.2f} % of range)" for o, v in fid["outputs"].items())
            extra.append(f"{name} tree on held-out states: {outs}; {fid['leaves']} leaves, depth {fid['min_depth']}-{fid['max_depth']}")
        trust = trust_line(name, m)
        if trust:
            extra.append(trust)
        if m.get("kind") == "counterfactual" and "validity_rate" in m:
            extra.append(f"{name}: {counterfactual_rates(m)}, leaves searched {fmt_num(m.get('leaves_searched'))}")
    ac = summary.get("action_change")
    if ac and not math.isnan(ac.get("mean_abs_change", float("nan"))):
        extra.append(f"agent action change per step: {100 * ac['mean_abs_change']:.1f} % of range on average ("
                     + ", ".join(f"{k} {100 * v:.1f} %" for k, v in ac["per_action"].items())
                     + ") - read Δφ next to it")
    lines += [""] + extra if extra else []
    if failed:
        lines += [""] + [f"error: {f}" for f in failed]
    lines.append("Δφ mean: mean L1 change of normalised attributions per step; Lip med: median ‖Δφ‖/‖Δstate‖; "
                 "miss: latency over the control period")
    lines += faithfulness_lines(summary)
    return "\n".join(lines)


def fmt_g(v: Any) -> str:
    if not isinstance(v, (int, float)) or isinstance(v, bool) or math.isnan(v):
        return "-"
    return f"{v:.3f}" if abs(v) >= 0.01 or v == 0 else f"{v:.1e}"


def faithfulness_lines(summary: dict[str, Any]) -> list[str]:
    """The second block of ``xaiframe compare``: per attribution method latency, smoothness and faithfulness.

    Empty when the run measured no metrics (``--metrics none``, or an older run)."""
    info = summary.get("metrics")
    if not isinstance(info, dict) or info.get("level") not in ("fast", "full"):
        return []
    head = ["method", "p50", "Δφ mean", "corr", "infid", "infid~", "del", "maxsens", "track", "still"]
    rows = []
    for name, m in summary.get("methods", {}).items():
        f = m.get("faithfulness")
        if m.get("kind") != "attribution" or not isinstance(f, dict):
            continue
        a = m.get("action_smoothness") if isinstance(m.get("action_smoothness"), dict) else {}
        sm = m.get("smoothness") if isinstance(m.get("smoothness"), dict) else {}
        rows.append([name, fmt_s((m.get("latency_s") or {}).get("p50")), fmt_num(sm.get("mean_abs_change")),
                     fmt_num(f.get("correlation")), fmt_g(f.get("infidelity")), fmt_num(f.get("infidelity_scaled")),
                     fmt_num(f.get("deletion_auc")), fmt_num(f.get("max_sensitivity")),
                     fmt_num(a.get("tracking")), fmt_num(a.get("still_change"))])
    if not rows:
        return []
    every = info.get("every", 1)
    which = "every step" if every == 1 else f"every {every} steps"
    ev = info.get("evaluations_per_step")
    rows_txt = f"{ev:.0f}" if isinstance(ev, (int, float)) and not math.isnan(ev) else "-"
    lines = ["", f"faithfulness on the black box ({info['level']}, {which}: {info.get('steps', 0)} steps), "
                 f"after the timed explanations"]
    lines += table_lines(head, rows, right=[False] + [True] * 9)
    lines.append(f"metrics cost per measured step: {rows_txt} black-box rows, {fmt_s(info.get('seconds_per_step'))}"
                 f" (all methods together)")
    lines.append("corr: faithfulness correlation (-1..1, higher better); infid: infidelity / range² (0 = exact);")
    lines.append("infid~: scale-free infidelity (0..1, lower better); del: deletion area (-1..1, higher better);")
    lines.append("maxsens: max-sensitivity (--metrics full; lower = more robust); track: corr(Δφ, Δaction)")
    lines.append("(higher = follows the action); still: Δφ where the action moved < 1 % of range (lower better)")
    return lines


def fmt_ms(v: Any) -> str:
    return "-" if not isinstance(v, (int, float)) or isinstance(v, bool) or math.isnan(v) else f"{v * 1e3:.2f}"


def format_live_table(summary: dict[str, Any]) -> str:
    """The table printed by ``xaiframe live``: per method coverage, staleness and misses; the loop with and without
    the explainers."""
    live = summary.get("live") if isinstance(summary.get("live"), dict) else {}
    period = live.get("period_s")
    loop = live.get("loop") if isinstance(live.get("loop"), dict) else {}
    speed = live.get("speed", loop.get("speed"))
    head = ["method", "coverage", "stale p50", "p95", "max", "miss", "skipped", "restarts", "budget", "met"]
    rows, failed = [], []
    for name, m in summary.get("methods", {}).items():
        if m.get("fit_error"):
            rows.append([name, "-", "-", "-", "-", "-", "-", "-", "-", "-"])
            failed.append(f"{name}: failed to fit: {m['fit_error']}")
            continue
        lv = m.get("live") if isinstance(m.get("live"), dict) else {}
        st = lv.get("staleness_s") if isinstance(lv.get("staleness_s"), dict) else {}
        b = lv.get("budget") if isinstance(lv.get("budget"), dict) else {}
        rows.append([name, pct(lv.get("coverage")), fmt_ms(st.get("p50")), fmt_ms(st.get("p95")), fmt_ms(st.get("max")),
                     pct(lv.get("deadline_miss_rate")), str(lv.get("skipped", "-")), str(lv.get("restarts", "-")),
                     fmt_ms(b.get("time_budget_s")) if b else "-", pct(b.get("met_rate")) if b else "-"])
        if m.get("errors") and m.get("first_error"):
            failed.append(f"{name}: failed on {m['errors']} explained step(s); first error: {m['first_error']}")
        reasons = lv.get("restart_reasons") if isinstance(lv.get("restart_reasons"), dict) else {}
        if lv.get("restarts") and reasons:  # why a worker was restarted: it crashed, hung or outgrew its memory
            failed.append(f"{name}: its worker was restarted {lv['restarts']} time(s) (" +
                          ", ".join(f"{k} {v}" for k, v in sorted(reasons.items())) + ")" +
                          (f"; given up: {lv['failed']}" if lv.get("failed") else ""))
    per = f"{period * 1e3:.3g} ms" if isinstance(period, (int, float)) else "?"
    sp = f"{speed:g}" if isinstance(speed, (int, float)) else "?"
    lines = [f"{summary.get('env')} live: {summary.get('steps', 0)} steps in {summary.get('episodes', 0)} episode(s), "
             f"speed {sp} (period {per}), {live.get('nproc', '?')} CPU(s), "
             f"{live.get('threads_per_worker', '?')} thread(s) per worker"]
    lines += table_lines(head, rows, right=[False] + [True] * 9)
    lines.append("coverage: share of the steps explained; stale: explanation end - state time (ms); miss: share of "
                 "explanations staler than one period; budget: time_budget_s (ms) and the share that met it")
    phases = loop_phases(loop)
    if phases:
        lrows = [[ph["label"], _text(ph["ticks"]), fmt_ms(ph["p50"]), fmt_ms(ph["p99"]), fmt_ms(ph["max"]),
                  fmt_ms(ph["late_p99"]), _text(ph["overruns"])] for ph in phases]
        lines += ["", "control loop (ms)"]
        lines += table_lines(["phase", "ticks", "period err p50", "p99", "max", "late p99", "overruns"], lrows,
                             right=[False] + [True] * 6)
        change = loop_p99_change(loop)
        if change is not None:
            lines.append(f"period error p99 with the explainers minus without: {change * 1e3:+.2f} ms")
        elif not isinstance(loop.get("baseline"), dict):
            lines.append("(no baseline: --baseline-seconds S measures the loop alone first)")
    if loop.get("interrupted"):
        lines.append("the loop was interrupted; the figures cover the steps before")
    if failed:
        lines += [""] + [f"error: {f}" for f in failed]
    return "\n".join(lines)


#: the control loop's phases in a live summary (``live.loop``) and how the tables call them
LOOP_PHASES = (("baseline", "loop alone"), ("attached", "explainers attached"))


def loop_phases(loop: Mapping[str, Any]) -> list[dict[str, Any]]:
    """A live summary's loop phases (``summary["live"]["loop"]``) as rows of raw figures in seconds.

    Each row: ``phase``, ``label``, ``ticks``, period error ``p50``/``p99``/``max``, ``late_p99``,
    ``overruns`` and ``loadavg`` (``None`` where the summary has no figure); the live table and the
    HTML report format the same rows.
    """
    rows = []
    for phase, label in LOOP_PHASES:
        ph = loop.get(phase)
        if not isinstance(ph, dict):
            continue
        pe = ph.get("period_error_s") if isinstance(ph.get("period_error_s"), dict) else {}
        la = ph.get("lateness_s") if isinstance(ph.get("lateness_s"), dict) else {}
        rows.append({"phase": phase, "label": label, "ticks": ph.get("ticks"), "p50": pe.get("p50"),
                     "p99": pe.get("p99"), "max": pe.get("max"), "late_p99": la.get("p99"),
                     "overruns": ph.get("overruns"), "loadavg": ph.get("loadavg_1min")})
    return rows


def loop_p99_change(loop: Mapping[str, Any]) -> float | None:
    """Period error p99 with the explainers attached minus the loop alone (s); ``None`` without both phases."""
    try:
        return float(loop["attached"]["period_error_s"]["p99"] - loop["baseline"]["period_error_s"]["p99"])
    except (KeyError, TypeError):
        return None


def _text(v: Any) -> str:
    return "-" if v is None else str(v)
