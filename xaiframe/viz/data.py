"""A run folder as the views need it: arrays per method and episode, the environment's drawing hooks.

Everything is read through :func:`xaiframe.run.records.read_run`, so a folder
that is missing files, holds another format version or fails the run
folder's schema fails with :class:`xaiframe.run.records.RunFolderError` (a
``ValueError``) before anything is drawn. ``summary.json`` is read through
:mod:`xaiframe.core.artifacts` and checked for what the report uses; when it is
missing (an interrupted run) or damaged (not JSON, not an object, fields of
the wrong type) it is recomputed from the records - they are the source of
truth - with a :class:`xaiframe.run.records.RunFolderWarning` saying why.
A record's ``extras`` is always a dict: empty when blank, and a
``RunFolderError`` naming the file, method, episode and step when it is not
a JSON object. The
environment's ``feature_groups`` and ``draw_scene`` come from its
:class:`xaiframe.EnvSpec` when that environment is installed; both can be
given explicitly instead (and must be, for environments that are not).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd

from xaiframe.core.artifacts import ArtifactError, parse_json_text, read_json_artifact
from xaiframe.plugins import get_environment
from xaiframe.run.csv_io import RunFolderError, RunFolderWarning
from xaiframe.run.records import read_fallbacks, read_run
from xaiframe.run.summarize import summarize_run
from xaiframe.run.trust import DEFAULT_TRUST_THRESHOLD, record_gaps, untrusted_label

__all__ = ["RunView", "load_run", "RunFolderError", "normalise_attributions", "compress_attributions",
           "StepTrust", "step_runs"]


def step_runs(steps: np.ndarray, mask: np.ndarray) -> list[tuple[int, int]]:
    """``[(first, last), ...]``: the runs of consecutive steps (by position) where ``mask`` holds.

    By position: in a live run, whose records skip the steps no worker took up, a run spans the
    unexplained steps between two flagged records (nothing is known about them either way)."""
    steps, mask = np.asarray(steps), np.asarray(mask, dtype=bool)
    out: list[tuple[int, int]] = []
    start = None
    for i, m in enumerate(mask):
        if m and start is None:
            start = i
        if start is not None and (not m or i == len(mask) - 1):
            end = i if m else i - 1
            out.append((int(steps[start]), int(steps[end])))
            start = None
    return out


@dataclass
class StepTrust:
    """A surrogate's gaps over an episode (:meth:`RunView.trust`): ok steps, ``gap_pct (n, n_out)``, verdicts."""

    method: str
    steps: np.ndarray
    gap_pct: np.ndarray
    trusted: np.ndarray
    reasons: list[str]
    threshold_pct: float
    output_names: list[str]

    def at(self, step: int) -> tuple[bool, str] | None:
        """``(trusted, label)`` of ``step`` (label empty when trusted), ``None`` when it has no record."""
        hit = np.flatnonzero(self.steps == step)
        if not hit.size:
            return None
        i = int(hit[0])
        if self.trusted[i]:
            return True, ""
        g = np.where(np.isfinite(self.gap_pct[i]), self.gap_pct[i], np.inf)
        j = int(np.argmax(g))
        return False, untrusted_label(self.method, self.output_names[j], float(self.gap_pct[i, j]))


def normalise_attributions(attr: np.ndarray) -> np.ndarray:
    """``(..., n_outputs, n_features)`` divided by each output's L1 norm (Paper A eq. 8 form); zero rows stay 0.

    Methods report attributions on different scales (SHAP and LIME in action
    units, the LMT already normalised); this makes them comparable on shared
    axes, and is the same normalisation the runner's smoothness metric uses.
    """
    a = np.asarray(attr, dtype=np.float64)
    norm = np.abs(a).sum(axis=-1, keepdims=True)
    return np.divide(a, norm, out=np.zeros_like(a), where=norm > 0)


