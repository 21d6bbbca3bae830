"""Upper bounds on the counts and numbers a user can ask for (CLI and library check the same ones).

A count beyond these is a typo or a probe, not a plan: ``--episodes 10^30``
would otherwise start and run without end. Every bound is printed in the
``--help`` of the option it limits; raise one here if a real job needs more.
"""
from __future__ import annotations

from typing import Any

from xaiframe.core.validation import is_int, short_repr

__all__ = ["MAX_SEED", "MAX_EPISODES", "MAX_STEPS", "MAX_FIT_EPISODES", "MAX_THREADS", "MAX_ITERATIONS",
           "MAX_TIMESTEPS", "MAX_TREES", "MAX_LEAVES", "MAX_SAMPLES", "MAX_JOBS", "MAX_DPI", "MAX_FPS", "MAX_FRAMES",
           "check_count"]

#: seeds are non-negative and leave room for the runner's offsets (fit episodes use seed + 100000 + j)
MAX_SEED = 2**31 - 1 - 1_000_000
MAX_EPISODES = 100_000
MAX_STEPS = 1_000_000
MAX_FIT_EPISODES = 10_000
MAX_THREADS = 256
#: environment steps for train-agent (the docking agent took 12 M steps, 51 min)
MAX_TIMESTEPS = 100_000_000
MAX_ITERATIONS = 100
MAX_TREES = 1_000
MAX_LEAVES = 100_000
MAX_SAMPLES = 50_000_000
MAX_JOBS = 256
MAX_DPI = 1_000.0
MAX_FPS = 100.0
MAX_FRAMES = 10_000


def check_count(value: Any, name: str, low: int, high: int) -> int:
    """``value`` as an int in ``[low, high]``, else ``ValueError`` naming ``name`` and the range."""
    if not is_int(value) or not low <= value <= high:
        raise ValueError(f"{name} must be an integer from {low:,} to {high:,}, got {short_repr(value)}")
    return int(value)


# live mode (xaiframe.live.loop; here so that `xaiframe live --help` does not import the live engine)
#: fastest simulated time per wall time ``speed`` accepts
MAX_SPEED = 1000.0
#: longest ``duration_s`` (a day)
MAX_DURATION_S = 86_400.0
#: longest ``baseline_seconds`` (an hour)
MAX_BASELINE_S = 3_600.0
#: the attached phase's length when neither ``episodes`` nor ``duration_s`` is given
DEFAULT_DURATION_S = 10.0
#: explain-dataset's rows per shard: big enough that Ray's per-task cost vanishes, small enough that a lost
#: shard costs little
DEFAULT_CHUNK = 1000
#: most rows per shard
MAX_CHUNK = 1_000_000
