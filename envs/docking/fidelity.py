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

from .dynamics import thrust_to_tau
from .env import DockingEnv
from .evaluate import HELD_OUT_SEED, episode_metrics, run_episodes

__all__ = ["force_moment_errors", "path_distance", "path_comparison"]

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
                    progress: bool = False) -> dict[str, Any]:
    """Agent and tree each drive the vessel from the same seeded starts; compare outcomes and paths."""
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
    }
