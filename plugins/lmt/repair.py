"""Trust-driven tree repair: Paper C Algorithm 2's iterative building, fed by the states a run could not trust.

A run folder's ``records/lmt.csv`` holds, for every step, the agent's action
(``action.<output>``) and the tree's (``pred.<output>``). A step is
*untrusted* when the tree was off by more than a threshold (default 5 % of an
output's action range) on any output. Where the runner already wrote the
verdict (a ``trusted`` column, threshold of the run) it is used as written;
for older run folders, or when another threshold is asked for, it is computed
here from ``pred``/``action`` and ``run.json``'s ``action_low``/``action_high``
(an error row, ``ok = 0``, is untrusted: the tree gave nothing to trust).
The gap is :func:`xaiframe.run.trust.gaps`'s, the one definition the runner's
``gap_pct`` columns use; outputs without a finite positive action range are
left out of the verdict (their gap is NaN here).

:func:`read_run_states` reads one run folder; :func:`repair_tree` rebuilds
the tree with the untrusted states added to its training data
(``LMTExplainer(extra_states=..., extra_copies=..., extra_radius=...)``) and
measures it against the old tree: on the run's own trajectory states
(untrusted share, per-output MAE) and on the new build's held-out test states.
Algorithm 2 samples where the tree disagrees with the agent; here the
disagreement is the one seen online, on the states the agent actually visits.

    from xaiframe_lmt.repair import repair_tree
    result = repair_tree(agent, env, ["runs/docking-1"], params=DOCKING_SPEC.explainer_defaults["lmt"],
                         trajectory_states=traj, env_name="docking")
    print(format_repair(result))
    save_tree("repaired.json", result.explainer.tree_model_)
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from xaiframe.core.blackbox import BlackBox
from xaiframe.core.explainer import FitData
from xaiframe.run.records import load_run_json, read_run
from xaiframe.run.trust import DEFAULT_TRUST_THRESHOLD, check_trust_threshold, gaps

from .explainer import TREE_AFFECTING_PARAMS, LMTExplainer
from .serialize import load_tree

__all__ = ["DEFAULT_TRUST_THRESHOLD_PCT", "DEFAULT_EXTRA_COPIES", "DEFAULT_EXTRA_RADIUS", "RepairInputError",
           "RunStates", "RepairResult", "read_run_states", "old_tree_of_run", "check_agent_matches",
           "episode_fidelity", "repair_tree", "evaluate_repair", "format_repair", "collect_runs", "tree_params_of",
           "prior_extra_states", "gap_pct", "judged_outputs", "untrusted_mask"]

#: a step is untrusted when the tree is further than this from the agent on any output, in % of the action range
#: (the runner's default, :data:`xaiframe.run.trust.DEFAULT_TRUST_THRESHOLD`, as a percentage: 5 %)
DEFAULT_TRUST_THRESHOLD_PCT = 100.0 * DEFAULT_TRUST_THRESHOLD
#: each untrusted state counts this many times in the rebuild (itself and its neighbours; benchmarks/README.md)
DEFAULT_EXTRA_COPIES = 20
#: the neighbours' spread, as a fraction of each feature's spread over the random training states
DEFAULT_EXTRA_RADIUS = 0.01
_METHOD = "lmt"


class RepairInputError(ValueError):
    """A run folder, tree or agent that cannot be used for a repair (the message names the folder and the problem)."""


@dataclass
class RunStates:
    """The ``lmt`` records of one run folder, with the trust verdict per step."""

    run_dir: Path
    env: str
    feature_names: tuple[str, ...]
    output_names: tuple[str, ...]
    action_low: np.ndarray
    action_high: np.ndarray
    episode: np.ndarray          # (n,)
    step: np.ndarray             # (n,)
    states: np.ndarray           # (n, n_features)
    actions: np.ndarray          # (n, n_outputs), the agent's
    predictions: np.ndarray      # (n, n_outputs), the tree's as recorded (NaN on error rows)
    untrusted: np.ndarray        # (n,) bool
    threshold_pct: float
    verdict_source: str          # "trusted column" or "computed"

    @property
    def untrusted_states(self) -> np.ndarray:
        """The states of the untrusted steps ``(n_untrusted, n_features)``."""
        return self.states[self.untrusted]

    @property
    def untrusted_share(self) -> float:
        """Fraction of the run's steps that are untrusted (0 for a run without steps)."""
        return float(self.untrusted.mean()) if len(self.untrusted) else 0.0


