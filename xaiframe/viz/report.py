"""One self-contained HTML file per run: configuration, comparison table and every figure, images embedded.

The page needs no network and no other file: images are PNG (and one GIF
animation) data URIs, the style sheet is inline and there is no script. Figures that do not apply to
a run (fidelity without a surrogate, counterfactual views without a
counterfactual method) are left out with a one-line note saying why.

Trust: for every surrogate method the comparison section says, in a framed
``UNTRUSTED`` note, on what share of the steps its prediction was off the
agent's action by more than the run's threshold, lists those steps with the
reason and the fallback's presence, and a figure per surrogate draws the gap
over time with the threshold line (:func:`xaiframe.viz.comparison.gap_figure`);
the operator view is also shown at the first untrusted step.

Live runs (``xaiframe live``; ``run.json`` has ``live``): a section with each method's coverage,
staleness, deadline misses, skipped steps, restarts and budget, the control loop's period error
alone and with the explainers attached, and three figures (:mod:`xaiframe.viz.live`): staleness
over time against the period, coverage, and the loop's period error distribution. A live run's
records exist only for the steps its workers took up: every single-step view uses the explained
step nearest the one asked for, and steps without a record are skipped, not missing.

Faithfulness: a short table of each attribution method's means over the measured steps
(``summary.json``'s ``faithfulness`` and ``action_smoothness``) and a figure of the metrics over
time (:func:`xaiframe.viz.comparison.faithfulness_figure`, one panel per metric); a run without
``metrics.csv`` gets a note saying so instead.
"""
from __future__ import annotations

import base64
import html
import math
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable

import numpy as np
from matplotlib.figure import Figure

from xaiframe.core.artifacts import write_text_atomic
from xaiframe.run.summary import episode_fidelity, records_in_trajectory
from xaiframe.run.tables import counterfactual_rates, loop_p99_change, loop_phases, trust_line
from xaiframe.viz.animate import animate_episode
from xaiframe.viz.bars import attribution_bars
from xaiframe.viz.comparison import faithfulness_figure, fidelity_figure, gap_figure, latency_figure, smoothness_figure
from xaiframe.viz.counterfactual import counterfactual_view
from xaiframe.viz.data import RunView, load_run, step_runs
from xaiframe.viz.developer import developer_view
from xaiframe.viz.live import coverage_figure, is_live, live_period_s, loop_figure, staleness_figure
from xaiframe.viz.operator import operator_view
from xaiframe.viz.style import figure_png
from xaiframe.viz.tree import has_tree_path, tree_path_view

