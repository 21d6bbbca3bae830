"""Figures of a live run (``xaiframe live``): how old each method's explanations were, how many steps it
explained, and whether the control loop kept its clock with the explainers attached.

* Staleness over time (:func:`staleness_figure`): each method's staleness
  (explanation end - state time) at every explained state, on a log axis,
  against the wall-clock time of the state since the live phase began; the
  loop's period (the deadline) as a dashed line, each method's p95 in the
  legend. A method above the line was showing the operator an explanation
  older than one step.
* Coverage (:func:`coverage_figure`): per method the share of the run's steps
  explained, failed (an error record, e.g. a worker that died mid-step) and
  never taken up (skipped: latest wins), with the restarts in the label.
* Loop (:func:`loop_figure`): the control loop's period error
  ``|(t_k - t_{k-1}) - period|`` per tick, alone (the baseline) and with the
  explainers attached, from ``loop.csv``: its distribution (the share of
  ticks with an error above x, log axes, p99 marked) and over time.

Each raises ``ValueError`` (the report shows it as a note) when the run is not
a live run or lacks what the figure needs.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from xaiframe.run.loop_file import LOOP_FILE, read_loop
from xaiframe.viz.data import RunView, load_run
from xaiframe.viz.style import NEGATIVE, POSITIVE, feature_colors, new_figure

__all__ = ["is_live", "live_period_s", "staleness_figure", "coverage_figure", "loop_figure", "loop_period_errors"]

_PHASES = (("baseline", "loop alone (baseline)", "#777777"), ("attached", "explainers attached", POSITIVE))


def is_live(rv: RunView) -> bool:
    """True for a run written by a live session (``run.json`` has ``live``)."""
    return rv.is_live


def live_period_s(rv: RunView) -> float:
    """The live loop's period in wall-clock seconds (the explanations' deadline)."""
    return rv.deadline_s


def _check_live(rv: RunView) -> None:
    if not is_live(rv):
        raise ValueError(f"{rv.path} is not a live run (run.json has no 'live'): it was explained step by step")


def _ms(v: float) -> str:
    return f"{v * 1e6:.0f} µs" if v < 1e-3 else (f"{v * 1e3:.1f} ms" if v < 1 else f"{v:.2f} s")


def _log_seconds_axis(ax: Any, axis: str = "y") -> None:
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    a = ax.yaxis if axis == "y" else ax.xaxis
    a.set_major_locator(LogLocator(base=10.0))
    a.set_major_formatter(FuncFormatter(lambda v, _: _ms(v).replace(".0 ", " ")))
    a.set_minor_formatter(NullFormatter())


def staleness_figure(run: str | Path | RunView, *, dpi: float = 100.0) -> Figure:
    """Staleness of every explained state per method over the run's wall-clock time; the period as a line."""
    rv = load_run(run)
    _check_live(rv)
    period = live_period_s(rv)
    methods = rv.methods()
    series = {}
    t_first = None
    for m in methods:
        df = rv.records[m]
        if "staleness_s" not in df.columns or "state_time_ns" not in df.columns:
            continue
        ok = df[df["ok"].astype(int) == 1]
        st = ok["staleness_s"].to_numpy(dtype=np.float64)
        t = ok["state_time_ns"].to_numpy(dtype=np.float64)
        keep = np.isfinite(st) & np.isfinite(t) & (st > 0)
        if not keep.any():
            continue
        order = np.argsort(t[keep])
        series[m] = (t[keep][order], st[keep][order])
        first = float(t[keep].min())
        t_first = first if t_first is None else min(t_first, first)
    if not series:
        raise ValueError(f"{rv.path} has no successful live records with a staleness to draw")
    fig = new_figure(9.0, 3.8, dpi)
    ax = fig.add_subplot()
    colours = feature_colors(len(methods))
    lo, hi = period, period
    for k, m in enumerate(methods):
        if m not in series:
            continue
        t, st = series[m]
        x = (t - t_first) * 1e-9
        p95 = float(np.percentile(st, 95))
        ax.plot(x, st, ".", ms=3, color=colours[k], alpha=0.35)
        ax.plot(x, st, "-", lw=0.8, color=colours[k], alpha=0.8,
                label=f"{m}: p95 {_ms(p95)}, over the period {np.mean(st > period):.0%}")
        lo, hi = min(lo, float(st.min())), max(hi, float(st.max()))
    ax.set_yscale("log")
    ax.set_ylim(lo / 2.0, hi * 2.5)
    _log_seconds_axis(ax, "y")
    ax.axhline(period, color=NEGATIVE, ls="--", lw=2)
    ax.text(0.0, period * 1.08, f"period {_ms(period)} (the deadline)", color="#A05A00", fontsize=9, va="bottom")
    ax.set_xlabel("wall-clock time of the explained state since the first one [s]")
    ax.set_ylabel("staleness (end − state time)")
    ax.legend(loc="upper right", fontsize=8, frameon=False, ncol=2 if len(series) > 3 else 1)
    ax.set_title("How old each explanation was when it was ready", fontsize=11, loc="left")
    ax.grid(alpha=0.25)
    fig.tight_layout()
    fig.xai_series = series
    return fig


