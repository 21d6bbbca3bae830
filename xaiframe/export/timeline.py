"""The timestamp rule of an export: which time each record and each step of a run folder is stamped with.

An MCAP message has a ``log_time`` (what Foxglove's timeline shows and sorts by) and a ``publish_time``,
both in integer nanoseconds. Every message here has **the state's own time** as its log time. That is
the time of the state the record explains, not the time the explanation was made. So a message lines up
with the robot's own messages about that state when both files are open side by side. The publish time
of an explanation is ``wall_end_ns``, the wall clock when it ended. The publish time of a state or action
(trajectory.csv) is its log time.

What "the state's own time" is depends on the run. The time bases (``time_base``) are:

``"state"`` (live runs; the default for them)
    The recorded state time ``state_time_ns``. In a live run that is the wall clock when the loop
    produced the state, on the same clock a bag recorded on that machine uses. A trajectory row has no
    time column of its own: it gets the time of the records of the same step (all methods' records of a
    step share it, since they explain the same state). Between explained steps the time is interpolated
    linearly by step, and before the first or after the last explained step it is extrapolated at
    ``run.json``'s ``live.period_s`` (else ``control_period_s``). When a future run takes its states
    from a bag and writes the bag's time into ``state_time_ns``, this base stamps every message with
    the bag's time.
``"run"`` (offline runs; the default for them)
    The simulated time on a wall-clock origin: ``log_time = t0 + episode_offset + sim_time_s`` (in ns,
    rounded). ``t0`` is the run's start (``run.json``'s ``started_at``; without it the first
    explanation's ``wall_start_ns``; without that 0). ``episode_offset`` puts the episodes end to end in
    episode order: it is the sum of the lengths of the earlier episodes, each ``(last step + 1) x
    control_period_s``. So a 3-episode run reads as one continuous timeline that starts when the run did.
``"sim"``
    The same with ``t0 = 0``, for a simulator's clock that starts at zero (a bag recorded with
    ``use_sim_time``).
an integer ``t0`` (ns)
    The same with the given ``t0``, e.g. the first message time of the bag the run should line up with.

``"auto"`` picks ``"state"`` when the run is live (``run.json`` has ``live``, or its records have
``state_time_ns``), else ``"run"``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["TIME_BASES", "TimeRule", "time_rule", "run_start_ns", "check_time_base"]

TIME_BASES = ("auto", "state", "run", "sim")
_NS = 10**9
_MAX_NS = 2**63 - 1
_MAX_SIM_S = 1e9  # ~31 years of simulated time per episode: more is a damaged file


def check_time_base(time_base: Any) -> str | int:
    """``time_base`` checked: one of :data:`TIME_BASES` or a non-negative integer of ns; ``ValueError`` else."""
    if isinstance(time_base, str):
        if time_base in TIME_BASES:
            return time_base
    elif isinstance(time_base, (int, np.integer)) and not isinstance(time_base, (bool, np.bool_)):
        if 0 <= int(time_base) <= _MAX_NS:
            return int(time_base)
        raise ValueError(f"time_base {int(time_base)} is out of range: give ns since the epoch, 0 to {_MAX_NS}")
    raise ValueError(f"time_base must be one of {', '.join(map(repr, TIME_BASES))} or an integer t0 in ns, "
                     f"got {time_base!r}")


def run_start_ns(meta: Mapping[str, Any], frames: Sequence[pd.DataFrame] = ()) -> int:
    """The run's start in ns since the epoch: ``started_at``, else the first ``wall_start_ns``, else 0."""
    text = meta.get("started_at")
    if isinstance(text, str):
        try:
            dt = datetime.fromisoformat(text)
        except ValueError:
            dt = None
        if dt is not None:
            if dt.tzinfo is None:
                dt = dt.replace(tzinfo=timezone.utc)
            d = dt - datetime(1970, 1, 1, tzinfo=timezone.utc)
            ns = (d.days * 86400 + d.seconds) * _NS + d.microseconds * 1000
            if 0 <= ns <= _MAX_NS:
                return ns
    starts = [int(df["wall_start_ns"].min()) for df in frames if len(df) and "wall_start_ns" in df.columns]
    return min(starts) if starts else 0


