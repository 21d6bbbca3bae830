"""Plugin discovery through the ``xaiframe`` entry-point group, for built-ins and an external plugin."""
import json
import os
import subprocess
import sys
import types
from pathlib import Path

import pytest
import toy

import xaiframe
from xaiframe import plugins

ROOT = Path(__file__).resolve().parents[1]
BUILTIN_EXPLAINERS = {"shap_kernel", "lime", "lmt", "cfe", "shap_amortized"}


def run_cli(*args, env=None, check=True):
    full_env = {**os.environ, **(env or {})}
    proc = subprocess.run([sys.executable, "-m", "xaiframe", *args], capture_output=True, text=True, env=full_env,
                          timeout=300)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


@pytest.fixture
def fresh_plugins(monkeypatch):
    plugins.reset_plugin_manager()
    yield monkeypatch
    plugins.reset_plugin_manager()


def test_builtins_come_from_entry_points():
    rows = json.loads(run_cli("plugins", "--json").stdout)
    explainers = {r["name"]: r for r in rows if r["type"] == "explainer"}
    assert BUILTIN_EXPLAINERS <= set(explainers)
    for name in BUILTIN_EXPLAINERS:
        assert explainers[name]["distribution"] == "xaiframe"
        assert explainers[name]["plugin"] == name  # the entry-point name
    assert explainers["cfe"]["kind"] == "counterfactual" and explainers["lime"]["kind"] == "attribution"
    envs = {r["name"] for r in rows if r["type"] == "environment"}
    assert "pendulum" in envs


def test_core_never_imports_a_plugin_by_name():
    for path in (ROOT / "xaiframe").rglob("*.py"):  # every package of the core
        text = path.read_text()
        for pkg in ("xaiframe_lmt", "xaiframe_cfe", "xaiframe_shap", "xaiframe_lime", "xaiframe_envs"):
            assert f"import {pkg}" not in text and f"from {pkg}" not in text, f"{path.name} imports {pkg}"


def test_disable_autoload(fresh_plugins):
    fresh_plugins.setenv("XAIFRAME_DISABLE_PLUGIN_AUTOLOAD", "1")
    assert plugins.explainers() == {} and plugins.environments() == {}
    plugins.register_plugin(toy, name="toy")  # hand registration still works
    assert set(plugins.explainers()) == {"toy_exact", "toy_flaky"}
    assert plugins.get_environment("toycart").name == "toycart"


def test_restrict_to_named_plugins(fresh_plugins):
    fresh_plugins.setenv("XAIFRAME_PLUGINS", "lime,envs")
    assert set(plugins.explainers()) == {"lime"}
    assert "pendulum" in plugins.environments()


def test_broken_plugin_is_reported_and_others_load(fresh_plugins):
    fresh_plugins.setenv("XAIFRAME_DISABLE_PLUGIN_AUTOLOAD", "1")
    broken = types.ModuleType("broken_plugin")

    @xaiframe.hookimpl
    def register_explainers(register):
        raise RuntimeError("boom")

    broken.register_explainers = register_explainers
    plugins.register_plugin(broken, name="broken")
    plugins.register_plugin(toy, name="toy")
    assert "toy_exact" in plugins.explainers()
    assert any("broken" in e and "boom" in e for e in plugins.plugin_errors())


def test_unknown_names_say_what_is_installed(fresh_plugins):
    fresh_plugins.setenv("XAIFRAME_DISABLE_PLUGIN_AUTOLOAD", "1")
    plugins.register_plugin(toy, name="toy")
    with pytest.raises(plugins.UnknownPluginError, match="unknown explainer 'nope'; installed: toy_exact, toy_flaky"):
        plugins.get_explainer("nope")