def judged_outputs(low: Any, high: Any) -> np.ndarray:
    """Outputs whose action range ``high - low`` is a finite positive number: only their gap has a percentage."""
    span = np.asarray(high, dtype=np.float64) - np.asarray(low, dtype=np.float64)
    return np.isfinite(span) & (span > 0)


def gap_pct(pred: Any, actions: Any, low: Any, high: Any) -> np.ndarray:
    """|tree - agent| in % of each output's action range (:func:`xaiframe.run.trust.gaps`), NaN where the range
    is not a finite positive number (:func:`judged_outputs`)."""
    return np.where(judged_outputs(low, high), gaps(pred, actions, low, high)[1], np.nan)


def untrusted_mask(gap: np.ndarray, threshold_pct: float, judged: np.ndarray | None = None) -> np.ndarray:
    """Rows where any judged output's gap exceeds the threshold; a NaN gap there (no prediction) is untrusted too.

    ``judged``: the outputs with a finite positive action range (default all); the others cannot be measured
    in % of their range and are left out of the verdict.
    """
    g = np.atleast_2d(np.asarray(gap, dtype=np.float64))
    cols = np.ones(g.shape[1], dtype=bool) if judged is None else np.asarray(judged, dtype=bool)
    with np.errstate(invalid="ignore"):
        over = (g > threshold_pct) | np.isnan(g)
    return over[:, cols].any(axis=1)


def _parse_trusted(col: Any, path: Path) -> np.ndarray:
    """The ``trusted`` column as 1.0 / 0.0 / NaN (blank); anything else is an error naming the row."""
    out = np.full(len(col), np.nan)
    for i, v in enumerate(col.tolist()):
        t = str(v).strip().lower()
        if t in ("1", "1.0", "true"):
            out[i] = 1.0
        elif t in ("0", "0.0", "false"):
            out[i] = 0.0
        elif t not in ("", "nan"):
            raise RepairInputError(f"{path}: trusted: row {i + 1}: {v!r} is not 1 or 0")
    return out


