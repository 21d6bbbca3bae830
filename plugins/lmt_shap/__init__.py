"""``lmt_shap``: exact interventional SHAP values (and interaction values) of the linear model tree.

Owns the explainer ``lmt_shap`` (:class:`LMTShapExplainer`), the per-leaf background statistics
(:class:`TreeShapModel`) and the compiled explanation passes (``walk.py``: the default; ``kernels.py``: the scan,
with interactions and as the walk's reference; ``games.py``: the games both share). May import ``xaiframe`` (public
names) and the public API of ``xaiframe_lmt`` (the tree, ``LMTExplainer``) and ``xaiframe_shap`` (the k-means
background and its parameter checks); nothing imports it but its entry point.
"""
from .explainer import LMTShapExplainer
from .model import COUNT_NAMES, MAX_ENUMERATED, TreeShapModel

__all__ = ["COUNT_NAMES", "MAX_ENUMERATED", "LMTShapExplainer", "TreeShapModel"]
