"""The architecture holds: layers, no circles, no plugin in the core, no private names across modules (lint-imports),
lazy imports few and each with its reason, and no source file over 700 lines."""
from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import tomllib

ROOT = Path(__file__).resolve().parents[1]
LINT = shutil.which("lint-imports", path=os.path.dirname(sys.executable)) or shutil.which("lint-imports")
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
#: import name -> source folder of each package of the product (pyproject's package-dir)
PACKAGE_DIRS = {name: ROOT / folder for name, folder in PYPROJECT["tool"]["setuptools"]["package-dir"].items()}
ROOT_PACKAGES = PYPROJECT["tool"]["importlinter"]["root_packages"]
#: function-local imports of the product's own modules (issue 22: at most a third of the 221 counted before)
MAX_LOCAL_IMPORTS = 73
MAX_LINES = 700

needs_lint = pytest.mark.skipif(LINT is None, reason="import-linter is not installed (pip install '.[test]')")


def _lint(cwd: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([LINT, "--no-cache"], cwd=cwd, capture_output=True, text=True, timeout=300, env=env)


@needs_lint
def test_lint_imports_keeps_every_contract():
    proc = _lint(ROOT)
    assert proc.returncode == 0, proc.stdout[-6000:] + proc.stderr[-2000:]
    assert set(PYPROJECT["tool"]["importlinter"]) >= {"root_packages", "contract_types", "contracts"}
    kinds = {c["type"] for c in PYPROJECT["tool"]["importlinter"]["contracts"]}
    assert kinds == {"layers", "forbidden", "acyclic_siblings", "no_private_names"}


@pytest.fixture(scope="module")
def copy_of_the_product(tmp_path_factory) -> Path:
    """The product's packages under their import names, with pyproject.toml and the contract type, in a tmp dir."""
    root = tmp_path_factory.mktemp("product")
    for name, folder in PACKAGE_DIRS.items():
        if "." not in name:
            shutil.copytree(folder, root / name, ignore=shutil.ignore_patterns("__pycache__", "*.npz", "*.json",
                                                                                 "static"))
    shutil.copy(ROOT / "pyproject.toml", root)
    (root / "tests").mkdir()
    shutil.copy(ROOT / "tests" / "architecture_contracts.py", root / "tests")
    return root


def _lint_with(root: Path, path: str, line: str) -> subprocess.CompletedProcess:
    """lint-imports on the copy with ``line`` appended to ``path`` (restored afterwards)."""
    target = root / path
    before = target.read_text()
    target.write_text(before + "\n" + line + "\n")
    try:
        return _lint(root, {**os.environ, "PYTHONPATH": str(root)})
    finally:
        target.write_text(before)


@needs_lint
@pytest.mark.slow
@pytest.mark.parametrize("path, line, broken, says", [
    ("xaiframe/live/worker.py", "from xaiframe.run.episode import _not_public", "No module imports a private name",
     "xaiframe.live.worker:"),
    ("xaiframe_lmt/rules.py", "from xaiframe_lmt.tree import _private_helper", "No module imports a private name",
     "_private_helper"),
    ("xaiframe/core/names.py", "from xaiframe.cli.common import parse_sets", "xaiframe's layers",
     "xaiframe.core.names -> xaiframe.cli.common"),
    ("xaiframe/run/records.py", "from xaiframe.live.loop import run_live", "xaiframe's layers",
     "xaiframe.run.records -> xaiframe.live.loop"),
    ("xaiframe/viz/style.py", "from xaiframe.cli import main", "xaiframe's layers", "xaiframe.viz.style"),
    ("xaiframe/core/limits.py", "import xaiframe_lmt.tree", "The core never imports a plugin", "xaiframe_lmt"),
    ("xaiframe/run/trust.py", "def _f():\n    from xaiframe.run.runner import compare", "No import circle",
     ".trust"),
])
def test_a_deliberate_violation_breaks_its_contract(copy_of_the_product, path, line, broken, says):
    clean = _lint(copy_of_the_product, {**os.environ, "PYTHONPATH": str(copy_of_the_product)})
    assert clean.returncode == 0, clean.stdout[-3000:]  # the copy itself is clean
    proc = _lint_with(copy_of_the_product, path, line)
    assert proc.returncode != 0
    out = " ".join(proc.stdout.split())
    assert f"{' '.join(broken.split())}" in out and "BROKEN" in out
    assert says in out, out[-3000:]


def _product_files() -> list[tuple[str, Path]]:
    out = []
    for name, folder in PACKAGE_DIRS.items():
        if "." in name:
            continue
        for path in sorted(folder.rglob("*.py")):
            out.append((name, path))
    return out


def _local_imports() -> list[tuple[Path, int, str]]:
    """``(file, line, text)`` of every function-local import of the product's own modules."""
    found = []
    for _, path in _product_files():
        text = path.read_text()
        lines = text.splitlines()
        tree = ast.parse(text)
        for fn in ast.walk(tree):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(fn):
                if isinstance(node, ast.ImportFrom):
                    mods = [node.module or ""] if node.level == 0 else ["."]
                elif isinstance(node, ast.Import):
                    mods = [a.name for a in node.names]
                else:
                    continue
                if any(m == "." or m.split(".")[0] in ROOT_PACKAGES for m in mods):
                    found.append((path, node.lineno, lines[node.lineno - 1]))
    return sorted(set(found))


def test_function_local_imports_are_few_and_each_says_why():
    found = _local_imports()
    assert len(found) <= MAX_LOCAL_IMPORTS, f"{len(found)} function-local imports of the product's modules"
    silent = [f"{p.relative_to(ROOT)}:{n}: {t.strip()}" for p, n, t in found if "#" not in t]
    assert not silent, "function-local imports without a comment saying why:\n" + "\n".join(silent)


def test_no_source_file_is_over_700_lines():
    files = [p for _, p in _product_files()] + sorted((ROOT / "tests").glob("*.py")) + \
        sorted((ROOT / "benchmarks").glob("*.py"))
    long = {str(p.relative_to(ROOT)): n for p in files if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, long


def test_every_package_says_what_it_owns():
    for name, folder in PACKAGE_DIRS.items():
        for init in sorted(folder.rglob("__init__.py")):
            doc = ast.get_docstring(ast.parse(init.read_text()))
            if init.parent.name in {"core", "run", "agents", "cli", "live", "server", "viz", "dataset",
                                    "distributed", "export"}:
                assert doc and "May import" in doc, f"{init.relative_to(ROOT)}: no docstring saying what it owns " \
                                                    f"and what it may import"