def coverage_figure(run: str | Path | RunView, *, dpi: float = 100.0) -> Figure:
    """Per method: share of the steps explained, failed and never taken up (latest wins), restarts labelled."""
    rv = load_run(run)
    _check_live(rv)
    n_steps = len(rv.trajectory)
    if n_steps == 0:
        raise ValueError(f"{rv.path} has no steps")
    methods = rv.methods()
    if not methods:
        raise ValueError(f"{rv.path} has no records")
    workers = (rv.meta.get("live") or {}).get("workers") or {}
    shares = []
    for m in methods:
        df = rv.records[m]
        ok = int((df["ok"].astype(int) == 1).sum())
        err = int(len(df) - ok)
        shares.append((ok / n_steps, err / n_steps, max(0, n_steps - ok - err) / n_steps))
    fig = new_figure(8.0, 0.5 * len(methods) + 1.5, dpi)
    ax = fig.add_subplot()
    y = np.arange(len(methods))[::-1]
    ok_s = np.array([s[0] for s in shares])
    err_s = np.array([s[1] for s in shares])
    none_s = np.array([s[2] for s in shares])
    ax.barh(y, ok_s, color=POSITIVE, label="explained")
    ax.barh(y, err_s, left=ok_s, color="#D55E00", label="failed (error record)")
    ax.barh(y, none_s, left=ok_s + err_s, color="#DDDDDD", label="not explained (skipped: latest wins)")
    labels = []
    for m in methods:
        w = workers.get(m) if isinstance(workers, dict) else None
        r = w.get("restarts", 0) if isinstance(w, dict) else 0
        labels.append(m + (f"\n{r} restart(s)" if isinstance(r, int) and r else ""))
    for yi, s in zip(y, ok_s):
        ax.text(min(s, 1.0) - 0.01, yi, f"{s:.1%}", va="center", ha="right", color="white", fontsize=9,
                fontweight="bold") if s > 0.12 else ax.text(s + 0.01, yi, f"{s:.1%}", va="center", fontsize=9)
    ax.set_yticks(y, labels, fontsize=10)
    ax.set_xlim(0, 1)
    ax.set_xlabel(f"share of the run's {n_steps} steps")
    ax.set_ylim(-0.6, len(methods) - 0.1 + 0.6)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, 1.0), ncol=3, fontsize=8, frameon=False)
    ax.set_title("Coverage: how many steps each method explained", fontsize=11, loc="left", pad=14)
    fig.tight_layout()
    fig.xai_coverage = dict(zip(methods, ok_s.tolist()))
    return fig


def loop_period_errors(rv: RunView) -> dict[str, dict[str, np.ndarray]]:
    """``{phase: {"time_s", "period_error_s"}}`` of the loop's ticks (``loop.csv``); ``ValueError`` when absent."""
    _check_live(rv)
    loops = read_loop(rv.path)
    if not loops:
        raise ValueError(f"{rv.path} has no {LOOP_FILE} (the loop's ticks; written by 'xaiframe live')")
    period = live_period_s(rv)
    out = {}
    for phase, d in loops.items():
        acted = d["acted_s"]
        if acted.size < 2:
            continue
        out[phase] = {"time_s": acted[1:], "period_error_s": np.abs(np.diff(acted) - period)}
    if not out:
        raise ValueError(f"{rv.path}: {LOOP_FILE} has fewer than two ticks per phase")
    return out


def loop_figure(run: str | Path | RunView, *, dpi: float = 100.0) -> Figure:
    """The loop's period error alone vs with the explainers: its distribution (left) and over time (right)."""
    rv = load_run(run)
    errs = loop_period_errors(rv)
    period = live_period_s(rv)
    fig = new_figure(10.0, 3.8, dpi)
    ax, bx = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.0, 1.4]})
    floor = 1e-6  # 1 µs: errors below are drawn at it (a log axis has no 0)
    hi = floor
    for phase, label, colour in _PHASES:
        if phase not in errs:
            continue
        e = np.maximum(errs[phase]["period_error_s"], floor)
        hi = max(hi, float(e.max()))
        s = np.sort(e)
        exceed = 1.0 - np.arange(len(s)) / len(s)  # share of ticks with an error >= s
        p99 = float(np.percentile(e, 99))
        ax.step(s, exceed, where="post", color=colour, lw=1.6, label=f"{label}: p99 {_ms(p99)}")
        ax.axvline(p99, color=colour, ls=":", lw=1)
        bx.plot(errs[phase]["time_s"], e, ".", ms=2.5, color=colour, alpha=0.6, label=label)
    for a in (ax,):
        a.set_xscale("log")
        a.set_yscale("log")
        _log_seconds_axis(a, "x")
        a.set_xlim(floor, max(hi * 2, period))
        a.set_xlabel("period error |Δt − period|")
        a.set_ylabel("share of ticks with at least that error")
        a.grid(alpha=0.25, which="both")
        a.legend(loc="lower left", fontsize=8, frameon=False)
    bx.set_yscale("log")
    _log_seconds_axis(bx, "y")
    bx.set_ylim(floor / 2, max(hi * 3, period))
    bx.axhline(period, color=NEGATIVE, ls="--", lw=1.5)
    bx.text(0.0, period * 1.1, f"one period {_ms(period)}", color="#A05A00", fontsize=8, va="bottom")
    bx.set_xlabel("time since the phase's first tick [s]")
    bx.set_ylabel("period error per tick")
    bx.legend(loc="upper right", fontsize=8, frameon=False, markerscale=4)
    bx.grid(alpha=0.25)
    fig.suptitle(f"Control loop period error, alone and with the explainers (period {_ms(period)})", fontsize=11,
                 x=0.01, ha="left")
    fig.tight_layout()
    fig.xai_errors = errs
    return fig
