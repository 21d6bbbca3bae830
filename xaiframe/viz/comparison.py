"""Comparison figures of the methods in a run: latency, smoothness, surrogate fidelity.

* Latency: every explanation's latency per method on a log axis, the control
  period marked (Paper B Table 3's point: only the LMT keeps up).
* Smoothness: the per-step change of the normalised attributions
  (``sum_f |phi_t - phi_{t-1}|`` averaged over outputs, the runner's
  ``mean_abs_change``), as a distribution per method with its mean marked.
* Fidelity: per action, the surrogate's mean absolute error in % of the
  action's range, on this run's states (``|action - pred|``) and, when the
  method reported it at fit time, on its held-out data.
* Gap over time (:func:`gap_figure`, one per surrogate method): the
  surrogate's gap to the agent's action at every explained step, per action
  in % of its range, with the run's trust threshold as a line and the
  untrusted steps hatched and counted in the title, so an episode on which
  the surrogate tells the story of an action the agent did not take shows
  where and how far.
* Faithfulness over time (:func:`faithfulness_figure`): one panel per metric
  of ``metrics.csv`` (correlation, infidelity on a log axis, scale-free
  infidelity, deletion area and, at level ``full``, max-sensitivity), one
  line per attribution method over the measured steps of an episode, each
  panel titled with which way is better; the values are the recorded ones.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from xaiframe.run.records import read_metrics
from xaiframe.run.summary import records_in_trajectory
from xaiframe.viz.data import RunView, load_run, normalise_attributions, step_runs
from xaiframe.viz.style import NEGATIVE, OVERLAY, POSITIVE, feature_colors, new_figure

__all__ = ["latency_figure", "smoothness_figure", "fidelity_figure", "step_changes", "run_fidelity", "gap_figure",
           "faithfulness_figure", "METRIC_TITLES"]


def _horizontal() -> dict[str, object]:
    """``boxplot`` keyword for horizontal boxes (``vert`` is deprecated from matplotlib 3.10 on)."""
    import matplotlib

    major, minor = (int(v) for v in matplotlib.__version__.split(".")[:2])
    return {"orientation": "horizontal"} if (major, minor) >= (3, 10) else {"vert": False}


def _fmt_s(v: float) -> str:
    return f"{v * 1e6:.0f} µs" if v < 1e-3 else (f"{v * 1e3:.1f} ms" if v < 1 else f"{v:.2f} s")


def latency_figure(run: str | Path | RunView, *, dpi: float = 100.0) -> Figure:
    """Latency per explanation, one box per method (log axis), the control period as a dashed line."""
    rv = load_run(run)
    methods = rv.methods()
    if not methods:
        raise ValueError(f"{rv.path} has no records")
    lats = []
    for m in methods:
        df = rv.records[m]
        lat = df.loc[df["ok"].astype(int) == 1, "latency_s"].to_numpy(dtype=np.float64)
        lats.append(lat[np.isfinite(lat) & (lat > 0)])
    fig = new_figure(8.0, 0.55 * len(methods) + 1.6, dpi)
    ax = fig.add_subplot()
    y = np.arange(len(methods))[::-1]
    ax.boxplot([l if l.size else np.array([np.nan]) for l in lats], positions=y, widths=0.55, **_horizontal(),
               showfliers=True, patch_artist=True, boxprops=dict(facecolor="#DCEAF5", edgecolor=POSITIVE),
               medianprops=dict(color=POSITIVE, lw=2), flierprops=dict(marker=".", markersize=3, alpha=0.5))
    ax.set_yticks(y, methods, fontsize=10)
    ax.set_xscale("log")
    period = rv.deadline_s  # a live run's wall-clock period (control period / speed), else the control period
    label = "deadline (loop period)" if rv.is_live else "control period"
    finite = np.concatenate([l for l in lats if l.size] or [np.array([period])])
    ax.set_xlim(min(finite.min(), period) / 3.0, max(finite.max(), period) * 6.0)
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    ax.xaxis.set_major_locator(LogLocator(base=10.0))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: _fmt_s(v).replace(".0 ", " ")))
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.axvline(period, color=NEGATIVE, ls="--", lw=2)
    ax.text(period, len(methods) - 0.45, f" {label} {_fmt_s(period)}", color="#A05A00", fontsize=9,
            va="bottom")
    for yi, l in zip(y, lats):
        if l.size:
            ax.text(l.max() * 1.15, yi, f"p50 {_fmt_s(float(np.median(l)))}", va="center", fontsize=9)
    ax.set_xlabel("latency per explanation (log scale)")
    ax.set_ylim(-0.6, len(methods) - 0.1)
    ax.set_title("How long each explanation took", fontsize=11, loc="left")
    ax.grid(axis="x", which="both", alpha=0.25)
    fig.tight_layout()
    return fig


def step_changes(rv: RunView, method: str) -> np.ndarray:
    """Per consecutive pair of steps (within episodes): mean over outputs of ``sum_f |Δ phi|``, normalised phi."""
    out = []
    for ep in rv.episodes:
        steps, attr = rv.attributions(method, ep)
        if len(steps) < 2:
            continue
        phi = normalise_attributions(attr)
        out.append(np.abs(np.diff(phi, axis=0)).sum(axis=2).mean(axis=1))
    return np.concatenate(out) if out else np.zeros(0)


def smoothness_figure(run: str | Path | RunView, *, dpi: float = 100.0) -> Figure:
    """Distribution of the per-step attribution change per method (0 = constant, 2 = full flip), mean marked."""
    rv = load_run(run)
    methods = rv.methods("attribution")
    if not methods:
        raise ValueError(f"{rv.path} has no attribution records to compare smoothness on")
    changes = [step_changes(rv, m) for m in methods]
    fig = new_figure(8.0, 0.55 * len(methods) + 1.6, dpi)
    ax = fig.add_subplot()
    y = np.arange(len(methods))[::-1]
    ax.boxplot([c if c.size else np.array([np.nan]) for c in changes], positions=y, widths=0.55, **_horizontal(),
               patch_artist=True, boxprops=dict(facecolor="#DCEAF5", edgecolor=POSITIVE),
               medianprops=dict(color=POSITIVE, lw=2), flierprops=dict(marker=".", markersize=3, alpha=0.5))
    means = [float(c.mean()) if c.size else np.nan for c in changes]
    ax.plot(means, y, "D", color=OVERLAY, markersize=8, label="mean (summary's Δφ mean)", zorder=5)
    ax.set_yticks(y, methods, fontsize=10)
    ax.set_xlim(left=0)
    ax.set_xlabel("change of the normalised attributions from one step to the next (lower = smoother)")
    ax.set_ylim(-0.6, len(methods) - 0.1)
    ax.legend(loc="lower right", fontsize=8, frameon=False)
    ax.set_title("How smooth each method's explanations are", fontsize=11, loc="left")
    ax.grid(axis="x", alpha=0.25)
    fig.tight_layout()
    fig.xai_means = dict(zip(methods, means))
    return fig


def run_fidelity(rv: RunView, method: str) -> np.ndarray:
    """Mean |agent action - surrogate prediction| per action over the run, in % of each action's range."""
    err = []
    for ep in rv.episodes:
        steps, pred = rv.predictions(method, ep)
        df = rv.method_rows(method, ep, "attribution")
        act = df[[f"action.{a}" for a in rv.action_names]].to_numpy(dtype=np.float64)
        err.append(np.abs(act - pred))
    e = np.vstack(err)
    span = np.where(rv.action_high > rv.action_low, rv.action_high - rv.action_low, 1.0)
    return 100.0 * np.nanmean(e, axis=0) / span


