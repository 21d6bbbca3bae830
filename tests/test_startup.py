"""The listing commands start at once: `--help`, `plugins` and `envs` import none of the heavy libraries."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

HEAVY = ("torch", "numba", "pandas", "matplotlib", "scipy", "sklearn", "shap", "lime", "pyarrow", "ray", "starlette",
         "uvicorn", "stable_baselines3", "PIL", "tqdm")

_PROBE = """
import json, sys
from xaiframe.cli.main import main
try:
    rc = main({argv!r})
except SystemExit as exc:  # --help
    rc = exc.code
print(json.dumps({{"rc": rc, "modules": sorted(m for m in sys.modules if m.split(".")[0] in {heavy!r})}}),
      file=sys.stderr)
"""


@pytest.mark.parametrize("argv", [["--help"], ["plugins"], ["plugins", "--json"], ["envs"], ["envs", "--json"],
                                  ["compare", "--help"], ["live", "--help"]])
def test_listing_commands_import_no_heavy_library(argv):
    code = _PROBE.format(argv=argv, heavy=HEAVY)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    probe = json.loads(out.stderr.strip().splitlines()[-1])
    assert probe["rc"] == 0, out.stderr
    assert probe["modules"] == [], f"xaiframe {' '.join(argv)} imported {sorted({m.split('.')[0] for m in probe['modules']})}"
