"""Every Python snippet in the README runs as written (file snippets are the example plugin's real files)."""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "xaiframe-occlusion"
SNIPPETS = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
FILE_HEADER = re.compile(r"^# ([\w./-]+\.py)\n")


def _label(code: str) -> str:
    first = next((ln for ln in code.splitlines() if ln.strip() and not ln.startswith("#")), "")
    return first[:40]


def test_the_readme_has_snippets():
    assert len(SNIPPETS) >= 5


@pytest.mark.parametrize("code", [c for c in SNIPPETS if FILE_HEADER.match(c)], ids=_label)
def test_file_snippets_are_the_example_plugins_files(code):
    path = FILE_HEADER.match(code).group(1)
    real = (EXAMPLE / path).read_text()
    body = code[FILE_HEADER.match(code).end():]
    for line in body.strip().splitlines():  # every line shown is in the real file (which may have docstrings)
        assert line in real, f"README's {path} line {line!r} is not in {EXAMPLE / path}"


@pytest.mark.slow
@pytest.mark.parametrize("code", [c for c in SNIPPETS if not FILE_HEADER.match(c)], ids=_label)
def test_snippet_runs(code, tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(EXAMPLE), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600,
                          env=env)
    assert proc.returncode == 0, f"snippet failed:\n{code}\n--- stderr:\n{proc.stderr[-3000:]}"