def fidelity_figure(run: str | Path | RunView, *, dpi: float = 100.0) -> Figure:
    """Per action: each surrogate's error in % of the action's range, on the run and on its held-out data."""
    rv = load_run(run)
    methods = [m for m in rv.methods("attribution") if rv.is_surrogate(m)]
    if not methods:
        raise ValueError(f"{rv.path} has no surrogate method (e.g. lmt): there is no surrogate fidelity to show")
    acts = rv.action_names
    bars = []
    for m in methods:
        bars.append((f"{m}: this episode", run_fidelity(rv, m), POSITIVE, None))
        fid = rv.meta["methods"][m].get("extras", {}).get("fidelity")
        if isinstance(fid, dict) and isinstance(fid.get("outputs"), dict):
            held = np.array([float(fid["outputs"].get(a, {}).get("mae_pct", np.nan)) for a in acts])
            bars.append((f"{m}: held-out data", held, NEGATIVE, "//"))
    fig = new_figure(max(6.5, 0.9 * len(acts) * max(1, len(bars)) / 2 + 4.5), 3.6, dpi)
    ax = fig.add_subplot()
    x = np.arange(len(acts))
    w = min(0.8 / len(bars), 0.3)
    for k, (label, vals, colour, hatch) in enumerate(bars):
        pos = x - w * len(bars) / 2 + w * (k + 0.5)
        ax.bar(pos, vals, width=w, color=colour if hatch is None else "white", edgecolor=colour, hatch=hatch,
               label=label, lw=1.5)
        for p, v in zip(pos, vals):
            if np.isfinite(v):
                ax.text(p, v, f"{v:.2g}", ha="center", va="bottom", fontsize=8)
    ax.set_xticks(x, acts, fontsize=10)
    ax.set_ylabel("mean absolute error\n[% of the action's range]")
    ax.legend(fontsize=8, frameon=False, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.set_title("How closely the surrogate follows the agent", fontsize=11, loc="left")
    ax.grid(axis="y", alpha=0.25)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    fig.tight_layout()
    return fig


def gap_figure(run: str | Path | RunView, method: str, *, episode: int = 0, dpi: float = 100.0) -> Figure:
    """A surrogate's gap to the agent's action over ``episode``, per action in % of its range, threshold marked.

    Untrusted steps are hatched; the title counts them and names the worst
    gap, and an ``UNTRUSTED`` label says so in words when there are any.
    """
    rv = load_run(run)
    if not rv.is_surrogate(method):
        raise ValueError(f"{method} is not a surrogate method: its predictions are the black box's, there is no gap "
                         f"to show")
    t = rv.trust(method, episode)
    if t is None:
        raise ValueError(f"{method}'s records hold no gap to the agent (a run written before the trust columns, "
                         f"of a counterfactual surrogate)")
    if not len(t.steps):
        raise ValueError(f"{method} has no successful explanations in episode {episode}")
    dt = rv.control_period_s
    time = t.steps * dt
    outs = rv.action_names
    colours = feature_colors(len(outs))
    styles = ["-", "--", "-.", ":"]
    fig = new_figure(9.0, 3.8, dpi)
    ax = fig.add_subplot()
    for a, b in step_runs(t.steps, ~t.trusted):
        ax.axvspan((a - 0.5) * dt, (b + 0.5) * dt, facecolor="#FFF3C4", edgecolor="#D55E00", hatch="///", lw=0,
                   zorder=0)
    for j, o in enumerate(outs):
        ax.plot(time, t.gap_pct[:, j], color=colours[j], ls=styles[j % len(styles)], lw=1.4, label=o)
    ax.axhline(t.threshold_pct, color="#000000", ls="--", lw=1.5)
    ax.text(time[0], t.threshold_pct, f" threshold {t.threshold_pct:g} %", va="bottom", ha="left", fontsize=9)
    finite = t.gap_pct[np.isfinite(t.gap_pct)]
    top = max(2.0 * t.threshold_pct, float(finite.max()) * 1.1 if finite.size else 0.0)
    ax.set_ylim(0.0, top)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("|surrogate - agent|\n[% of the action's range]")
    ax.grid(alpha=0.25)
    ax.legend(fontsize=8, frameon=False, loc="upper left", bbox_to_anchor=(1.0, 1.0), title="action",
              title_fontsize=8)
    bad = int((~t.trusted).sum())
    what = "factual state" if rv.kind(method) == "counterfactual" else "explained state"
    title = f"{method}: gap to the agent's action at each {what}, episode {episode}"
    if bad:
        worst = np.unravel_index(int(np.nanargmax(np.where(np.isfinite(t.gap_pct), t.gap_pct, -1.0))),
                                 t.gap_pct.shape)
        title += (f"\nUNTRUSTED on {bad} of {len(t.trusted)} steps ({bad / len(t.trusted):.0%}, hatched); worst "
                  f"{outs[worst[1]]} off by {t.gap_pct[worst]:.0f} % at t = {time[worst[0]]:.4g} s")
    else:
        title += f"\ntrusted on every step (within {t.threshold_pct:g} % of range)"
    ax.set_title(title, fontsize=10, loc="left")
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    fig.tight_layout()
    fig.xai_untrusted_steps = t.steps[~t.trusted]
    return fig


#: panel title of each metrics.csv metric (which way is better)
METRIC_TITLES = {
    "correlation": "faithfulness correlation (higher better, -1..1)",
    "infidelity": "infidelity / range² (lower better, 0 = exact; log)",
    "infidelity_scaled": "scale-free infidelity (lower better, 0..1)",
    "deletion_auc": "deletion area (higher better, -1..1)",
    "max_sensitivity": "max-sensitivity (lower = more robust)",
}


def faithfulness_figure(run: str | Path | RunView, *, episode: int = 0, dpi: float = 100.0) -> Figure:
    """The attribution methods on the faithfulness metrics over ``episode``: one panel per metric, one line each.

    Reads ``metrics.csv`` (:func:`xaiframe.run.records.read_metrics`); ``ValueError`` when the run has none
    or no measured step in ``episode``. ``fig.xai_series[(metric, method)] = (steps, values)`` are the
    plotted (recorded) numbers.
    """

    rv = load_run(run)
    df = read_metrics(rv.path, rv.meta)
    if df is None:
        raise ValueError(f"{rv.path} has no metrics.csv: the run measured no faithfulness metrics (--metrics none, "
                         f"or a run written before them)")
    df = records_in_trajectory(df, rv.trajectory)
    df = df[df["episode"] == episode].sort_values(["step", "method"], kind="stable")
    if df.empty:
        raise ValueError(f"{rv.path}: no measured step in episode {episode}")
    metrics = [m for m in METRIC_TITLES if m in df.columns]
    methods = [m for m in rv.methods("attribution") if (df["method"] == m).any()]
    colours = feature_colors(max(len(methods), 1))
    styles = ["-", "--", "-.", ":"]
    markers = ["o", "s", "^", "D", "v", "P"]
    dt = rv.control_period_s
    fig = new_figure(9.0, 1.9 * len(metrics) + 0.9, dpi)
    axes = fig.subplots(len(metrics), 1, sharex=True, squeeze=False)[:, 0]
    series: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
    few = df["step"].nunique() <= 40
    for ax, metric in zip(axes, metrics):
        for k, m in enumerate(methods):
            rows = df[df["method"] == m]
            steps = rows["step"].to_numpy(dtype=np.int64)
            vals = rows[metric].to_numpy(dtype=np.float64)
            series[(metric, m)] = (steps, vals)
            shown = np.where(vals > 0, vals, np.nan) if metric == "infidelity" else vals
            ax.plot(steps * dt, shown, color=colours[k], ls=styles[k % len(styles)], lw=1.3,
                    marker=markers[k % len(markers)] if few else None, markersize=3.5, label=m)
        if metric == "infidelity" and np.isfinite(df[metric].where(df[metric] > 0)).any():
            from matplotlib.ticker import NullFormatter

            ax.set_yscale("log")
            ax.yaxis.set_minor_formatter(NullFormatter())
        if metric in ("correlation", "deletion_auc"):
            ax.axhline(0.0, color="#999999", lw=0.8)
        ax.set_title(METRIC_TITLES[metric], fontsize=9.5, loc="left")
        ax.grid(alpha=0.25)
        for side in ("top", "right"):
            ax.spines[side].set_visible(False)
    axes[0].legend(fontsize=8, frameon=False, loc="upper left", bbox_to_anchor=(1.0, 1.0), title="method",
                   title_fontsize=8)
    axes[-1].set_xlabel("time [s]")
    every = (rv.meta.get("metrics") or {}).get("every", 1) if isinstance(rv.meta.get("metrics"), dict) else 1
    fig.suptitle(f"Faithfulness on the black box, episode {episode} ({df['step'].nunique()} measured steps"
                 + (f", every {every} steps" if isinstance(every, int) and every > 1 else "") + ")",
                 fontsize=11, x=0.01, ha="left")
    fig.tight_layout()
    fig.xai_series = series
    return fig
