"""``xaiframe new-plugin``: the scaffolded distribution installs, passes its own tests and runs in ``compare``."""
import json
import os
import subprocess
import sys
import tomllib

import pytest

from xaiframe.cli.common import EXIT_USAGE
from xaiframe.cli.main import main
from xaiframe.cli.scaffold import plugin_files


def _env(site=None):
    env = {k: v for k, v in os.environ.items() if k not in ("XAIFRAME_PLUGINS", "XAIFRAME_DISABLE_PLUGIN_AUTOLOAD",
                                                           "PYTHONPATH")}
    if site is not None:
        env["PYTHONPATH"] = str(site)
    return env


def _run(args, site, cwd, timeout=120):
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=_env(site), cwd=cwd,
                          timeout=timeout)


def _install(tmp_path, *plugin_dirs):
    site = tmp_path / "site"
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                           "--no-index", "--target", str(site), *map(str, plugin_dirs)],
                          capture_output=True, text=True, timeout=300, env=_env())
    assert proc.returncode == 0, proc.stderr
    return site


def _new_plugin(capsys, *args):
    code = main(["new-plugin", *args])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_generated_plugin_installs_passes_its_tests_and_runs_in_compare(tmp_path, capsys):
    code, out, err = _new_plugin(capsys, "acme_cart", "--out", str(tmp_path / "src"))
    assert code == 0, err
    folder = tmp_path / "src" / "acme_cart"
    assert f"to {folder}" in out
    pyproject = tomllib.loads((folder / "pyproject.toml").read_text())
    assert pyproject["project"]["name"] == "xaiframe-acme-cart"
    assert pyproject["project"]["entry-points"]["xaiframe"] == {"acme_cart": "xaiframe_acme_cart.plugin"}
    assert pyproject["build-system"]["build-backend"] == "setuptools.build_meta"
    site = _install(tmp_path, folder)

    tests = _run(["-m", "pytest", "-q", "-p", "no:cacheprovider", str(folder / "tests")], site, tmp_path)
    assert tests.returncode == 0, tests.stdout + tests.stderr
    assert " passed" in tests.stdout and "skipped" not in tests.stdout  # the "is installed" test ran too

    listing = _run(["-m", "xaiframe", "plugins", "--json", "--strict"], site, tmp_path)
    assert listing.returncode == 0, listing.stderr
    rows = {(r["type"], r["name"]): r for r in json.loads(listing.stdout)}
    for kind in ("explainer", "environment"):
        assert rows[(kind, "acme_cart")]["distribution"] == "xaiframe-acme-cart"
        assert rows[(kind, "acme_cart")]["plugin"] == "acme_cart"
    assert rows[("explainer", "acme_cart")]["class"] == "xaiframe_acme_cart.explainer.AcmeCartExplainer"
    assert rows[("explainer", "lime")]["distribution"] == "xaiframe"  # the built-ins still load beside it

    run = tmp_path / "run"
    compare = _run(["-m", "xaiframe", "compare", "--env", "acme_cart", "--explainers", "acme_cart", "--steps", "5",
                    "--metrics", "none", "--out", str(run), "--no-progress"], site, tmp_path)
    assert compare.returncode == 0, compare.stderr
    meta = json.loads((run / "run.json").read_text())
    assert meta["env"] == "acme_cart"
    lines = (run / "records" / "acme_cart.csv").read_text().splitlines()
    assert len(lines) == 1 + 5  # header + 5 explained steps


def test_explainer_only_and_environment_only_plugins_work_too(tmp_path, capsys):
    src = tmp_path / "src"
    assert _new_plugin(capsys, "acme_occ", "--explainer", "--out", str(src))[0] == 0
    assert _new_plugin(capsys, "acme_env", "--environment", "--out", str(src))[0] == 0
    assert not (src / "acme_occ" / "xaiframe_acme_occ" / "env.py").exists()
    assert "gymnasium" not in (src / "acme_occ" / "pyproject.toml").read_text()
    assert not (src / "acme_env" / "xaiframe_acme_env" / "explainer.py").exists()
    assert "register_explainers" not in (src / "acme_env" / "xaiframe_acme_env" / "plugin.py").read_text()
    site = _install(tmp_path, src / "acme_occ", src / "acme_env")
    for name in ("acme_occ", "acme_env"):
        tests = _run(["-m", "pytest", "-q", "-p", "no:cacheprovider", str(src / name / "tests")], site, tmp_path)
        assert tests.returncode == 0 and "skipped" not in tests.stdout, tests.stdout + tests.stderr
    # the explainer-only plugin on a shipped environment, the environment-only one with a shipped explainer
    compare = _run(["-m", "xaiframe", "compare", "--env", "acme_env", "--explainers", "acme_occ", "--steps", "3",
                    "--metrics", "none", "--out", str(tmp_path / "run"), "--no-progress"], site, tmp_path)
    assert compare.returncode == 0, compare.stderr


@pytest.mark.parametrize("name", ["My", "1abc", "a-b", "a" * 65, "_x", "x.y", "ümlaut"])
def test_bad_names_are_refused_and_nothing_is_written(tmp_path, capsys, name):
    code, out, err = _new_plugin(capsys, name, "--out", str(tmp_path))
    assert code == EXIT_USAGE and "[a-z][a-z0-9_]{0,63}" in err and len(err.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_a_non_empty_target_is_refused_an_empty_one_used(tmp_path, capsys):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "keep.txt").write_text("mine")
    code, _, err = _new_plugin(capsys, "mine", "--out", str(tmp_path))
    assert code == EXIT_USAGE and "not empty" in err
    assert [p.name for p in (tmp_path / "mine").iterdir()] == ["keep.txt"]
    (tmp_path / "empty").mkdir()
    assert _new_plugin(capsys, "empty", "--out", str(tmp_path))[0] == 0
    assert (tmp_path / "empty" / "pyproject.toml").is_file()


def test_names_of_installed_plugins_are_refused(tmp_path, capsys):
    for name in ("lime", "envs"):  # an explainer, an entry point
        code, _, err = _new_plugin(capsys, name, "--out", str(tmp_path))
        assert code == EXIT_USAGE and "already the name of an installed" in err
    assert list(tmp_path.iterdir()) == []


def test_templates_are_valid_python_for_every_choice():
    for explainer, environment in ((True, True), (True, False), (False, True), (False, False)):
        files = plugin_files("x1", explainer, environment)
        for rel, text in files.items():
            assert "$" not in text.replace("$$", ""), rel  # every placeholder filled in
            if rel.endswith(".py"):
                compile(text, rel, "exec")
        assert ("x1/explainer.py" in "".join(files)) == (explainer or not environment)
