"""The documentation: README.md and docs/ say what the code does.

- every ```python block of README.md and docs/**/*.md runs as written (in a subprocess, in a fresh folder);
  a block that starts with ``# path/file.py`` (or ``# pyproject.toml`` in a ```toml block) shows lines of the
  example plugin's real files instead, and every line it shows must be in that file;
- the site builds with ``mkdocs build --strict`` (a broken link, anchor or API reference fails it);
- the CLI reference page is generated from ``xaiframe.cli.build_parser()``: every (sub)command and option of the
  parser is on the built page, and none of them is written into docs/cli.md by hand;
- the README's test command is the one CI runs (the last line of .ci/run).
"""
from __future__ import annotations

import argparse
import html
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
EXAMPLE = ROOT / "examples" / "xaiframe-occlusion"
PAGES = [ROOT / "README.md", *sorted(p for p in DOCS.rglob("*.md") if "hooks" not in p.parts)]
FENCE = re.compile(r"^```(\w+)[^\n]*\n(.*?)^```[ \t]*$", re.S | re.M)
FILE_HEADER = re.compile(r"^# ([\w./-]+\.(?:py|toml))\n")


def _blocks(lang: str) -> list[tuple[str, str]]:
    """(``page:line``, code) of every fenced block in language ``lang``, in page order."""
    out = []
    for page in PAGES:
        text = page.read_text(encoding="utf-8")
        for m in FENCE.finditer(text):
            if m.group(1) == lang:
                line = text.count("\n", 0, m.start()) + 1
                out.append((f"{page.relative_to(ROOT)}:{line}", m.group(2)))
    return out


PYTHON = _blocks("python")
FILE_SNIPPETS = [(where, code) for where, code in PYTHON + _blocks("toml") if FILE_HEADER.match(code)]
RUNNABLE = [(where, code) for where, code in PYTHON if not FILE_HEADER.match(code)]


def _ids(items: list[tuple[str, str]]) -> list[str]:
    return [where for where, _ in items]


def test_the_docs_have_snippets():
    assert len(RUNNABLE) >= 8 and len(FILE_SNIPPETS) >= 3
    pages = {where.split(":")[0] for where, _ in RUNNABLE}
    for page in ("getting-started.md", "explainers.md", "own-agent.md", "live.md", "plugins.md"):
        assert f"docs/{page}" in pages, f"docs/{page} lost its runnable snippets"


@pytest.mark.parametrize("where, code", FILE_SNIPPETS, ids=_ids(FILE_SNIPPETS))
def test_file_snippets_are_the_example_plugins_files(where, code):
    header = FILE_HEADER.match(code)
    path = EXAMPLE / header.group(1)
    real = path.read_text(encoding="utf-8")
    for line in code[header.end():].strip().splitlines():  # every line shown is in the real file (which has more)
        assert line in real, f"{where}: {header.group(1)} line {line!r} is not in {path}"


@pytest.mark.slow
@pytest.mark.parametrize("where, code", RUNNABLE, ids=_ids(RUNNABLE))
def test_snippet_runs(where, code, tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(EXAMPLE), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600,
                          env=env)
    assert proc.returncode == 0, f"{where}: snippet failed:\n{code}\n--- stderr:\n{proc.stderr[-3000:]}"


def test_the_readme_test_command_is_what_ci_runs():
    ci_last = (ROOT / ".ci" / "run").read_text(encoding="utf-8").rstrip("\n").splitlines()[-1]
    readme = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert ci_last in readme, "the last line of .ci/run is not, character for character, a line of README.md"
    assert ci_last in (DOCS / "getting-started.md").read_text(encoding="utf-8").splitlines()


# ----------------------------------------------------------------------------------------------- the site
@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1", "PYTHONWARNINGS": "ignore::DeprecationWarning"}
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out),
                           "-f", str(ROOT / "mkdocs.yml")], cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env=env)
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
    return out


def _text(page: Path) -> str:
    """The visible text of a built page (tags dropped, entities decoded)."""
    return html.unescape(re.sub(r"<[^>]+>", "", page.read_text(encoding="utf-8")))


def _commands(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):
                out += [sub, *_commands(sub)]
    return out


@pytest.mark.slow
def test_the_site_builds_strict(site):
    for page in ("index.html", "getting-started/index.html", "api/index.html", "cli/index.html",
                 "benchmarks/index.html", "developer_view_pendulum.png"):
        assert (site / page).is_file(), page
    assert not (site / "hooks").exists(), "the build hook was copied into the site"
    api = _text(site / "api" / "index.html")
    for name in ("BlackBox", "XaiEnv", "check_explainer", "LiveSession", "get_environment", "run_explained"):
        assert name in api, f"the API reference lost {name}"


@pytest.mark.slow
def test_the_site_loads_nothing_from_elsewhere(site):
    for page in site.rglob("*.html"):
        text = page.read_text(encoding="utf-8")
        external = re.findall(r"""<(?:link|script|img)\b[^>]*\b(?:href|src)=["']?(?:https?:)?//[^"'\s>]+""", text)
        assert not external, f"{page.relative_to(site)} loads {external[:3]}"


@pytest.mark.slow
def test_the_cli_reference_is_generated_from_the_parser(site):
    from xaiframe.cli import build_parser

    page = (site / "cli" / "index.html").read_text(encoding="utf-8")
    text = _text(site / "cli" / "index.html")
    source = (DOCS / "cli.md").read_text(encoding="utf-8")
    commands = _commands(build_parser())
    names = {sub.prog.split(" ", 1)[1] for sub in commands}
    assert {"compare", "live", "explain-dataset", "explain", "report", "view", "plugins"} <= names
    for sub in commands:
        assert f'id="{sub.prog.replace(" ", "-")}"' in page, f"no section for {sub.prog}"
        assert f"usage: {sub.prog}" in text, f"no --help of {sub.prog}"
        for action in sub._actions:
            for option in action.option_strings:
                assert option in text, f"{sub.prog} {option} is not on the CLI reference page"
    assert "--baseline-seconds" in text and "--baseline-seconds" not in source  # generated, not written by hand
