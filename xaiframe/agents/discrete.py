"""Discrete-action agents as continuous outputs: what is explained, how it is named, its range, the chosen action.

A gymnasium ``Discrete(n)`` agent picks one of ``n`` actions; explainers need continuous outputs, so the
black box of such an agent returns ``n`` numbers per state and the action is their argmax:

* ``q`` (DQN): each action's Q-value, outputs ``q.<action>``;
* ``probs`` (PPO/A2C ``Categorical``, the default): each action's probability, outputs ``p.<action>``;
* ``logits`` (PPO/A2C, ``--discrete-output logits``): each action's log-probability, outputs
  ``logit.<action>``: torch's ``Categorical.logits``, the action network's outputs minus their log-sum-exp
  (raw action-network outputs are only defined up to a shift common to all actions; these are not).

The action range the trust threshold is a fraction of (:mod:`xaiframe.run.trust`) is ``[0, 1]`` for
probabilities; for logits and Q-values it is the range the outputs take over the agent's own seeded
rollouts (:func:`observed_range`), one range shared by all the outputs so that mapping them to policy units
keeps their order (the environment steps with the argmax of those units, never clipped).
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = [
    "DISCRETE_OUTPUTS",
    "OUTPUT_KINDS",
    "OUTPUT_PREFIX",
    "chosen",
    "observed_range",
    "output_meaning",
    "output_names",
]

#: what ``--discrete-output`` may choose for a policy-gradient (Categorical) agent
DISCRETE_OUTPUTS = ("probs", "logits")
#: every kind of discrete output a black box may give
OUTPUT_KINDS = ("probs", "logits", "q")
#: the output names' prefix per kind: ``p.<action>``, ``logit.<action>``, ``q.<action>``
OUTPUT_PREFIX = {"probs": "p", "logits": "logit", "q": "q"}
_MEANING = {"probs": "action probabilities (softmax of the action network)",
            "logits": "action log-probabilities (log-softmax of the action network)",
            "q": "Q-values"}


def output_meaning(kind: str) -> str:
    """A few words on what the outputs of ``kind`` are, for descriptions and messages."""
    return _MEANING[kind]


def output_names(kind: str, labels: Sequence[str]) -> tuple[str, ...]:
    """``("p.left", "p.right")`` for ``kind="probs"`` and the actions' labels."""
    if kind not in OUTPUT_PREFIX:
        raise ValueError(f"discrete output must be one of {', '.join(OUTPUT_KINDS)}, got {kind!r}")
    return tuple(f"{OUTPUT_PREFIX[kind]}.{label}" for label in labels)


def chosen(outputs: Any) -> np.ndarray:
    """The chosen action's index per row: the argmax (the first of equal values, as torch's and SB3's)."""
    a = np.asarray(outputs, dtype=np.float64)
    return np.argmax(a.reshape(-1, a.shape[-1]), axis=1)


def observed_range(values: Any) -> tuple[float, float]:
    """``(low, high)`` of every output over every state: one range for all the outputs.

    A range narrower than 1e-6 (an agent whose outputs never change) is widened to ±1e-3 around its middle,
    as the state ranges are (:mod:`xaiframe.agents.gym_adapter`).
    """
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0 or not np.isfinite(v).all():
        raise ValueError("the agent's outputs over its rollouts are empty or not finite: no range to take")
    lo, hi = float(v.min()), float(v.max())
    if hi - lo < 1e-6:
        mid = 0.5 * (lo + hi)
        lo, hi = mid - 1e-3, mid + 1e-3
    return lo, hi
