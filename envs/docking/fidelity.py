"""Docking-specific surrogate fidelity (Paper C §5.3–5.4, SPEC §7): forces/moment and path comparison.

Both functions take the agent and the surrogate as black boxes in physical
units (``[f1, f2, f3, a1, a2]`` in kN and deg), so any surrogate (an LMT, a
distilled network) can be compared with the agent.

* :func:`force_moment_errors`: many action combinations give the same net
  force, and a thruster's angle is irrelevant when its force is zero, so the
  actions' MAE alone can mislead; this compares the resulting body-frame
  forces and moment (eq. 13–15) of agent and tree on the same states.
* :func:`path_comparison`: the surrogate drives the vessel itself from the
  agent's starts; reports both success/contact rates, both mean returns and
  how far apart the two paths are.
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np

from ..scene_style import BERTH, FORCE, LAND, PATH, ROD, WATER
from .dynamics import thrust_to_tau
from .env import DockingEnv
from .evaluate import HELD_OUT_SEED, episode_metrics, run_episodes
from .harbour import default_harbour

__all__ = ["force_moment_errors", "path_distance", "path_comparison", "path_comparison_figure"]

_TAU_NAMES = ("Fx", "Fy", "T")
_TAU_UNITS = ("kN", "kN", "kN m")


def force_moment_errors(agent: Callable[[np.ndarray], np.ndarray], tree: Callable[[np.ndarray], np.ndarray],
                        states: np.ndarray) -> dict[str, Any]:
    """MAE (and std of the absolute error) of Fx, Fy, T between agent and tree on ``states``.

    Also in % of the range of the agent's values on these states, so the
    three are comparable.
    """
    X = np.asarray(states, dtype=np.float64)
    if X.ndim != 2 or X.shape[0] == 0:
        raise ValueError(f"states must be a non-empty (n, 9) array, got shape {X.shape}")
    ta, tt = thrust_to_tau(agent(X)), thrust_to_tau(tree(X))
    err = np.abs(ta - tt)
    span = ta.max(axis=0) - ta.min(axis=0)
    out: dict[str, Any] = {"n_states": int(len(X))}
    for i, (n, u) in enumerate(zip(_TAU_NAMES, _TAU_UNITS)):
        out[n] = {"mae": float(err[:, i].mean()), "std": float(err[:, i].std()), "unit": u,
                  "mae_pct_of_agent_range": float(100 * err[:, i].mean() / span[i]) if span[i] > 0 else None}
    return out


def path_distance(path_a: np.ndarray, path_b: np.ndarray) -> dict[str, float]:
    """How far apart two paths ``(T, >=2)`` of world positions are, in metres.

    ``mean_closest_m``: symmetric mean distance from each point of one path to
    the nearest point of the other (shape of the path, whatever the timing);
    ``mean_timewise_m``: mean distance between positions at the same step over
    the common length; ``final_m``: distance between the two end points.
    """
    a, b = np.asarray(path_a, dtype=np.float64)[:, :2], np.asarray(path_b, dtype=np.float64)[:, :2]
    if len(a) == 0 or len(b) == 0:
        raise ValueError("paths must not be empty")
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
    n = min(len(a), len(b))
    return {"mean_closest_m": float(0.5 * (d.min(axis=1).mean() + d.min(axis=0).mean())),
            "mean_timewise_m": float(np.linalg.norm(a[:n] - b[:n], axis=1).mean()),
            "final_m": float(np.linalg.norm(a[-1] - b[-1]))}


def path_comparison(agent: Callable[[np.ndarray], np.ndarray], tree: Callable[[np.ndarray], np.ndarray],
                    episodes: int = 100, seed: int = HELD_OUT_SEED, env: DockingEnv | None = None,
                    progress: bool = False, keep_paths: bool = False) -> dict[str, Any]:
    """Agent and tree each drive the vessel from the same seeded starts; compare outcomes and paths.

    With ``keep_paths`` the result also holds ``paths``: per episode the
    agent's and the tree's world paths ``(T+1, 6)`` (for
    :func:`path_comparison_figure`).
    """
    env = env if env is not None else DockingEnv()
    runs_a = run_episodes(agent, episodes, seed, env=env, progress=progress)
    runs_t = run_episodes(tree, episodes, seed, env=env, progress=progress)
    rows = []
    for (ea, pa), (et, pt) in zip(runs_a, runs_t):
        ma, mt = (episode_metrics(env, e.info, e.terminated, e.truncated) for e in (ea, et))
        rows.append({"seed": ea.seed, "agent_success": ma["success"], "tree_success": mt["success"],
                     "agent_contact": ma["contact"], "tree_contact": mt["contact"], "agent_return": ea.ret,
                     "tree_return": et.ret, **path_distance(pa, pt)})
    mean = lambda k: float(np.mean([r[k] for r in rows]))  # noqa: E731
    extra = {"paths": [(pa, pt) for (_, pa), (_, pt) in zip(runs_a, runs_t)]} if keep_paths else {}
    return {
        "episodes": len(rows), "seed": int(seed),
        "agent_success_rate": mean("agent_success"), "tree_success_rate": mean("tree_success"),
        "agent_contact_rate": mean("agent_contact"), "tree_contact_rate": mean("tree_contact"),
        "agent_mean_return": mean("agent_return"), "tree_mean_return": mean("tree_return"),
        "both_success_rate": float(np.mean([r["agent_success"] and r["tree_success"] for r in rows])),
        "mean_path_distance_m": mean("mean_closest_m"),
        "mean_timewise_distance_m": mean("mean_timewise_m"),
        "mean_final_distance_m": mean("final_m"),
        "per_episode": rows,
        **extra,
    }


def path_comparison_figure(result: dict[str, Any], max_episodes: int = 30, dpi: float = 100.0) -> Any:
    """The harbour from above with agent paths (solid) and tree paths (dashed) from the same starts.

    ``result`` is :func:`path_comparison`'s output with ``keep_paths=True``.
    The first ``max_episodes`` pairs are drawn, every episode the tree failed
    (contact or no berth) among them; a failed tree path ends in a cross.
    Returns a matplotlib Figure.
    """
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Polygon

    if "paths" not in result:
        raise ValueError("path_comparison_figure needs path_comparison(..., keep_paths=True)")
    rows, paths = result["per_episode"], result["paths"]
    failed = [i for i, r in enumerate(rows) if not r["tree_success"]]
    chosen = failed[:max_episodes]
    chosen += [i for i in range(len(rows)) if i not in set(chosen)][: max(0, max_episodes - len(chosen))]
    harbour = default_harbour()
    fig = Figure(figsize=(11.0, 6.5), dpi=dpi)
    axes = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.0, 1.15]})
    pts = [np.array([harbour.berth[:2]])] + [p[:, :2] for i in chosen for p in paths[i]]
    allp = np.vstack(pts)
    bx, by = float(harbour.berth[0]), float(harbour.berth[1])
    views = [(allp.min(axis=0) - 40.0, allp.max(axis=0) + 40.0, "all drawn starts"),
             (np.array([bx - 90.0, by - 110.0]), np.array([bx + 90.0, by + 30.0]), "at the berth")]
    for ax, (lo, hi, what) in zip(axes, views):
        ax.set_facecolor(WATER)
        for poly in harbour.obstacles.values():
            ax.add_patch(Polygon(poly[:, ::-1], closed=True, fc=LAND, ec="#8C7F66", lw=1, zorder=1))
        ax.add_patch(Polygon(harbour.hull_world(*harbour.berth)[:, ::-1], closed=True, fill=False, ec=BERTH,
                             lw=2, ls="--", zorder=2))
        for i in sorted(chosen):
            pa, pt = paths[i]
            bad = not rows[i]["tree_success"]
            ax.plot(pa[:, 1], pa[:, 0], color=PATH, lw=1.6, zorder=3)
            ax.plot(pt[:, 1], pt[:, 0], color=FORCE if bad else ROD, lw=1.4 if bad else 1.0, ls="--", zorder=4)
            ax.plot(pa[0, 1], pa[0, 0], marker="o", color="#333333", markersize=3, zorder=5)
            if bad:
                ax.add_patch(Polygon(harbour.hull_world(*pt[-1, :3])[:, ::-1], closed=True, fill=False,
                                     ec=FORCE, lw=1.2, zorder=6))
                ax.plot(pt[-1, 1], pt[-1, 0], marker="x", color=FORCE, markersize=7, mew=2, zorder=7)
        ax.set_xlim(lo[1], hi[1])
        ax.set_ylim(lo[0], hi[0])
        ax.set_aspect("equal")
        ax.set_xlabel("east [m]")
        ax.set_ylabel("north [m]")
        ax.set_title(what, fontsize=9)
    handles = [Line2D([], [], color=PATH, lw=1.6, label="agent"),
               Line2D([], [], color=ROD, lw=1.0, ls="--", label="tree (docked)"),
               Line2D([], [], color=FORCE, lw=1.4, ls="--", marker="x", label="tree (failed; hull where it ended)")]
    axes[0].legend(handles=handles, loc="lower left", fontsize=8, framealpha=0.9)
    n = len(rows)
    fig.suptitle(f"agent and tree from the same starts ({len(chosen)} of {n} drawn, every tree failure among "
                 f"them): agent {100 * result['agent_success_rate']:.0f} % docked, tree "
                 f"{100 * result['tree_success_rate']:.0f} %; mean path distance {result['mean_path_distance_m']:.1f} m",
                 fontsize=10)
    fig.tight_layout()
    return fig
