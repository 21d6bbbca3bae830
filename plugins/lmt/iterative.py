"""Iterative tree building (Paper A §III, Paper C Algorithm 2).

Repeat: build a tree on the data so far; find where it disagrees most with the
black box (the worst states of a fresh candidate pool drawn with
``sample_states``) and, when an environment is at hand, let the tree drive the
system itself and take the states of the episodes where it does worse than
the agent from the same start ("episodes that did not end successfully");
label those with the black box and add them. Every iteration's tree is scored
on an independent validation set and the best one is kept.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from xaiframe.core.blackbox import BlackBox
from xaiframe.core.environment import StateDomain
from xaiframe.core.rollout import run_episode

from .tree import LinearModelTree

__all__ = ["IterationRecord", "IterativeResult", "build_iteratively", "validation_score"]


@dataclass
class IterationRecord:
    iteration: int
    n_train: int
    score: float  # mean over outputs of MAE / output range on the validation set
    leaves: int
    added_disagreement: int = 0
    added_rollout: int = 0


@dataclass
class IterativeResult:
    best: LinearModelTree
    best_iteration: int
    history: list[IterationRecord] = field(default_factory=list)
    X: np.ndarray | None = None
    Y: np.ndarray | None = None


def validation_score(est: LinearModelTree, X: np.ndarray, Y: np.ndarray, span: np.ndarray) -> float:
    """Mean over outputs of the MAE in fractions of the output range (lower is better)."""
    return float(np.mean(np.abs(est.predict(X) - Y).mean(axis=0) / span))


def _tree_failure_states(env: Any, black_box: BlackBox, est: LinearModelTree, seeds: list[int],
                         max_steps: int | None) -> np.ndarray:
    """States of episodes the tree drives worse than the agent (lower return, or terminated where the agent was not)."""
    def tree_policy(x: np.ndarray) -> np.ndarray:
        return est.predict(x)

    out = []
    for s in seeds:
        agent_ep = run_episode(env, black_box, s, max_steps)
        tree_ep = run_episode(env, tree_policy, s, max_steps)
        worse = tree_ep.ret < agent_ep.ret - 0.05 * abs(agent_ep.ret) or (tree_ep.terminated and not agent_ep.terminated)
        if worse and tree_ep.length:
            out.append(tree_ep.states)
    n_f = len(black_box.feature_names)
    return np.concatenate(out) if out else np.zeros((0, n_f))


def build_iteratively(black_box: BlackBox, domain: StateDomain, make_tree: Callable[[], LinearModelTree],
                      X: np.ndarray, Y: np.ndarray, X_val: np.ndarray, Y_val: np.ndarray, iterations: int,
                      n_new: int, rng: np.random.Generator, env: Any = None, rollouts: int = 0,
                      rollout_seed: int = 500_000, max_steps: int | None = None, pool_factor: int = 5,
                      progress: bool = False) -> IterativeResult:
    """Algorithm 2: ``iterations`` rounds of build -> find disagreement -> sample more; best on validation."""
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    span = np.asarray(domain.action_high, dtype=np.float64) - np.asarray(domain.action_low, dtype=np.float64)
    span = np.where(span > 0, span, 1.0)
    result: IterativeResult | None = None
    best_score = np.inf
    history: list[IterationRecord] = []
    bar = None
    if progress and iterations > 1:
        from tqdm.auto import tqdm

        bar = tqdm(total=iterations, desc="LMT iterations", file=sys.stderr, leave=False)
    try:
        for it in range(iterations):
            est = make_tree().fit(X, Y)
            score = validation_score(est, X_val, Y_val, span)
            rec = IterationRecord(it, len(X), score, est.structure()["leaves"])
            history.append(rec)
            if score < best_score:
                best_score = score
                result = IterativeResult(est, it)
            if it == iterations - 1:
                break
            # where do tree and black box disagree most? the worst states of a fresh pool
            pool = np.atleast_2d(domain.sample_states(pool_factor * n_new, rng))
            Yp = black_box(pool)
            err = np.abs(est.predict(pool) - Yp) / span
            worst = np.argsort(-err.max(axis=1), kind="stable")[:n_new]
            new_X, new_Y = [pool[worst]], [Yp[worst]]
            rec.added_disagreement = int(worst.size)
            if env is not None and rollouts > 0:
                seeds = [rollout_seed + it * rollouts + k for k in range(rollouts)]
                fail = _tree_failure_states(env, black_box, est, seeds, max_steps)
                if len(fail):
                    new_X.append(fail)
                    new_Y.append(black_box(fail))
                    rec.added_rollout = int(len(fail))
            X = np.concatenate([X, *new_X])
            Y = np.concatenate([Y, *new_Y])
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    assert result is not None
    result.history = history
    result.X, result.Y = X, Y
    return result