def compress_attributions(attr: np.ndarray, feature_names: list[str],
                          groups: dict[str, list[str]]) -> np.ndarray:
    """Operator-view shares ``(..., n_groups)``: eq. 12 ``sum_a |I_a,F|`` summed over each group's features.

    Each output is normalised first and the result divided by the number of
    outputs, so the shares of all features add up to 1 (100 %) whenever every
    output has a non-zero attribution.
    """
    a = np.abs(normalise_attributions(attr))
    combined = a.sum(axis=-2) / a.shape[-2]
    idx = {f: i for i, f in enumerate(feature_names)}
    cols = []
    for name, members in groups.items():
        missing = [m for m in members if m not in idx]
        if missing:
            raise ValueError(f"feature group {name!r} names unknown features {missing}; features are {feature_names}")
        cols.append(combined[..., [idx[m] for m in members]].sum(axis=-1))
    return np.stack(cols, axis=-1)


def _spec_hooks(env_name: str) -> tuple[dict[str, list[str]], Callable[..., None] | None]:
    try:
        spec = get_environment(env_name)
    except Exception:  # noqa: BLE001 - an environment that is not installed just has no hooks
        return {}, None
    return dict(spec.feature_groups or {}), spec.draw_scene


@dataclass
class RunView:
    """A loaded run folder. Build it with :func:`load_run`."""

    path: Path
    meta: dict[str, Any]
    trajectory: pd.DataFrame
    records: dict[str, pd.DataFrame]
    summary: dict[str, Any]
    feature_groups: dict[str, list[str]] = field(default_factory=dict)
    draw_scene: Callable[..., None] | None = None
    #: ``{surrogate: fallback records}`` (``records/<surrogate>_fallback.csv``)
    fallbacks: dict[str, pd.DataFrame] = field(default_factory=dict)

    @property
    def trust_threshold(self) -> float:
        """The run's trust threshold (a fraction of the action range; the default for runs before it existed)."""
        return float(self.meta.get("trust_threshold") or DEFAULT_TRUST_THRESHOLD)

    def trust(self, method: str, episode: int = 0) -> StepTrust | None:
        """A surrogate's gaps and verdicts over ``episode`` (``None`` for other methods, or when not derivable)."""
        if not self.is_surrogate(method):
            return None
        df = self.method_rows(method, episode)
        g = record_gaps(df, self.kind(method), self.action_names, self.action_low, self.action_high,
                        self.trust_threshold)
        if g is None:
            return None
        reasons = (df["trust_reason"].astype(str).tolist() if "trust_reason" in df.columns
                   else [""] * len(df))
        return StepTrust(method, df["step"].to_numpy(dtype=np.int64), g["gap_pct"], g["trusted"], reasons,
                         100.0 * self.trust_threshold, self.action_names)

    def fallback_row(self, method: str, episode: int, step: int) -> pd.Series | None:
        """The fallback's successful record of ``step`` for surrogate ``method``, if the fallback ran there."""
        df = self.fallbacks.get(method)
        if df is None or df.empty:
            return None
        hit = df[(df["episode"] == episode) & (df["step"] == step) & (df["ok"].astype(int) == 1)]
        return None if hit.empty else hit.iloc[0]

    @property
    def fallback_method(self) -> str | None:
        fb = self.meta.get("fallback")
        return str(fb["method"]) if isinstance(fb, dict) and "method" in fb else None

    # ------------------------------------------------------------------ names
    @property
    def env(self) -> str:
        return str(self.meta.get("env", "?"))

    @property
    def feature_names(self) -> list[str]:
        return list(self.meta["feature_names"])

    @property
    def feature_units(self) -> list[str]:
        return list(self.meta.get("feature_units") or [""] * len(self.feature_names))

    @property
    def action_names(self) -> list[str]:
        return list(self.meta["action_names"])

    @property
    def action_units(self) -> list[str]:
        return list(self.meta.get("action_units") or [""] * len(self.action_names))

    @property
    def control_period_s(self) -> float:
        return float(self.meta["control_period_s"])

    @property
    def is_live(self) -> bool:
        """A run written by a live session (``xaiframe live``): records only for the steps its workers took up."""
        return isinstance(self.meta.get("live"), dict)

    @property
    def deadline_s(self) -> float:
        """An explanation's deadline in wall-clock seconds: a live run's loop period, else the control period."""
        live = self.meta.get("live")
        p = live.get("period_s") if isinstance(live, dict) else None
        if isinstance(p, (int, float)) and not isinstance(p, bool) and math.isfinite(p) and p > 0:
            return float(p)
        return self.control_period_s

    @property
    def action_low(self) -> np.ndarray:
        return np.asarray(self.meta["action_low"], dtype=np.float64)

    @property
    def action_high(self) -> np.ndarray:
        return np.asarray(self.meta["action_high"], dtype=np.float64)

    @property
    def state_low(self) -> np.ndarray:
        return np.asarray(self.meta["state_low"], dtype=np.float64)

    @property
    def state_high(self) -> np.ndarray:
        return np.asarray(self.meta["state_high"], dtype=np.float64)

    @property
    def episodes(self) -> list[int]:
        return sorted(int(e) for e in self.trajectory["episode"].unique())

    def groups(self) -> dict[str, list[str]]:
        """The operator view's compressed features; one group per feature when the environment defines none."""
        return self.feature_groups or {f: [f] for f in self.feature_names}

    # ---------------------------------------------------------------- methods
    def methods(self, kind: str | None = None) -> list[str]:
        """Methods with records (fitted ones), optionally only those of ``kind``."""
        return [m for m in self.records if kind is None or self.kind(m) == kind]

    def kind(self, method: str) -> str:
        self.check_method(method)
        return str(self.meta["methods"][method]["kind"])

    def is_surrogate(self, method: str) -> bool:
        """True when the method's ``pred.*`` columns are a surrogate's prediction (not the black box's)."""
        self.check_method(method)
        return bool(self.meta["methods"][method].get("tags", {}).get("surrogate", False))

    def check_method(self, method: str, kind: str | None = None) -> None:
        if method not in self.records:
            failed = {m for m, i in self.meta.get("methods", {}).items() if i.get("fit_error")}
            why = " (it failed to fit)" if method in failed else ""
            raise ValueError(f"method {method!r} has no records in {self.path}{why}; methods with records: "
                             f"{', '.join(self.records) or 'none'}")
        if kind is not None and self.meta["methods"][method]["kind"] != kind:
            raise ValueError(f"method {method!r} gives {self.meta['methods'][method]['kind']} explanations, "
                             f"not {kind} ones")

    def _check_episode(self, episode: int) -> None:
        if episode not in self.episodes:
            raise ValueError(f"episode {episode} is not in {self.path}; episodes: {self.episodes}")

    # ------------------------------------------------------------------- data
    def episode(self, episode: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(steps, states, actions)`` of the agent's own trajectory in ``episode``, ordered by step."""
        self._check_episode(episode)
        t = self.trajectory[self.trajectory["episode"] == episode].sort_values("step")
        states = t[self.feature_names].to_numpy(dtype=np.float64)
        actions = t[[f"action.{a}" for a in self.action_names]].to_numpy(dtype=np.float64)
        return t["step"].to_numpy(dtype=np.int64), states, actions

    def method_rows(self, method: str, episode: int = 0, kind: str | None = None) -> pd.DataFrame:
        """The successful (``ok``) records of ``method`` in ``episode``, ordered by step."""
        self.check_method(method, kind)
        self._check_episode(episode)
        df = self.records[method]
        df = df[(df["episode"] == episode) & (df["ok"].astype(int) == 1)].sort_values("step")
        return df

    def attributions(self, method: str, episode: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """``(steps, attributions (n, n_outputs, n_features))`` as recorded (not normalised)."""
        df = self.method_rows(method, episode, "attribution")
        cols = [f"attr.{o}.{f}" for o in self.action_names for f in self.feature_names]
        attr = df[cols].to_numpy(dtype=np.float64).reshape(len(df), len(self.action_names), len(self.feature_names))
        return df["step"].to_numpy(dtype=np.int64), attr

    def predictions(self, method: str, episode: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """``(steps, pred (n, n_outputs))``: the method's ``pred.*`` columns (a surrogate's output for the LMT)."""
        df = self.method_rows(method, episode, "attribution")
        return (df["step"].to_numpy(dtype=np.int64),
                df[[f"pred.{o}" for o in self.action_names]].to_numpy(dtype=np.float64))

    def row(self, method: str, episode: int, step: int) -> pd.Series:
        """One record; a clear error when that step has no successful explanation."""
        df = self.method_rows(method, episode)
        hit = df[df["step"] == step]
        if hit.empty:
            steps = df["step"].to_numpy()
            rng = f"{steps.min()}–{steps.max()}" if len(steps) else "none"
            raise ValueError(f"{method} has no successful explanation for step {step} of episode {episode} "
                             f"(steps with explanations: {rng})")
        return hit.iloc[0]

    def extras(self, method: str, episode: int, step: int) -> dict[str, Any]:
        """The record's ``extras`` JSON as a dict (``{}`` when empty); anything but an object is a RunFolderError."""
        text = self.row(method, episode, step).get("extras", "")
        src = self.path / "records" / f"{method}.csv"
        where = f"extras (method {method}, episode {episode}, step {step})"
        if text is None or (isinstance(text, float) and math.isnan(text)):
            return {}
        if not isinstance(text, str):
            raise RunFolderError(src, where, f"is {type(text).__name__} {text!r}, not a JSON object")
        if not text.strip():
            return {}
        try:
            value = parse_json_text(text, path=src, field=where, allow_nan=True)
        except ArtifactError as exc:
            raise RunFolderError(exc.path, exc.field, exc.problem) from None
        if not isinstance(value, dict):
            raise RunFolderError(src, where, f"is a JSON {type(value).__name__}, not an object")
        return value

    def step_index(self, step: int | None, episode: int = 0) -> int:
        """A step number of ``episode`` (``None`` = the last one), checked."""
        steps, _, _ = self.episode(episode)
        if len(steps) == 0:
            raise ValueError(f"episode {episode} of {self.path} has no steps")
        if step is None:
            return int(steps[-1])
        if step < 0:
            step = int(steps[-1]) + 1 + step
        if step not in set(steps.tolist()):
            raise ValueError(f"step {step} is not in episode {episode} (steps {steps[0]}–{steps[-1]})")
        return int(step)


_NUMBER = (int, float)


def _summary_problem(s: Any) -> tuple[str | None, str] | None:
    """``(field, problem)`` when ``summary.json``'s content cannot be used by the report, else ``None``."""
    def number(v: Any, none_ok: bool = True) -> bool:
        return (v is None and none_ok) or (isinstance(v, _NUMBER) and not isinstance(v, bool))

    if not isinstance(s, dict):
        return None, f"is a JSON {type(s).__name__}, not an object"
    for k in ("episodes", "steps"):
        if k in s and not number(s[k]):
            return k, f"must be a number, got {s[k]!r}"
    methods = s.get("methods", {})
    if not isinstance(methods, dict):
        return "methods", "must be an object"
    for name, e in methods.items():
        where = f"methods.{name}"
        if not isinstance(e, dict):
            return where, f"must be an object, got {type(e).__name__}"
        for k in ("kind", "fit_error"):
            if k in e and not isinstance(e[k], str):
                return f"{where}.{k}", "must be a string"
        for k in ("n", "errors", "deadline_miss_rate", "fit_time_s"):
            if k in e and not number(e[k]):
                return f"{where}.{k}", f"must be a number, got {e[k]!r}"
        for k in ("found_rate", "validity_rate"):
            if k in e and not number(e[k], none_ok=False):
                return f"{where}.{k}", f"must be a number, got {e[k]!r}"
        ef = e.get("episode_fidelity")
        if ef is not None:
            if not isinstance(ef, dict):
                return f"{where}.episode_fidelity", "must be an object"
            for k in ("threshold_pct", "worst_mae_pct", "untrusted_share"):
                if k in ef and not number(ef[k]):
                    return f"{where}.episode_fidelity.{k}", f"must be a number, got {ef[k]!r}"
            if not isinstance(ef.get("outputs", {}), dict):
                return f"{where}.episode_fidelity.outputs", "must be an object"
        fb = e.get("fallback")
        if fb is not None:
            if not isinstance(fb, dict):
                return f"{where}.fallback", "must be an object"
            for k in ("runs", "share", "errors"):
                if k in fb and not number(fb[k]):
                    return f"{where}.fallback.{k}", f"must be a number, got {fb[k]!r}"
            if not isinstance(fb.get("latency_s", {}), dict):
                return f"{where}.fallback.latency_s", "must be an object"
        lv = e.get("live")
        if lv is not None:  # a live run's per-method figures (xaiframe.run.live_stats.live_method_stats)
            if not isinstance(lv, dict):
                return f"{where}.live", "must be an object"
            for k in ("coverage", "deadline_miss_rate", "deadline_s", "explained", "skipped", "restarts"):
                if k in lv and not number(lv[k]):
                    return f"{where}.live.{k}", f"must be a number, got {lv[k]!r}"
            st = lv.get("staleness_s", {})
            if not isinstance(st, dict) or not all(number(v) for v in st.values()):
                return f"{where}.live.staleness_s", "must map p50/p95/p99/max to numbers"
            if "budget" in lv and not isinstance(lv["budget"], dict):
                return f"{where}.live.budget", "must be an object"
        for k in ("latency_s", "smoothness"):
            if k in e:
                if not isinstance(e[k], dict):
                    return f"{where}.{k}", "must be an object"
                for kk, v in e[k].items():
                    if not number(v):
                        return f"{where}.{k}.{kk}", f"must be a number, got {v!r}"
    live = s.get("live")
    if live is not None:
        if not isinstance(live, dict):
            return "live", "must be an object"
        loop = live.get("loop", {})
        if not isinstance(loop, dict):
            return "live.loop", "must be an object"
        for phase in ("baseline", "attached"):
            ph = loop.get(phase)
            if ph is None:
                continue
            if not isinstance(ph, dict):
                return f"live.loop.{phase}", "must be an object"
            for k in ("period_error_s", "lateness_s"):
                v = ph.get(k, {})
                if not isinstance(v, dict) or not all(number(x) for x in v.values()):
                    return f"live.loop.{phase}.{k}", "must map p50/p99/max to numbers"
    ac = s.get("action_change")
    if ac is not None:
        if not isinstance(ac, dict):
            return "action_change", "must be an object"
        if not number(ac.get("mean_abs_change")):
            return "action_change.mean_abs_change", "must be a number"
        per = ac.get("per_action", {})
        if not isinstance(per, dict) or not all(number(v, none_ok=False) for v in per.values()):
            return "action_change.per_action", "must map action names to numbers"
    return None


def _read_summary(path: Path) -> dict[str, Any] | None:
    """``summary.json`` when present and usable; ``None`` (with a warning when damaged) to recompute it."""
    summary_path = path / "summary.json"
    if not summary_path.exists():
        return None
    try:
        summary = read_json_artifact(summary_path, what="summary.json", allow_nan=True)
    except ArtifactError as exc:
        problem: tuple[str | None, str] | None = (exc.field, exc.problem)
    else:
        problem = _summary_problem(summary)
    if problem is None:
        return summary
    where = f"{problem[0]}: " if problem[0] else ""
    warnings.warn(f"{summary_path}: {where}{problem[1]}; recomputed the summary from the records",
                  RunFolderWarning, stacklevel=3)
    return None


def load_run(run_dir: str | Path | RunView, *, feature_groups: dict[str, list[str]] | None = None,
             draw_scene: Callable[..., None] | None = None) -> RunView:
    """Read a run folder for plotting; ``feature_groups``/``draw_scene`` override the environment's own."""
    if isinstance(run_dir, RunView):
        return run_dir
    path = Path(run_dir)
    meta, trajectory, records = read_run(path)
    summary = _read_summary(path)
    if summary is None:  # an interrupted run, or a damaged summary.json: summarise what is there

        summary = summarize_run(path)
    groups, scene = _spec_hooks(str(meta.get("env", "")))
    return RunView(path=path, meta=meta, trajectory=trajectory, records=records, summary=summary,
                   feature_groups=dict(feature_groups) if feature_groups is not None else groups,
                   draw_scene=draw_scene if draw_scene is not None else scene,
                   fallbacks=read_fallbacks(path, meta))