def test_external_example_plugin_installs_and_loads(tmp_path, toy_bb, toy_data):
    """pip-install examples/xaiframe-occlusion into a folder and load it through its entry point."""
    target = tmp_path / "site"
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                           "--target", str(target), str(ROOT / "examples" / "xaiframe-occlusion")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(run_cli("plugins", "--json", env={"PYTHONPATH": str(target)}).stdout)
    occ = [r for r in rows if r["name"] == "occlusion"]
    assert occ and occ[0]["distribution"] == "xaiframe-occlusion" and occ[0]["kind"] == "attribution"
    # and the example itself passes the compliance suite
    sys.path.insert(0, str(target))
    try:
        from xaiframe_occlusion.explainer import OcclusionExplainer

        from xaiframe.testing import check_explainer

        check_explainer(OcclusionExplainer(n_background=50), toy_bb, toy_data)
    finally:
        sys.path.remove(str(target))


def test_bad_names_are_reported_and_skipped(fresh_plugins):
    fresh_plugins.setenv("XAIFRAME_DISABLE_PLUGIN_AUTOLOAD", "1")
    evil = types.ModuleType("evil_plugin")

    class Escaping(toy.ExactLinearExplainer):
        name = "../../escaped"

    class Upper(toy.ExactLinearExplainer):
        name = "Upper"

    class OddKind(toy.ExactLinearExplainer):
        name = "odd_kind"
        tags = xaiframe.ExplainerTags(kind="saliency")

    @xaiframe.hookimpl
    def register_explainers(register):
        register(Escaping)
        register(Upper)
        register(OddKind)

    @xaiframe.hookimpl
    def register_environments(register):
        register(xaiframe.EnvSpec(name="../env", make_env=toy.ToyCartEnv))

    evil.register_explainers = register_explainers
    evil.register_environments = register_environments
    plugins.register_plugin(evil, name="evil")
    plugins.register_plugin(toy, name="toy")
    assert set(plugins.explainers()) == {"toy_exact", "toy_flaky"}
    assert set(plugins.environments()) == {"toycart"}
    errors = plugins.plugin_errors()
    for bad in ("../../escaped", "Upper", "../env"):
        assert any(repr(bad) in e and "invalid name" in e and "'evil'" in e for e in errors), (bad, errors)
    assert any("'odd_kind'" in e and "kind 'saliency'" in e for e in errors), errors


def test_listings_are_sorted_by_name(fresh_plugins):
    assert list(plugins.explainers()) == sorted(plugins.explainers())
    assert list(plugins.environments()) == sorted(plugins.environments())
    rows = [json.loads(run_cli("plugins", "--json").stdout) for _ in range(2)]
    assert rows[0] == rows[1]


def test_unknown_name_in_xaiframe_plugins_is_an_error(fresh_plugins):
    fresh_plugins.setenv("XAIFRAME_PLUGINS", "lime,limee")
    with pytest.raises(ValueError, match="XAIFRAME_PLUGINS names 'limee'.*installed: .*lime"):
        plugins.explainers()


def test_environment_without_a_control_period_is_refused_at_registration(fresh_plugins):
    fresh_plugins.setenv("XAIFRAME_DISABLE_PLUGIN_AUTOLOAD", "1")

    class NoPeriod(toy.ToyCartEnv):
        control_period_s = 0.0

    mod = types.ModuleType("no_period_plugin")

    @xaiframe.hookimpl
    def register_environments(register):
        register(xaiframe.EnvSpec(name="noperiod", make_env=NoPeriod))

    mod.register_environments = register_environments
    plugins.register_plugin(mod, name="no_period")
    assert "noperiod" not in plugins.environments()
    assert any("noperiod" in e and "control_period_s = 0.0" in e and "positive" in e for e in plugins.plugin_errors())


