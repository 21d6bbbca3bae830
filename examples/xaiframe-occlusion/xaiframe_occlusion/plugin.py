"""The entry-point module: tells xaiframe what this distribution provides."""
import xaiframe

from .explainer import OcclusionExplainer


@xaiframe.hookimpl
def register_explainers(register):
    register(OcclusionExplainer)
