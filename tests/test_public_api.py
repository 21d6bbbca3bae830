"""The public API stays where users and plugin authors import it; the modules that moved keep their old paths."""
from __future__ import annotations

import importlib
import subprocess
import sys
import warnings

import pytest

import xaiframe
from xaiframe.compat import MOVED

#: documented place -> names documented there (docs/api.md and the guides)
DOCUMENTED = {
    "xaiframe": ["BlackBox", "validate_states", "BoxDomain", "EnvSpec", "StateDomain", "XaiEnv", "Explainer",
                 "ExplainerTags", "FitData", "NotFittedError", "AttributionExplanation", "Counterfactual",
                 "CounterfactualExplanation", "Explanation", "hookimpl", "Surrogate", "from_gym", "__version__"],
    "xaiframe.testing": ["check_explainer", "check_environment", "toy_black_box", "toy_domain"],
    "xaiframe.live": ["LiveSession", "LiveResult", "auto_budget"],
    "xaiframe.plugins": ["get_environment", "get_explainer", "load_agent", "explainers", "environments",
                         "environment_with_agent", "UnknownPluginError"],
    "xaiframe.hookspecs": ["hookimpl", "register_explainers", "register_environments", "register_commands"],
    "xaiframe.cli": ["main", "build_parser", "check_not_in_package", "positive_int", "EXIT_OK", "EXIT_USAGE",
                     "EXIT_PLUGIN_FAILED", "EXIT_INTERNAL"],
    "xaiframe.run": ["RunConfig", "run_explained", "compare", "summarize_run"],
    "xaiframe.run.config": ["RunConfig"],
    "xaiframe.run.runner": ["run_explained", "compare", "summarize_run", "default_out_dir", "RunStorageError",
                            "RunFolderNotEmptyError", "RunFolderBusyError", "AgentStepError"],
    "xaiframe.run.summarize": ["summarize_run"],
    "xaiframe.run.faithfulness": ["FaithfulnessConfig", "evaluate_state"],
    "xaiframe.run.records": ["read_run", "load_run_json", "RunFolderError", "RecordWriter", "TrajectoryWriter"],
    "xaiframe.core.artifacts": ["ArtifactError"],
    "xaiframe.core.explainer": ["check_int_param", "check_bool_param", "check_choice_param", "check_number_param"],
    "xaiframe.core.errors": ["UsageError"],
    "xaiframe.core.argtypes": ["count", "text", "seed", "bounded_float", "readable_file", "writable_file"],
    "xaiframe.core.jit": ["njit", "warm_kernels"],
    "xaiframe.core.rollout": ["rollout_states", "run_episode"],
    "xaiframe.agents.gym_adapter": ["GymAdapter"],
    "xaiframe.agents.own_agent": ["from_gym"],
    "xaiframe.dataset": ["explain_dataset", "read_results"],
    "xaiframe.distributed": ["open_backend", "Backend", "LocalBackend", "TaskOutcome", "add_backend_options"],
}


@pytest.mark.parametrize("place", sorted(DOCUMENTED))
def test_every_documented_name_imports_from_its_documented_place(place):
    module = importlib.import_module(place)
    missing = [n for n in DOCUMENTED[place] if not hasattr(module, n)]
    assert not missing, f"{place} lacks {missing}"


def test_the_top_level_names_are_the_core_objects():
    from xaiframe.core.blackbox import BlackBox
    from xaiframe.core.explainer import Explainer

    assert xaiframe.BlackBox is BlackBox and xaiframe.Explainer is Explainer
    assert sorted(xaiframe.__all__) == sorted(n for n in DOCUMENTED["xaiframe"] if n != "__version__")


@pytest.mark.parametrize("old, new", sorted(MOVED.items()))
def test_a_moved_module_keeps_its_old_import_path(old, new):
    code = (f"import warnings, importlib\nwarnings.simplefilter('always')\n"
            f"with warnings.catch_warnings(record=True) as w:\n"
            f"    warnings.simplefilter('always')\n    old = importlib.import_module({old!r})\n"
            f"new = importlib.import_module({new!r})\n"
            f"assert old is new, (old, new)\n"
            f"assert old.__spec__.name == {new!r}, old.__spec__.name\n"
            f"assert any(issubclass(x.category, DeprecationWarning) and {new!r} in str(x.message) for x in w), w\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_old_from_imports_still_give_the_same_objects():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from xaiframe.artifacts import ArtifactError as OldError
        from xaiframe.faithfulness import FaithfulnessConfig as OldConfig
        from xaiframe.runner import compare as old_compare
        from xaiframe.runner import run_explained as old_run
    from xaiframe.core.artifacts import ArtifactError
    from xaiframe.run.faithfulness import FaithfulnessConfig
    from xaiframe.run.runner import compare, run_explained

    assert (old_compare, old_run, OldConfig, OldError) == (compare, run_explained, FaithfulnessConfig, ArtifactError)


def test_the_product_itself_imports_no_old_path():
    """Importing every module of the product warns of no moved module: nothing inside uses an old path."""
    code = ("import warnings, pkgutil, importlib\nwarnings.simplefilter('error', DeprecationWarning)\n"
            "import xaiframe, xaiframe_lmt, xaiframe_cfe, xaiframe_shap, xaiframe_lime, xaiframe_envs, "
            "xaiframe_shap_amortized\n"
            "for pkg in (xaiframe, xaiframe_lmt, xaiframe_cfe, xaiframe_shap, xaiframe_lime, xaiframe_envs, "
            "xaiframe_shap_amortized):\n"
            "    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
            "        if m.name.endswith('ray_backend') or m.name == 'xaiframe.__main__':\n            continue\n"
            "        with warnings.catch_warnings(record=True) as w:\n"
            "            warnings.simplefilter('always', DeprecationWarning)\n"
            "            importlib.import_module(m.name)\n"
            "        moved = [str(x.message) for x in w if 'moved to' in str(x.message)]\n"
            "        assert not moved, (m.name, moved)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