def test_unknown_environment_names_the_plugin_that_failed_to_load(fresh_plugins, tmp_path):
    """An entry point whose import fails is listed by plugin_failures and in the 'unknown environment' message."""
    dist = tmp_path / "broken_env-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-env\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[xaiframe]\nbrokenenv = broken_env_module_that_is_missing\n")
    fresh_plugins.syspath_prepend(str(tmp_path))
    failed = plugins.plugin_failures()
    assert [f["name"] for f in failed] == ["brokenenv"]
    assert failed[0]["module"] == "broken_env_module_that_is_missing" and "ModuleNotFoundError" in failed[0]["error"]
    with pytest.raises(plugins.UnknownPluginError, match="failed to load.*brokenenv"):
        plugins.get_environment("mydock")


def test_load_agent_is_the_public_way_to_a_shipped_agent():
    agent = plugins.load_agent("pendulum")
    assert agent.feature_names == ("x", "y", "theta_dot") and agent([[1.0, 0.0, 0.0]]).shape == (1, 1)


def _broken_entry_point(tmp_path):
    """A dist-info folder whose xaiframe entry point names a module that does not exist."""
    dist = tmp_path / "broken_env-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-env\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[xaiframe]\nbrokenenv = broken_env_module_that_is_missing\n")
    return {"PYTHONPATH": str(tmp_path)}


def test_plugins_json_lists_failed_plugins_and_strict_exits_3(tmp_path):
    env = _broken_entry_point(tmp_path)
    proc = run_cli("plugins", "--json", env=env)
    rows = json.loads(proc.stdout)
    failed = [r for r in rows if r["type"] == "failed"]
    assert failed == [{"name": "brokenenv", "type": "failed", "module": "broken_env_module_that_is_missing",
                       "distribution": "broken-env", "error": failed[0]["error"]}]
    assert failed[0]["error"].startswith("ModuleNotFoundError")
    assert BUILTIN_EXPLAINERS <= {r["name"] for r in rows if r["type"] == "explainer"}  # the others still load
    assert "warning: plugin 'brokenenv'" in proc.stderr
    table = run_cli("plugins", env=env)
    assert "brokenenv" not in table.stdout and "warning: plugin 'brokenenv'" in table.stderr
    for args in (("plugins", "--json"), ("envs",)):  # (with nothing broken, test_scaffold's --strict run is exit 0)
        strict = run_cli(*args, "--strict", env=env, check=False)
        assert strict.returncode == 3, (args, strict.stderr)
        assert "brokenenv" in strict.stderr and "--strict" in strict.stderr


def test_envs_warns_about_failed_plugins_as_plugins_does(tmp_path):
    proc = run_cli("envs", env=_broken_entry_point(tmp_path))
    assert "pendulum" in proc.stdout
    assert "warning: plugin 'brokenenv' (broken_env_module_that_is_missing) failed to load" in proc.stderr


@pytest.mark.parametrize("args", [("plugins",), ("envs", "--json"), ("compare", "--steps", "1")])
def test_unknown_name_in_xaiframe_plugins_is_exit_2_in_one_line(args):
    proc = run_cli(*args, env={"XAIFRAME_PLUGINS": "lime,limee"}, check=False)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()]
    assert proc.stderr.startswith("xaiframe: error: XAIFRAME_PLUGINS names 'limee'") and "installed: " in proc.stderr


def test_a_plugin_command_can_be_named_by_its_import_path(fresh_plugins, capsys):
    """``register(name, help, configure, "module:function")``: the command's module is imported when it runs."""
    import sys
    import types

    from xaiframe.cli.main import main

    command = types.ModuleType("xaiframe_test_command")
    command.run = lambda args: print(f"ran with {args.times}") or 0
    sys.modules["xaiframe_test_command"] = command
    plugin = types.ModuleType("cmdplugin")

    @xaiframe.hookimpl
    def register_commands(register):
        register("say-hi", "say hi", lambda p: p.add_argument("--times", type=int, default=1),
                 "xaiframe_test_command:run")

    plugin.register_commands = register_commands
    plugins.register_plugin(plugin, name="cmdplugin")
    try:
        assert main(["say-hi", "--times", "3"]) == 0
        assert "ran with 3" in capsys.readouterr().out
    finally:
        del sys.modules["xaiframe_test_command"]