__all__ = ["write_report", "report_html"]

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,"DejaVu Sans",sans-serif;margin:0;background:#fafafa;
color:#222;line-height:1.45}
main{max-width:1180px;margin:0 auto;padding:18px 24px 60px;background:#fff}
h1{font-size:1.6em;margin:.2em 0}h2{font-size:1.25em;margin-top:1.8em;border-bottom:1px solid #ddd;padding-bottom:.2em}
h3{font-size:1.05em;margin:1.2em 0 .4em}
table{border-collapse:collapse;font-size:.9em;margin:.4em 0}th,td{padding:3px 9px;border-bottom:1px solid #e4e4e4}
th{background:#f0f0f0}.n{text-align:right}.t{text-align:left}
tr:nth-child(even) td{background:#fbfbfb}
figure{margin:1em 0 1.6em}figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:.88em;color:#555;max-width:900px}
.note{color:#8a5a00;font-size:.9em}.toc{font-size:.88em;margin:.6em 0 1em;line-height:1.8}
.toc a{color:#0a5c99;text-decoration:none;white-space:nowrap}.meta{color:#555}code{font-size:.9em}
.untrusted{border:3px solid #D55E00;background:#FFF3C4;padding:6px 10px;margin:.6em 0}
.untrusted b.mark{letter-spacing:.04em}.trusted{border-left:4px solid #0072B2;padding:2px 10px;margin:.6em 0}
"""


def _png_uri(fig: Figure, dpi: float) -> str:
    return "data:image/png;base64," + base64.b64encode(figure_png(fig, dpi)).decode("ascii")


def _fmt_s(v: Any) -> str:
    if not isinstance(v, (int, float)) or (isinstance(v, float) and math.isnan(v)):
        return "–"
    return f"{v * 1e6:.0f} µs" if v < 1e-3 else (f"{v * 1e3:.1f} ms" if v < 1 else f"{v:.2f} s")


def _fmt(v: Any, spec: str = ".3g") -> str:
    if isinstance(v, bool) or v is None:
        return "–" if v is None else str(v)
    if isinstance(v, (int, float)):
        return "–" if isinstance(v, float) and math.isnan(v) else format(v, spec)
    return html.escape(str(v))


def _is_number(cell: str) -> bool:
    return bool(cell) and (cell[0].isdigit() or cell[0] in "-–+.") and not cell.startswith("<")


def _table(head: list[str], rows: list[list[str]]) -> str:
    """An HTML table; numeric columns (judged by the first row) right-aligned, text left-aligned."""
    numeric = [all(_is_number(r[j]) or r[j] in ("", "–") for r in rows) if rows else False for j in range(len(head))]
    h = "".join(f"<th class='{'n' if n else 't'}'>{html.escape(c)}</th>" for c, n in zip(head, numeric))
    body = "".join("<tr>" + "".join(f"<td class='{'n' if n else 't'}'>{c}</td>" for c, n in zip(r, numeric))
                   + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _run_line(rv: RunView) -> str:
    m, s = rv.meta, rv.summary
    finished = "finished" if m.get("finished") else "<span class='note'>interrupted run (records up to the last step)</span>"
    return (f"<p class='meta'><b>{html.escape(str(m.get('env')))}</b> · agent: {html.escape(str(m.get('agent')))} · "
            f"{s.get('episodes', '–')} episode(s), {s.get('steps', '–')} steps · control period "
            f"{_fmt_s(rv.control_period_s)} · seed {html.escape(str(m.get('seed', '–')))} · started {_fmt(m.get('started_at'))} · "
            f"{finished}<br>run folder <code>{html.escape(str(rv.path))}</code></p>")


def _config_section(rv: RunView) -> str:
    m = rv.meta
    out = ["<h2 id='configuration'>Configuration</h2>", "<h3>Methods</h3>"]
    rows = []
    for name, info in m.get("methods", {}).items():
        params = ", ".join(f"{k}={v}" for k, v in info.get("params", {}).items())
        fit = (f"<span class='note'>failed: {html.escape(info['fit_error'])}</span>" if info.get("fit_error")
               else _fmt_s(info.get("fit_time_s")))
        rows.append([html.escape(name), html.escape(info.get("kind", "")), html.escape(info.get("class", "")), fit,
                     f"<code>{html.escape(params)}</code>"])
    out.append(_table(["method", "kind", "class", "fit time", "parameters"], rows))
    out.append("<h3>State features and actions</h3>")
    rows = [[html.escape(f), html.escape(u or ""), f"{lo:.4g} … {hi:.4g}", "state"]
            for f, u, lo, hi in zip(rv.feature_names, rv.feature_units, rv.state_low, rv.state_high)]
    rows += [[html.escape(a), html.escape(u or ""), f"{lo:.4g} … {hi:.4g}", "action"]
             for a, u, lo, hi in zip(rv.action_names, rv.action_units, rv.action_low, rv.action_high)]
    out.append(_table(["name", "unit", "valid range", ""], rows))
    return "\n".join(out)


def _comparison_section(rv: RunView, episode: int = 0) -> str:
    rows = []
    for name, e in rv.summary.get("methods", {}).items():
        if e.get("fit_error"):
            rows.append([html.escape(name), html.escape(e.get("kind", "")), "0", "–", "failed to fit", "", "", "", "",
                         "", ""])
            continue
        lat = e.get("latency_s", {})
        sm = e.get("smoothness", {})
        miss = e.get("deadline_miss_rate", float("nan"))
        extra = ""
        if e.get("kind") == "counterfactual":
            extra = html.escape(counterfactual_rates(e))
        rows.append([html.escape(name), html.escape(e.get("kind", "")), _fmt(e.get("n")), _fmt(e.get("errors")),
                     _fmt_s(lat.get("mean")), _fmt_s(lat.get("p50")), _fmt_s(lat.get("p95")), _fmt_s(lat.get("p99")),
                     "–" if not isinstance(miss, (int, float)) or math.isnan(miss) else f"{100 * miss:.0f} %",
                     _fmt(sm.get("mean_abs_change", float("nan"))) if sm else extra, _fmt(sm.get("lipschitz_median"))
                     if sm else ""])
    head = ["method", "kind", "n", "errors", "mean", "p50", "p95", "p99", "over period", "Δφ mean", "Lip. median"]
    ac = rv.summary.get("action_change") or {}
    moved = ac.get("mean_abs_change")
    action_note = ("" if not isinstance(moved, (int, float)) or math.isnan(moved) else
                   f" The agent's own action moved {100 * moved:.1f} % of its range per step on average ("
                   + ", ".join(f"{html.escape(k)} {100 * v:.1f} %" for k, v in ac.get("per_action", {}).items())
                   + "): an explanation that follows a jumpy action faithfully cannot be smooth.")
    return ("<h2 id='comparison'>Comparison</h2>" + _table(head, rows)
            + "<p class='meta'>Latency per explanation; <em>over period</em>: share of explanations slower than the "
              "control period; Δφ mean: mean change of the normalised attributions per step (0 = constant, 2 = full "
              "flip); Lip. median: median ‖Δφ‖ / ‖Δstate‖. Counterfactual methods show their found, valid (confirmed by the black box) and feasible rates."
            + action_note + (" In this live run the latency and its <em>over period</em> share are per explanation "
                             "against the simulated control period; the live table below has the staleness against "
                             "the loop's real period." if is_live(rv) else "")
            + "</p>" + _live_section(rv) + _trust_section(rv, episode) + _faithfulness_section(rv))


def _ms(v: Any) -> str:
    return "–" if not isinstance(v, (int, float)) or isinstance(v, bool) or math.isnan(v) else f"{v * 1e3:.2f}"


def _pct(v: Any) -> str:
    return "–" if not isinstance(v, (int, float)) or isinstance(v, bool) or math.isnan(v) else f"{100 * v:.1f} %"


def _live_section(rv: RunView) -> str:
    """A live run's per-method coverage/staleness table and the loop's period error alone vs attached."""
    if not is_live(rv):
        return ""
    live = rv.meta["live"]
    period = live_period_s(rv)
    rows = []
    for name, e in rv.summary.get("methods", {}).items():
        lv = e.get("live") if isinstance(e, dict) and isinstance(e.get("live"), dict) else None
        if lv is None:
            why = "failed to fit" if isinstance(e, dict) and e.get("fit_error") else "–"
            rows.append([html.escape(name), why] + [""] * 9)
            continue
        st = lv.get("staleness_s") if isinstance(lv.get("staleness_s"), dict) else {}
        b = lv.get("budget") if isinstance(lv.get("budget"), dict) else {}
        rows.append([html.escape(name), _pct(lv.get("coverage")), _fmt(lv.get("explained")), _ms(st.get("p50")),
                     _ms(st.get("p95")), _ms(st.get("p99")), _ms(st.get("max")), _pct(lv.get("deadline_miss_rate")),
                     _fmt(lv.get("skipped")), _fmt(lv.get("restarts")),
                     (f"{_ms(b.get('time_budget_s'))} ms, met {_pct(b.get('met_rate'))}" if b else "–")])
    head = ["method", "coverage", "records", "stale p50 ms", "p95", "p99", "max", "over period", "skipped",
            "restarts", "budget"]
    speed = live.get("speed")
    out = ["<h3 id='live'>Live run</h3>",
           f"<p class='meta'>The agent ran on a wall clock at speed {_fmt(speed, 'g')} (one step every "
           f"{_fmt_s(period)}, the explanations' deadline), each explainer in its own process on "
           f"{_fmt(live.get('nproc'))} CPU(s) with {_fmt(live.get('threads_per_worker'))} thread(s) each; a free worker "
           f"takes the newest state (latest wins), so a slow method explains fewer steps instead of delaying the "
           f"loop. Steps without a record were not taken up: they are skipped, not missing.</p>",
           _table(head, rows),
           "<p class='meta'>Coverage: share of the run's steps with a successful explanation; staleness: "
           "explanation end − the state's time (what an operator's screen lags behind); over period: share of "
           "explanations staler than one period; budget: the median time budget and the share that met it.</p>"]
    loop = live.get("loop") if isinstance(live.get("loop"), dict) else {}
    lrows = [[ph["label"], _fmt(ph["ticks"]), _ms(ph["p50"]), _ms(ph["p99"]), _ms(ph["max"]), _ms(ph["late_p99"]),
              _fmt(ph["overruns"]), _fmt(ph["loadavg"], ".2f")] for ph in loop_phases(loop)]
    if lrows:
        out.append(_table(["control loop", "ticks", "period error p50 ms", "p99", "max", "lateness p99",
                           "overruns", "load avg"], lrows))
        note = ("No baseline was measured (<code>--baseline-seconds S</code> runs the loop alone first)."
                if not isinstance(loop.get("baseline"), dict) else "")
        change = loop_p99_change(loop)
        if change is not None:
            note = f"Period error p99 with the explainers minus without: {change * 1e3:+.2f} ms."
        out.append(f"<p class='meta'>Period error: |time between two ticks − period|; lateness: tick − its "
                   f"scheduled time; overruns: ticks found late by more than a period (skipped, never caught up "
                   f"in a burst); load avg: the machine's 1-minute load when the phase began. {note}"
                   + (" <span class='note'>The loop was interrupted.</span>" if loop.get("interrupted") else "")
                   + "</p>")
    return "\n".join(out)


def _has_metrics(rv: RunView) -> bool:
    info = rv.summary.get("metrics")
    return (rv.path / "metrics.csv").is_file() and isinstance(info, dict) and info.get("level") in ("fast", "full")


def _faithfulness_section(rv: RunView) -> str:
    """Means of the faithfulness metrics per attribution method, or a note that the run measured none."""
    if not rv.methods("attribution"):
        return ""
    title = "<h3 id='faithfulness'>Faithfulness on the black box</h3>"
    if not _has_metrics(rv):
        return (title + "<p class='note'>This run measured no faithfulness metrics (<code>--metrics none</code>, or "
                        "a run written before them): there is no metrics.csv.</p>")
    info = rv.summary["metrics"]
    rows = []
    for name in rv.methods("attribution"):
        e = rv.summary.get("methods", {}).get(name, {})
        f = e.get("faithfulness") if isinstance(e.get("faithfulness"), dict) else {}
        a = e.get("action_smoothness") if isinstance(e.get("action_smoothness"), dict) else {}
        rows.append([html.escape(name), _fmt(f.get("steps")), _fmt(f.get("correlation")), _fmt(f.get("infidelity")),
                     _fmt(f.get("infidelity_scaled")), _fmt(f.get("deletion_auc")), _fmt(f.get("max_sensitivity")),
                     _fmt(a.get("tracking")), _fmt(a.get("still_change"))])
    head = ["method", "steps", "correlation ↑", "infidelity ↓", "infidelity scaled ↓", "deletion ↑",
            "max-sensitivity ↓", "tracking ↑", "still change ↓"]
    every = info.get("every", 1)
    cost = info.get("seconds_per_step")
    return (title + _table(head, rows)
            + f"<p class='meta'>Means over the measured steps (level <code>{html.escape(str(info.get('level')))}"
              f"</code>, every {_fmt(every)} step(s), {_fmt(info.get('steps'))} steps; "
              f"{_fmt(info.get('evaluations_per_step'), '.0f')} black-box rows and {_fmt_s(cost)} per measured "
              f"step, after the timed explanations). Measured on the black box, never a surrogate; removing a "
              f"feature sets it to the background mean (Kernel SHAP's own game, so SHAP is favoured by "
              f"construction; the LMT's attributions are a leaf decomposition relative to 0). Tracking: "
              f"correlation of the explanation's change with the action's change (a calm explanation of a "
              f"chattering policy scores about 0); still change: explanation change where the action moved less "
              f"than 1 % of its range. Max-sensitivity only with <code>--metrics full</code>.</p>")


def _episode_fidelity(rv: RunView, name: str) -> dict[str, Any] | None:
    """The summary's ``episode_fidelity`` of a surrogate, recomputed from the records when the summary predates it."""
    e = rv.summary.get("methods", {}).get(name, {})
    if isinstance(e.get("episode_fidelity"), dict):
        return e["episode_fidelity"]
    df = rv.records.get(name)
    if df is None:
        return None
    return episode_fidelity(records_in_trajectory(df, rv.trajectory), rv.kind(name), rv.action_names,
                            rv.action_low, rv.action_high, rv.trust_threshold)


def _trust_section(rv: RunView, episode: int, max_ranges: int = 12) -> str:
    """Per surrogate: held-out vs on-episode fidelity, an UNTRUSTED note and the untrusted steps with reasons."""
    out = []
    for name in rv.methods():
        if not rv.is_surrogate(name):
            continue
        ef = _episode_fidelity(rv, name)
        if ef is None:
            out.append(f"<p class='note'>{html.escape(name)}: its records hold no gap to the agent (a run written "
                       f"before the trust columns), so its trust is not shown.</p>")
            continue
        entry = {**rv.summary.get("methods", {}).get(name, {}), "episode_fidelity": ef}
        entry.setdefault("kind", rv.kind(name))
        line = html.escape(trust_line(name, entry)).replace("\n", "<br>")
        share = ef.get("untrusted_share")
        if not isinstance(share, (int, float)) or math.isnan(share) or share == 0:
            out.append(f"<p class='trusted'><b>{html.escape(name)}</b>: trusted on every explained step. {line}</p>")
            continue
        t = rv.trust(name, episode) if episode in rv.episodes else None
        items = []
        if t is not None:
            ranges = step_runs(t.steps, ~t.trusted)
            reason_at = dict(zip(t.steps.tolist(), t.reasons))
            dt = rv.control_period_s
            for a, b in ranges[:max_ranges]:
                inside = (t.steps >= a) & (t.steps <= b)
                g = np.where(np.isfinite(t.gap_pct), t.gap_pct, np.inf).max(axis=1)
                k = int(np.flatnonzero(inside)[np.argmax(g[inside])])  # the stretch's worst step
                worst = int(t.steps[k])
                why = reason_at.get(worst, "") or t.at(worst)[1]
                ran = sum(rv.fallback_row(name, episode, int(s_)) is not None for s_ in t.steps[inside])
                fb = f" · the fallback explained {ran} of its {int(inside.sum())} step(s)" if ran else ""
                when = f"step {a} (t = {a * dt:.4g} s)" if a == b else f"steps {a}–{b} (t = {a * dt:.4g}–{b * dt:.4g} s)"
                items.append(f"<li>{when}: worst at step {worst}: {html.escape(why)}{fb}</li>")
            if len(ranges) > max_ranges:
                items.append(f"<li>… and {len(ranges) - max_ranges} more stretches</li>")
        out.append(f"<div class='untrusted'><b class='mark'>UNTRUSTED</b>: <b>{html.escape(name)}</b>'s prediction "
                   f"was off the agent's action by more than {100 * rv.trust_threshold:g} % of range on "
                   f"{100 * share:.0f} % of the explained steps; "
                   + ("its attributions there describe an action the agent did not take. "
                      if rv.kind(name) == "attribution" else
                      "its tree's picture of the agent there is wrong, so the search for the nearest counterfactual "
                      "started from a wrong place (each counterfactual itself is confirmed by the black box). ")
                   + f"{line}"
                   + (f"<ul>{''.join(items)}</ul>" if items else "") + "</div>")
    if not out:
        return ""
    return ("<h3 id='trust'>Trust in the surrogates</h3>" + "".join(out)
            + "<p class='meta'>A surrogate's step is trusted when its prediction is within the threshold of the "
              "agent's action on every output; held-out: its error on states it was not fitted on (at fit time).</p>")


def _animation_uri(rv: RunView, method: str, episode: int, dpi: float, max_frames: int) -> str:
    """The operator view of the episode as an embedded GIF (the explanation moving with the system)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = animate_episode(rv, method, Path(tmp) / "episode.gif", episode=episode, max_frames=max_frames,
                               dpi=min(dpi, 60.0), progress=False)
        return "data:image/gif;base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def report_html(run: str | Path | RunView, *, episode: int = 0, dpi: float = 100.0, progress: bool = False,
                animation: bool = True, animation_frames: int = 40, step: int | None = None) -> str:
    """The report page as a string (see :func:`write_report`)."""
    from tqdm.auto import tqdm

    if not (isinstance(dpi, (int, float)) and 10 <= dpi <= 1000):
        raise ValueError(f"dpi must be a number from 10 to 1000, got {dpi!r}")
    rv = load_run(run)
    attr = rv.methods("attribution")
    cf = rv.methods("counterfactual")
    if episode not in rv.episodes:
        raise ValueError(f"episode {episode} is not in {rv.path}; episodes: {rv.episodes}")
    steps = rv.episode(episode)[0]
    if step is not None:
        step = rv.step_index(step, episode)
    jobs: list[tuple[str, str, Callable[[], Figure | str]]] = []
    if is_live(rv):
        per = _fmt_s(live_period_s(rv))
        jobs += [
            ("Live · staleness over time",
             f"Each method's staleness (explanation end − state time) at every state it explained, against the "
             f"wall-clock time of the run; the dashed line is the loop's period ({per}), the deadline: points above "
             f"it were older than one step when they were ready.", lambda: staleness_figure(rv, dpi=dpi)),
            ("Live · coverage",
             "Share of the run's steps each method explained, failed on, or never took up because a newer state "
             "was waiting when its worker became free (latest wins).", lambda: coverage_figure(rv, dpi=dpi)),
            ("Live · control loop period error",
             "The loop's period error per tick, alone (the baseline, before any explainer process existed) and "
             "with the explainers attached: left the share of ticks with at least a given error (dotted: p99), "
             "right over time against one period.", lambda: loop_figure(rv, dpi=dpi)),
        ]
    jobs.append(("Latency", "Every explanation's latency per method on a log axis; the dashed line is the control "
                            "period: a method right of it cannot keep up with the system.",
                 lambda: latency_figure(rv, dpi=dpi)))
    if attr:
        jobs.append(("Smoothness", "How much the normalised attributions change from one step to the next; smooth "
                                   "explanations of a smoothly moving system stay low.",
                     lambda: smoothness_figure(rv, dpi=dpi)))
    if attr and _has_metrics(rv):
        jobs.append((f"Faithfulness over time, episode {episode}",
                     "Each attribution method's faithfulness at every measured step, scored on the black box (one "
                     "panel per metric; the title says which way is better). Every method at a step was scored with "
                     "the same random draws, so differences between the lines are differences of the explanations.",
                     lambda: faithfulness_figure(rv, episode=episode, dpi=dpi)))
    jobs.append(("Surrogate fidelity", "Error of each surrogate's prediction against the agent's action, in % of "
                                       "the action's range.", lambda: fidelity_figure(rv, dpi=dpi)))
    for m in rv.methods():
        if rv.is_surrogate(m) and len(steps):
            jobs.append((f"Surrogate gap over time · {m}",
                         f"{m}'s prediction against the agent's action at every explained step, per action in % of "
                         f"its range; the dashed line is the trust threshold, hatched stretches are the untrusted "
                         f"steps (their attributions describe an action the agent did not take).",
                         lambda m=m: gap_figure(rv, m, episode=episode, dpi=dpi)))
    if attr and len(steps):
        jobs.append((f"Developer view, episode {episode}",
                     "Per action (rows): each method's attributions over time on shared axes, the action itself "
                     "(agent vs surrogate, gap shaded), and the states scaled to their valid ranges.",
                     lambda: developer_view(rv, episode=episode, dpi=dpi)))
        for m in attr:
            ok_steps = rv.method_rows(m, episode)["step"].to_numpy()
            if not len(ok_steps):
                continue
            wanted = steps[len(steps) // 2] if step is None else step
            mid = int(ok_steps[np.argmin(np.abs(ok_steps - wanted))])  # nearest explained step
            jobs.append((f"Operator view · {m} · step {mid}",
                         "The system as the operator sees it and the compressed attributions: which group of "
                         "features the decision rests on.", lambda m=m, s=mid: operator_view(rv, m, s, episode=episode,
                                                                                             dpi=dpi)))
            jobs.append((f"Attributions · {m} · step {mid}",
                         "Each feature's contribution to each action at this step (blue: pushes the action up; "
                         "orange: pushes it down).", lambda m=m, s=mid: attribution_bars(rv, m, s, episode=episode,
                                                                                           dpi=dpi)))
            t = rv.trust(m, episode) if rv.is_surrogate(m) else None
            bad = t.steps[~t.trusted] if t is not None else np.zeros(0, dtype=np.int64)
            if len(bad) and int(bad[0]) != mid:
                first = int(bad[0])
                jobs.append((f"Operator view · {m} · step {first} (first untrusted step)",
                             f"The operator view where {m} is first untrusted: the label says so"
                             + (f" and the bars are {rv.fallback_method}'s, the fallback's" if
                                rv.fallback_row(m, episode, first) is not None else
                                " and its bars are drawn hatched: not the agent's story") + ".",
                             lambda m=m, s=first: operator_view(rv, m, s, episode=episode, dpi=dpi)))
            if has_tree_path(rv, m):
                jobs.append((f"Decision path · {m} · step {mid}",
                             "The surrogate tree's decisions from the root to this step's leaf, and the leaf's "
                             "linear function per action.", lambda m=m, s=mid: tree_path_view(rv, m, s, episode=episode,
                                                                                                 dpi=dpi)))
    if animation and attr and len(steps):
        shown = ([m for m in attr if rv.is_surrogate(m)] or attr)[0]  # the real-time one (LMT) when there is one
        jobs.append((f"Animation · {shown} · operator view",
                     f"The operator view of episode {episode}, step by step ({animation_frames} frames at most).",
                     lambda m=shown: _animation_uri(rv, m, episode, dpi, animation_frames)))
    for m in cf:
        cf_step = step
        if step is not None and is_live(rv):  # a live run explains some steps only: the nearest explained one
            ok_steps = rv.method_rows(m, episode)["step"].to_numpy()
            if len(ok_steps):
                cf_step = int(ok_steps[np.argmin(np.abs(ok_steps - step))])
        jobs.append((f"Counterfactual · {m}", "The counterfactual state and the black box's action there (second "
                                              "colour, dashed) over the actual ones, with the Δ table and the "
                                              "sentence form.", lambda m=m, s=cf_step: counterfactual_view(rv, m, s, episode=episode,
                                                                                               dpi=dpi)))
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
             f"<meta name='viewport' content='width=device-width, initial-scale=1'>"
             f"<title>xaiframe report · {html.escape(rv.env)} · {html.escape(rv.path.name)}</title>"
             f"<style>{_CSS}</style></head><body><main>",
             f"<h1>xaiframe report: {html.escape(rv.env)}</h1>", _run_line(rv), "{toc}",
             _comparison_section(rv, episode), "<h2 id='figures'>Figures</h2>"]
    toc = []
    for k, (title, caption, make) in enumerate(tqdm(jobs, desc="report figures", unit="fig", file=sys.stderr,
                                                    disable=not progress, leave=False)):
        toc.append(f"<a href='#fig{k}'>{html.escape(title)}</a>")
        try:
            fig = make()
        except ValueError as exc:
            parts.append(f"<h3 id='fig{k}'>{html.escape(title)}</h3><p class='note'>Not shown: "
                         f"{html.escape(str(exc))}</p>")
            continue
        if isinstance(fig, str):  # already an embedded image (the animation)
            uri = fig
        else:
            uri = _png_uri(fig, dpi)
            fig.clear()
        parts.append(f"<figure><h3 id='fig{k}'>{html.escape(title)}</h3><img src='{uri}' alt='{html.escape(title)}'>"
                     f"<figcaption>{html.escape(caption)}</figcaption></figure>")
    parts.append(_config_section(rv))
    parts.append("<p class='meta'>Written by xaiframe; this file is self-contained (images embedded).</p>"
                 "</main></body></html>")
    toc.append("<a href='#configuration'>Configuration</a>")
    parts[parts.index("{toc}")] = "<nav class='toc'>" + " · ".join(toc) + "</nav>"
    return "\n".join(parts)


def write_report(run: str | Path | RunView, out: str | Path | None = None, *, episode: int = 0, dpi: float = 100.0,
                 progress: bool = True, animation: bool = True, step: int | None = None) -> Path:
    """Write the report (default ``RUN_DIR/report.html``); returns its path.

    ``animation`` embeds the episode's operator view as a GIF (a few seconds more to write); ``step`` is
    the step of the single-step views (default: the middle of the episode; for counterfactuals the first
    step with one). The file is written atomically: a failure (disk full) leaves no partial file behind.
    """
    rv = load_run(run)
    path = Path(out) if out is not None else rv.path / "report.html"
    if path.suffix.lower() not in (".html", ".htm"):
        raise ValueError(f"the report is an HTML file; give an output path ending in .html, got {path}")
    text = report_html(rv, episode=episode, dpi=dpi, progress=progress, animation=animation, step=step)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, text)  # a temp file renamed: a full disk leaves no half report behind
    return path