def read_run_states(run_dir: str | Path, *, threshold_pct: float | None = None, env: str | None = None,
                    feature_names: Sequence[str] | None = None,
                    output_names: Sequence[str] | None = None) -> RunStates:
    """The ``lmt`` records of ``run_dir`` with each step's trust verdict.

    ``threshold_pct=None`` uses the run's own ``trusted`` column when it has
    one (the runner's threshold), else computes the verdict with
    :data:`DEFAULT_TRUST_THRESHOLD_PCT`; a number always recomputes it from
    ``pred``/``action``. ``env``, ``feature_names`` and ``output_names``, when
    given, must be the run's. Raises :class:`RepairInputError` (or the run
    reader's :class:`xaiframe.run.records.RunFolderError`, both ``ValueError``)
    naming the folder and the problem.
    """
    if threshold_pct is not None and not (isinstance(threshold_pct, (int, float)) and not isinstance(threshold_pct, bool)
                                          and math.isfinite(threshold_pct) and 0 < threshold_pct <= 100):
        raise RepairInputError(f"trust threshold must be a number in (0, 100] % of the action range, "
                               f"got {threshold_pct!r}")
    run_dir = Path(run_dir)
    meta = load_run_json(run_dir)  # the cheap checks first: a docking run given for pendulum fails before reading CSVs
    if env is not None and meta["env"] != env:
        raise RepairInputError(f"{run_dir}: is a run of environment {meta['env']!r}, not {env!r}")
    fn, on = tuple(meta["feature_names"]), tuple(meta["action_names"])
    if feature_names is not None and fn != tuple(feature_names):
        raise RepairInputError(f"{run_dir}: the run's features {list(fn)} are not the tree's {list(feature_names)}")
    if output_names is not None and on != tuple(output_names):
        raise RepairInputError(f"{run_dir}: the run's actions {list(on)} are not the tree's {list(output_names)}")
    methods = meta["methods"]
    if _METHOD not in methods:
        raise RepairInputError(f"{run_dir}: has no {_METHOD} records (methods in the run: "
                               f"{', '.join(methods) or 'none'}); run it with --explainers lmt")
    if methods[_METHOD].get("fit_error"):
        raise RepairInputError(f"{run_dir}: {_METHOD} failed to fit in this run, so it has no tree predictions to "
                               f"trust (fit error: {methods[_METHOD]['fit_error'][:200]})")
    if methods[_METHOD].get("kind") != "attribution":
        raise RepairInputError(f"{run_dir}: {_METHOD} is of kind {methods[_METHOD].get('kind')!r} in this run, "
                               f"expected attribution records with pred.<output> columns")
    meta, _, records = read_run(run_dir)
    rec = records[_METHOD]
    path = run_dir / "records" / f"{_METHOD}.csv"
    if len(rec) == 0:
        raise RepairInputError(f"{path}: has no records (the run stopped before its first step)")
    states = rec[[f"state.{f}" for f in fn]].to_numpy(dtype=np.float64)
    actions = rec[[f"action.{o}" for o in on]].to_numpy(dtype=np.float64)
    pred = rec[[f"pred.{o}" for o in on]].to_numpy(dtype=np.float64)
    ok = rec["ok"].to_numpy() == 1
    pred = np.where(ok[:, None], pred, np.nan)
    bad = ~np.isfinite(states).all(axis=1) | ~np.isfinite(actions).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise RepairInputError(f"{path}: row {i + 1}: the state or the agent's action is not finite")
    low, high = np.asarray(meta["action_low"], dtype=np.float64), np.asarray(meta["action_high"], dtype=np.float64)
    gap = gap_pct(pred, actions, low, high)
    judged = judged_outputs(low, high)
    if threshold_pct is None and "trusted" in rec.columns:
        trusted = _parse_trusted(rec["trusted"], path)
        thr, source = _run_threshold(meta), "trusted column"
        untrusted = np.where(np.isnan(trusted), untrusted_mask(gap, thr, judged), trusted == 0)
    else:
        thr = DEFAULT_TRUST_THRESHOLD_PCT if threshold_pct is None else float(threshold_pct)
        untrusted, source = untrusted_mask(gap, thr, judged), "computed"
    return RunStates(run_dir, str(meta["env"]), fn, on, low, high, rec["episode"].to_numpy(), rec["step"].to_numpy(),
                     states, actions, pred, np.asarray(untrusted, dtype=bool), thr, source)


def _run_threshold(meta: Mapping[str, Any]) -> float:
    """The threshold (in %) the runner judged the steps with: run.json's ``trust_threshold`` is a fraction
    (checked as the runner checks it, :func:`xaiframe.run.trust.check_trust_threshold`; else the default)."""
    try:
        return 100.0 * check_trust_threshold(meta.get("trust_threshold"))
    except ValueError:
        return DEFAULT_TRUST_THRESHOLD_PCT


def old_tree_of_run(run_dir: str | Path) -> Path:
    """The tree the runner saved for ``lmt`` (``RUN_DIR/fitted/lmt.tree.json``), else :class:`RepairInputError`."""
    p = Path(run_dir) / "fitted" / f"{_METHOD}.tree.json"
    if not p.is_file():
        raise RepairInputError(f"{run_dir}: has no saved tree ({p.relative_to(Path(run_dir))} is missing; the run "
                               f"predates saved trees or saving failed): give the old tree with --tree OLD.json")
    return p


