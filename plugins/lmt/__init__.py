"""Linear model tree (H-LMT) surrogate and explainer for xaiframe (plugin ``lmt``); see README.md here."""
from .structure import PathStep, TreeArrays
from .tree import LinearModelTree, structure_stats
from .serialize import load_tree, save_tree
from .rules import export_text
from .explainer import LMTExplainer, shipped_tree

__all__ = ["PathStep", "TreeArrays", "LinearModelTree", "structure_stats", "load_tree", "save_tree", "export_text",
           "LMTExplainer", "shipped_tree"]
