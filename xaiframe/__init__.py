"""xaiframe: explain reinforcement-learning policies of robots step by step, in real time.

The names here are the framework's protocols and building blocks (:mod:`xaiframe.core`) and
:func:`from_gym`. The packages, each layer importing only those below it (``lint-imports``
checks the contracts in ``pyproject.toml``):

* :mod:`xaiframe.cli` - the ``xaiframe`` command, one module per command family;
* the modes: :mod:`xaiframe.server` (the live page), :mod:`xaiframe.live` (explainers beside a
  running loop), :mod:`xaiframe.viz` (figures and the report), :mod:`xaiframe.dataset` (a file of
  states in shards), :mod:`xaiframe.distributed` (Ray), and :mod:`xaiframe.testing` (the plugin
  author's compliance suite);
* :mod:`xaiframe.run` - the run library every mode shares (``RunConfig``, ``run_explained``,
  ``compare``, the run folder) - and :mod:`xaiframe.agents` (your own agent, SB3 zips);
* the plugin host (:mod:`xaiframe.plugins`, :mod:`xaiframe.hookspecs`) and :mod:`xaiframe.core`.

Explainers and environments are plugins (``xaiframe`` entry points); the core never imports one.
"""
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