def check_agent_matches(black_box: BlackBox, run: RunStates, n_probe: int = 64, tol_pct: float = 0.1) -> None:
    """The black box must reproduce the run's recorded actions (else the run is another agent's): RepairInputError."""
    idx = np.linspace(0, len(run.states) - 1, min(n_probe, len(run.states))).astype(int)
    diff = gap_pct(black_box(run.states[idx]), run.actions[idx], run.action_low, run.action_high)
    worst = float(np.nanmax(diff)) if np.isfinite(diff).any() else 0.0
    if worst > tol_pct:
        raise RepairInputError(f"{run.run_dir}: the agent ({black_box.name}) does not reproduce the run's recorded "
                               f"actions (off by up to {worst:.3g} % of the action range): the run is another agent's")


def episode_fidelity(tree: Any, run: RunStates | Sequence[RunStates], threshold_pct: float) -> dict[str, Any]:
    """A tree on runs' trajectory states: untrusted share at ``threshold_pct`` and per-output MAE (units and %)."""
    runs = [run] if isinstance(run, RunStates) else list(run)
    X = np.concatenate([r.states for r in runs])
    A = np.concatenate([r.actions for r in runs])
    r0 = runs[0]
    P = tree.predict(X)
    gap = gap_pct(P, A, r0.action_low, r0.action_high)
    err = np.abs(P - A)
    judged = judged_outputs(r0.action_low, r0.action_high)
    out = {"n_states": int(len(X)), "untrusted_share": float(untrusted_mask(gap, threshold_pct, judged).mean()),
           "outputs": {o: {"mae": float(err[:, i].mean()), "mae_pct": float(np.nanmean(gap[:, i])),
                           "max_pct": float(np.nanmax(gap[:, i]))} for i, o in enumerate(r0.output_names)}}
    worst = max(out["outputs"], key=lambda o: out["outputs"][o]["mae_pct"])
    out["worst_output"] = worst
    return out


@dataclass
class RepairResult:
    """A repair's new explainer (fitted) and the measurements of old and new tree."""

    explainer: Any
    old_tree: Any
    runs: list[RunStates]
    threshold_pct: float
    n_untrusted: int
    n_added: int
    episodes_before: dict[str, Any]
    episodes_after: dict[str, Any]
    heldout_before: dict[str, Any]
    heldout_after: dict[str, Any]
    build_seconds: float = float("nan")
    recorded_match: bool = True
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {"runs": [str(r.run_dir) for r in self.runs], "threshold_pct": self.threshold_pct,
                "verdict_source": sorted({r.verdict_source for r in self.runs}),
                "n_run_states": int(sum(len(r.states) for r in self.runs)), "n_untrusted": self.n_untrusted,
                "n_added": self.n_added, "extra_copies": int(self.explainer.extra_copies),
                "extra_radius": float(self.explainer.extra_radius), "episodes_before": self.episodes_before,
                "episodes_after": self.episodes_after, "heldout_before": self.heldout_before,
                "heldout_after": self.heldout_after, "build_seconds": self.build_seconds,
                "recorded_match": self.recorded_match, "notes": list(self.notes)}


def collect_runs(run_dirs: Sequence[str | Path], *, threshold_pct: float | None = None, env: str | None = None,
                 feature_names: Sequence[str] | None = None,
                 output_names: Sequence[str] | None = None) -> list[RunStates]:
    """:func:`read_run_states` for each folder; all must be of one environment with the same names."""
    if isinstance(run_dirs, (str, Path)):
        run_dirs = [run_dirs]
    if not run_dirs:
        raise RepairInputError("give at least one run folder to take untrusted states from")
    runs: list[RunStates] = []
    for d in run_dirs:
        r = read_run_states(d, threshold_pct=threshold_pct, env=env if env is not None else (runs[0].env if runs else None),
                            feature_names=feature_names if feature_names is not None else
                            (runs[0].feature_names if runs else None),
                            output_names=output_names if output_names is not None else
                            (runs[0].output_names if runs else None))
        runs.append(r)
    return runs


