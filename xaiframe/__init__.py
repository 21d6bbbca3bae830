"""xaiframe: explain reinforcement-learning policies of robots step by step, in real time."""
from .blackbox import BlackBox, validate_states
from .environment import BoxDomain, EnvSpec, StateDomain, XaiEnv
from .explainer import Explainer, ExplainerTags, FitData, NotFittedError
from .explanation import AttributionExplanation, Counterfactual, CounterfactualExplanation, Explanation
from .hookspecs import hookimpl
from .surrogate import Surrogate
from .own_agent import from_gym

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