def _keys(frame: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    return frame["episode"].to_numpy(dtype=np.int64), frame["step"].to_numpy(dtype=np.int64)


@dataclass(frozen=True)
class TimeRule:
    """The resolved rule: ``base`` is ``"state"`` or ``"sim"`` (the simulated timeline on ``t0_ns``)."""

    base: str
    t0_ns: int | None
    #: sim timeline: the episodes in order and each one's offset (ns)
    episodes: np.ndarray
    offsets_ns: np.ndarray
    #: state timeline: the steps (episode, step) and each one's time (ns), and how many were interpolated
    step_index: Any = None
    step_ns: np.ndarray | None = None
    interpolated: int = 0
    #: what the user asked for ("auto" resolved), for the summary
    requested: str | int = "auto"

    def times(self, frame: pd.DataFrame, what: str) -> np.ndarray:
        """The log time (int64 ns) of every row of ``frame`` (trajectory or records; ``what`` names it)."""
        if len(frame) == 0:
            return np.empty(0, dtype=np.int64)
        if self.base == "state":
            if "state_time_ns" in frame.columns:
                return frame["state_time_ns"].to_numpy(dtype=np.int64)
            import pandas as pd  # lazy: pandas is loaded by the readers already; here only for the index

            ep, st = _keys(frame)
            loc = self.step_index.get_indexer(pd.MultiIndex.from_arrays([ep, st]))
            return self.step_ns[loc]  # every step of every frame is in the index (made from all of them)
        sim = frame["sim_time_s"].to_numpy(dtype=np.float64)
        bad = ~np.isfinite(sim) | (sim < 0) | (sim > _MAX_SIM_S)
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(f"{what}: row {i + 1}: sim_time_s {sim[i]!r} cannot be placed on a timeline "
                             f"(expected 0 to {_MAX_SIM_S:g} s)")
        ep = frame["episode"].to_numpy(dtype=np.int64)
        off = self.offsets_ns[np.searchsorted(self.episodes, ep)]
        return np.int64(self.t0_ns) + off + np.rint(sim * _NS).astype(np.int64)


def _sim_rule(t0: int, control_period_s: float, frames: Sequence[pd.DataFrame], requested: str | int) -> TimeRule:
    last: dict[int, int] = {}
    for df in frames:
        if not len(df):
            continue
        ep, st = _keys(df)
        order = np.lexsort((st, ep))
        ep, st = ep[order], st[order]
        ends = np.r_[np.flatnonzero(np.diff(ep)), len(ep) - 1]
        for e, s in zip(ep[ends].tolist(), st[ends].tolist()):
            last[e] = max(last.get(e, -1), s)
    episodes = np.array(sorted(last), dtype=np.int64)
    period_ns = control_period_s * _NS
    lengths = [round((last[e] + 1) * period_ns) for e in episodes.tolist()]
    starts = [0]
    for n in lengths[:-1]:
        starts.append(starts[-1] + n)
    end = t0 + (starts[-1] + lengths[-1] if lengths else 0) + int(_MAX_SIM_S * _NS)
    if end > _MAX_NS:
        raise ValueError(f"the run's timeline from t0 = {t0} ns does not fit in MCAP's 64-bit times; give a "
                         f"smaller time_base")
    return TimeRule("sim", t0, episodes, np.array(starts, dtype=np.int64), requested=requested)


def _state_rule(meta: Mapping[str, Any], frames: Sequence[pd.DataFrame], requested: str | int) -> TimeRule:
    """Every step's time: its records' ``state_time_ns``, else interpolated/extrapolated (module docstring)."""
    import pandas as pd  # lazy: pandas is loaded by the readers already; here only for the step index

    eps, steps, anchor_ep, anchor_st, anchor_t = [], [], [], [], []
    for df in frames:
        ep, st = _keys(df)
        eps.append(ep)
        steps.append(st)
        if "state_time_ns" in df.columns:
            anchor_ep.append(ep)
            anchor_st.append(st)
            anchor_t.append(df["state_time_ns"].to_numpy(dtype=np.int64))
    keys = pd.MultiIndex.from_arrays([np.concatenate(eps or [np.empty(0, np.int64)]),
                                      np.concatenate(steps or [np.empty(0, np.int64)])]).unique().sort_values()
    n = len(keys)
    t = np.zeros(n, dtype=np.int64)
    live = meta.get("live") if isinstance(meta.get("live"), dict) else {}
    period = live.get("period_s")
    if isinstance(period, bool) or not isinstance(period, (int, float)) or not (math.isfinite(period) and period > 0):
        period = float(meta["control_period_s"])
    period_ns = float(period) * _NS
    known = np.zeros(n, dtype=bool)
    if anchor_t:
        a_idx = pd.MultiIndex.from_arrays([np.concatenate(anchor_ep), np.concatenate(anchor_st)])
        a_t = np.concatenate(anchor_t)
        first = ~a_idx.duplicated()  # all records of a step explain the same state: the first one's time
        loc = keys.get_indexer(a_idx[first])
        t[loc] = a_t[first]
        known[loc] = True
    pos = np.arange(n)
    if known.any():
        pk, tk = pos[known], t[known]
        rel = (tk - tk[0]).astype(np.float64)
        unknown = pos[~known]
        inside = unknown[(unknown > pk[0]) & (unknown < pk[-1])]
        t[inside] = tk[0] + np.rint(np.interp(inside, pk, rel)).astype(np.int64)
        before, after = unknown[unknown < pk[0]], unknown[unknown > pk[-1]]
        t[before] = tk[0] - np.rint((pk[0] - before) * period_ns).astype(np.int64)
        t[after] = tk[-1] + np.rint((after - pk[-1]) * period_ns).astype(np.int64)
    else:
        t[:] = run_start_ns(meta, frames) + np.rint(pos * period_ns).astype(np.int64)
    if n and (t.min() < 0):
        raise ValueError("the run's state times reach before 1970 once extrapolated; give time_base 'run' or 'sim'")
    return TimeRule("state", None, np.empty(0, np.int64), np.empty(0, np.int64), step_index=keys, step_ns=t,
                    interpolated=int(n - known.sum()), requested=requested)


def time_rule(time_base: Any, meta: Mapping[str, Any], trajectory: pd.DataFrame,
              records: Sequence[pd.DataFrame]) -> TimeRule:
    """The rule for a run (``meta``: run.json; ``records``: every records table, fallbacks included)."""
    requested = check_time_base(time_base)
    frames = [trajectory, *records]
    live = "live" in meta or any("state_time_ns" in df.columns for df in records)
    base = requested
    if base == "auto":
        base = "state" if live else "run"
    if base == "state":
        if not live:
            raise ValueError("time_base 'state' needs the states' own recorded times (state_time_ns, which live "
                             "runs record); this run has none: use 'run', 'sim' or an integer t0 in ns")
        return _state_rule(meta, frames, requested)
    t0 = run_start_ns(meta, records) if base == "run" else 0 if base == "sim" else int(base)
    return _sim_rule(t0, float(meta["control_period_s"]), frames, requested)
