import os
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).parent))

from toy import ToyCartEnv, toy_policy  # noqa: E402

from xaiframe import FitData  # noqa: E402


@pytest.fixture
def toy_env():
    return ToyCartEnv()


@pytest.fixture
def toy_bb():
    return toy_policy()


@pytest.fixture
def toy_data(toy_env):
    return FitData(domain=toy_env)
