"""xaiframe: explain reinforcement-learning policies of robots step by step, in real time."""
from xaiframe import compat
from xaiframe.agents.own_agent import from_gym
from xaiframe.core.blackbox import BlackBox, validate_states
from xaiframe.core.environment import BoxDomain, EnvSpec, StateDomain, XaiEnv
from xaiframe.core.explainer import Explainer, ExplainerTags, FitData, NotFittedError
from xaiframe.core.explanation import AttributionExplanation, Counterfactual, CounterfactualExplanation, Explanation
from xaiframe.core.surrogate import Surrogate
from xaiframe.hookspecs import hookimpl

compat.install()  # the modules that moved in 0.2 keep their old import paths

__version__ = "0.1.0"

__all__ = [
    "BlackBox",
    "validate_states",
    "BoxDomain",
    "EnvSpec",
    "StateDomain",
    "XaiEnv",
    "Explainer",
    "ExplainerTags",
    "FitData",
    "NotFittedError",
    "AttributionExplanation",
    "Counterfactual",
    "CounterfactualExplanation",
    "Explanation",
    "hookimpl",
    "Surrogate",
    "from_gym",
]
