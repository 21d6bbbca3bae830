"""Draws docs/mcap_layout.png, the topic layout of ``xaiframe export --mcap`` beside a robot's bag.

    python docs/mcap_layout.py          # rewrites docs/mcap_layout.png

One timeline, one lane per topic. The lanes at the top are the robot's bag, the others are the export.
Every message about one state shares that state's time (the dashed line). An explanation's publish time
is later: it is when the explanation ended.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

OUT = Path(__file__).with_name("mcap_layout.png")
STEPS = list(range(10))
UNTRUSTED = {3, 4, 8}
LIVE_TAKEN = [0, 2, 5, 7, 9]  # a slow live method: latest wins, the other steps are skipped

BAG = "#7f7f7f"
STATE = "#1f77b4"
EXPL = "#2ca02c"
TRUST = "#9467bd"
BAD = "#d62728"
LIVE = "#ff7f0e"


def main() -> None:
    lanes = [  # (label, kind, steps, colour, note)
        ("/joint_states", "bag", [s / 4 for s in range(40)], BAG, "the robot's bag (its own clock)"),
        ("/cmd_vel", "bag", STEPS, BAG, ""),
        ("/xaiframe/run", "x", [0], STATE, "run.json, once"),
        ("/xaiframe/state", "x", STEPS, STATE, "trajectory.csv: state, reward"),
        ("/xaiframe/action", "x", STEPS, STATE, "trajectory.csv: action"),
        ("/xaiframe/lmt/attributions", "x", STEPS, EXPL, "output → feature → value, base, prediction"),
        ("/xaiframe/lmt/trust", "trust", STEPS, TRUST, "trusted, reason, gap, gap_pct (surrogates)"),
        ("/xaiframe/lmt/fallback", "x", sorted(UNTRUSTED), EXPL, "the fallback where lmt was untrusted"),
        ("/xaiframe/cfe/counterfactuals", "x", STEPS, EXPL, "found, valid, feasible, cf_state, cf_action"),
        ("/xaiframe/cfe/trust", "x", STEPS, TRUST, "the tree's gap, cf_gap"),
        ("/xaiframe/shap_kernel/attributions", "live", LIVE_TAKEN, LIVE, "in a live run: the states a worker took"),
        ("/xaiframe/shap_kernel/staleness", "live", LIVE_TAKEN, LIVE, "state_time_ns, staleness_s, skipped"),
    ]
    fig, ax = plt.subplots(figsize=(12.5, 5.6), dpi=110)
    n = len(lanes)
    for i, (label, kind, steps, colour, note) in enumerate(lanes):
        y = n - 1 - i
        ax.axhline(y, color="#e6e6e6", lw=0.8, zorder=0)
        if kind == "bag":
            ax.scatter(steps, [y] * len(steps), s=10 if len(steps) > 12 else 26, color=colour, marker="|"
                       if len(steps) > 12 else "o", zorder=3)
        elif kind == "trust":
            ok = [s for s in steps if s not in UNTRUSTED]
            ax.scatter(ok, [y] * len(ok), s=30, color=colour, zorder=3)
            bad = [s for s in steps if s in UNTRUSTED]
            ax.scatter(bad, [y] * len(bad), s=46, color=BAD, marker="X", zorder=3)
        else:
            ax.scatter(steps, [y] * len(steps), s=30, color=colour, zorder=3, marker="s" if kind == "live" else "o")
        ax.text(-0.45, y, label, ha="right", va="center", fontsize=9, family="monospace",
                color=BAG if kind == "bag" else "black")
        ax.text(9.55, y, note, ha="left", va="center", fontsize=8, color="#444444")
    # one state: every message about it at the same log time
    k = 5
    ax.axvline(k, color=STATE, ls="--", lw=1.1, zorder=1)
    ax.text(k, n - 0.35, "one state at time $t_5$: every message about it has log_time $t_5$", ha="center",
            va="bottom", fontsize=8.5, color=STATE)
    # publish time: later, when the explanation ended
    y_attr = n - 1 - 5
    ax.annotate("", xy=(k + 0.55, y_attr + 0.32), xytext=(k, y_attr + 0.05),
                arrowprops={"arrowstyle": "->", "color": EXPL, "lw": 1.0})
    ax.text(k + 0.6, y_attr + 0.34, "publish_time = when it ended (wall_end_ns)", fontsize=7.5, color=EXPL,
            va="center")
    ax.axhspan(n - 2.5, n - 0.5, color="#f4f4f4", zorder=-1)
    ax.set_xlim(-0.5, 9.5)
    ax.set_ylim(-0.7, n - 0.1)
    ax.set_yticks([])
    ax.set_xticks(STEPS, [f"$t_{s}$" for s in STEPS])
    ax.set_xlabel("log time: the state's own time (live: state_time_ns; offline: run start + episode offset + "
                  "sim_time_s; a bag's states: the bag's time)", fontsize=8.5)
    for side in ("left", "right", "top"):
        ax.spines[side].set_visible(False)
    ax.legend(handles=[
        plt.Line2D([], [], ls="", marker="o", color=STATE, label="state / action / run"),
        plt.Line2D([], [], ls="", marker="o", color=EXPL, label="explanation"),
        plt.Line2D([], [], ls="", marker="o", color=TRUST, label="trusted step"),
        plt.Line2D([], [], ls="", marker="X", color=BAD, label="untrusted step"),
        plt.Line2D([], [], ls="", marker="s", color=LIVE, label="live method (latest wins)"),
    ], loc="upper center", bbox_to_anchor=(0.45, -0.13), ncol=5, fontsize=8, frameon=False)
    fig.suptitle("xaiframe export --mcap: one topic per method and kind, on the robot's timeline", fontsize=11)
    fig.subplots_adjust(left=0.22, right=0.75, top=0.9, bottom=0.2)
    fig.savefig(OUT)
    print(OUT)


if __name__ == "__main__":
    main()