def evaluate_repair(old_tree: Any, explainer: Any, runs: Sequence[RunStates], threshold_pct: float,
                    build_seconds: float = float("nan")) -> RepairResult:
    """Old and new tree on the runs' trajectory states and on the new build's held-out test states."""
    X = np.concatenate([r.states for r in runs])
    P_rec = np.concatenate([r.predictions for r in runs])
    P_old = old_tree.predict(X)
    ok = np.isfinite(P_rec).all(axis=1)
    match = bool(np.allclose(P_old[ok], P_rec[ok], rtol=1e-9, atol=1e-9)) if ok.any() else True
    notes = []
    if not match:
        notes.append("the old tree does not reproduce the run's recorded predictions (another tree than the run's?)")
    n_untrusted = int(sum(int(r.untrusted.sum()) for r in runs))
    return RepairResult(explainer, old_tree, list(runs), float(threshold_pct), n_untrusted,
                        int(getattr(explainer, "n_extra_", 0)),
                        episode_fidelity(old_tree, runs, threshold_pct),
                        episode_fidelity(explainer.tree_model_, runs, threshold_pct),
                        explainer.test_fidelity(old_tree), explainer.fidelity_, build_seconds, match, notes)


def repair_tree(black_box: BlackBox, env: Any, run_dirs: Sequence[str | Path] | str | Path, *,
                old_tree: Any = None, params: Mapping[str, Any] | None = None, trajectory_states: Any = None,
                env_name: str = "", threshold_pct: float | None = None, extra_copies: int = DEFAULT_EXTRA_COPIES,
                extra_radius: float = DEFAULT_EXTRA_RADIUS, progress: bool = False) -> RepairResult:
    """One repair round: rebuild the tree with the runs' untrusted states added; old vs new measured.

    ``env`` is the environment (the state domain of the random training
    states); ``params`` the LMT parameters of the rebuild (default: those the
    old tree was built with, from its file's metadata); ``trajectory_states``
    the agent states mixed into the training data, as for any build.
    ``old_tree`` is a ``LinearModelTree`` or a tree file; default: the first
    run's ``fitted/lmt.tree.json``. Raises :class:`RepairInputError` for
    folders without lmt records, of another environment or feature names, of
    another agent, or without an untrusted state.
    """
    runs = collect_runs(run_dirs, threshold_pct=threshold_pct, env=env_name or None,
                        feature_names=black_box.feature_names, output_names=black_box.output_names)
    thr = runs[0].threshold_pct if threshold_pct is None else float(threshold_pct)
    meta: dict[str, Any] = {}
    if old_tree is None or isinstance(old_tree, (str, Path)):
        path = old_tree_of_run(runs[0].run_dir) if old_tree is None else Path(old_tree)
        old_tree, meta = load_tree(path, with_metadata=True)
    if tuple(old_tree.feature_names_) != black_box.feature_names or tuple(old_tree.output_names_) != black_box.output_names:
        raise RepairInputError(f"the old tree has features {list(old_tree.feature_names_)} -> "
                               f"{list(old_tree.output_names_)}, the agent {list(black_box.feature_names)} -> "
                               f"{list(black_box.output_names)}")
    for r in runs:
        check_agent_matches(black_box, r)
    X_extra = np.concatenate([r.untrusted_states for r in runs])
    if len(X_extra) == 0:
        raise RepairInputError(f"no untrusted state in {', '.join(str(r.run_dir) for r in runs)} at {thr:g} % of the "
                               f"action range: nothing to repair")
    prior = prior_extra_states(meta, black_box.feature_names)
    if len(prior):
        X_extra = np.concatenate([prior, X_extra])
    base = dict(params) if params is not None else tree_params_of(meta)
    base.update({"extra_states": X_extra, "extra_copies": extra_copies, "extra_radius": extra_radius,
                 "use_shipped": False, "tree_path": None, "progress": progress})
    explainer = LMTExplainer(**base)
    t0 = time.perf_counter()
    explainer.fit(black_box, FitData(domain=env, trajectory_states=trajectory_states, env_name=env_name))
    return evaluate_repair(old_tree, explainer, runs, thr, time.perf_counter() - t0)


