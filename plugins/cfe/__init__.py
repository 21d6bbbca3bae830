"""xaiframe_cfe: counterfactual explanations through a linear model tree (thesis Paper E).

Public API: :class:`CounterfactualExplainer` (registered as ``cfe``),
:func:`describe` / :func:`format_explanation` (words and CLI text), the
pendulum's :data:`PENDULUM_CIRCLE` constraint and :class:`PendulumAngleMap`
feature map (also by name: ``"pendulum_circle"``, ``"pendulum_angle"``), and
the building blocks :class:`LeafOrder` (Algorithm 2), :class:`LeafIndex`
(Algorithm 1 over a ``TreeArrays``; its boxes in :mod:`.boxes`) and
:func:`correct` (the search's second stage: failed leaves solved again with
a local linear model of the black box).
"""
from .constraints import CONSTRAINTS, PENDULUM_CIRCLE, CircleConstraint, FunctionConstraint
from .correction import correct
from .describe import describe, format_explanation
from .explainer import CounterfactualExplainer
from .feature_maps import FEATURE_MAPS, PendulumAngleMap
from .ordering import LeafOrder
from .search import LeafIndex
from .solver import Objective

__all__ = ["CounterfactualExplainer", "describe", "format_explanation", "CONSTRAINTS", "PENDULUM_CIRCLE",
           "CircleConstraint", "FunctionConstraint", "FEATURE_MAPS", "PendulumAngleMap", "LeafOrder",
           "LeafIndex", "Objective", "correct"]