def tree_params_of(meta: Mapping[str, Any]) -> dict[str, Any]:
    """The tree-affecting LMT parameters recorded in a tree file's metadata (empty when it has none)."""
    params = meta.get("explainer_params") if isinstance(meta, Mapping) else None
    if not isinstance(params, Mapping):
        orig = meta.get("original_metadata") if isinstance(meta, Mapping) else None
        params = orig.get("explainer_params") if isinstance(orig, Mapping) else None
    if not isinstance(params, Mapping):
        return {}
    keep = (*TREE_AFFECTING_PARAMS, "clip_to_action_range", "feature_groups")
    return {k: params[k] for k in keep if k in params}


def prior_extra_states(meta: Mapping[str, Any], feature_names: Sequence[str]) -> np.ndarray:
    """The states an earlier repair added (``metadata["extra_states"]`` of a repaired tree), else none.

    A repaired tree carries them so that the next round adds to them instead of dropping them (Algorithm 2's
    data set only grows). A run's ``fitted/lmt.tree.json`` of a loaded repaired tree keeps them under
    ``original_metadata``.
    """
    n_f = len(feature_names)
    for where in (meta, meta.get("original_metadata") if isinstance(meta, Mapping) else None):
        if isinstance(where, Mapping) and where.get("extra_states") is not None:
            try:
                X = np.asarray(where["extra_states"], dtype=np.float64)
            except (TypeError, ValueError):
                X = np.zeros((0, 0))
            if X.ndim != 2 or X.shape[1] != n_f or not np.isfinite(X).all():
                raise RepairInputError(f"the old tree's metadata extra_states is not a finite (n, {n_f}) array "
                                       f"(shape {X.shape})")
            return X
    return np.zeros((0, n_f))


def format_repair(res: RepairResult, units: Sequence[str] | None = None) -> str:
    """Before/after tables: the runs' trajectory states, then the held-out test states."""
    eb, ea = res.episodes_before, res.episodes_after
    names = list(eb["outputs"])
    units = list(units) if units else [""] * len(names)
    lines = [f"repair from {len(res.runs)} run(s): {res.n_untrusted} of {eb['n_states']} step(s) untrusted at "
             f"{res.threshold_pct:g} % of the action range ({', '.join(sorted({r.verdict_source for r in res.runs}))}); "
             f"{res.n_added} training state(s) added ({res.explainer.extra_copies} per untrusted state, "
             f"radius {res.explainer.extra_radius:g})",
             f"on the run's {eb['n_states']} trajectory states: untrusted {100 * eb['untrusted_share']:.1f} % -> "
             f"{100 * ea['untrusted_share']:.1f} %",
             f"{'output':<14}{'MAE before':>22}{'MAE after':>22}{'held-out before':>18}{'held-out after':>17}",
             "-" * 93]
    for name, unit in zip(names, units):
        b, a = eb["outputs"][name], ea["outputs"][name]
        hb, ha = res.heldout_before["outputs"][name], res.heldout_after["outputs"][name]
        label = f"{name} ({unit})" if unit else name
        lines.append(f"{label:<14}{b['mae']:>11.4g} ({b['mae_pct']:5.2f} %){a['mae']:>11.4g} ({a['mae_pct']:5.2f} %)"
                     f"{hb['mae_pct']:>15.2f} %{ha['mae_pct']:>14.2f} %")
    lines.append(f"worst output on the run: {eb['worst_output']} {eb['outputs'][eb['worst_output']]['mae_pct']:.2f} % "
                 f"before, {ea['worst_output']} {ea['outputs'][ea['worst_output']]['mae_pct']:.2f} % after; "
                 f"held-out states: {res.heldout_after['n_test']}")
    lines += [f"note: {n}" for n in res.notes]
    return "\n".join(lines)
