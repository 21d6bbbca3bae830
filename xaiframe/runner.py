"""The runner: drive an agent in an environment and explain every step with every chosen method.

The black box keeps control; explainers run beside it, one after another on
the same state, each timed (wall-clock timestamps in ns since the epoch and a
monotonic latency). Every explanation is streamed to the run folder as it is
produced (format in :mod:`xaiframe.records`), so an interrupted run keeps
everything up to its last step.

Faults and how they end:

* an explainer that fails to fit is reported and left out; one that raises on
  a step, returns something that is not a usable explanation of its kind
  (``None``, a dict, the other kind, wrong names or shapes, NaN/inf, extras
  JSON cannot hold; :func:`xaiframe.explanation.explanation_problem`), writes
  into its input, or whose record the writer rejects gets an error record
  (``ok = 0`` and the message) for that step and the run goes on. Each
  explainer gets its own read-only copy of the state, so none can change the
  trajectory or the next explainer's input;
* the agent (black box) or the environment failing on a step stops the run
  with a ``ValueError`` naming the episode and step;
* a write to the run folder failing (disk full, file-size limit) stops the run
  with :class:`RunStorageError` (an ``OSError``); every file is closed and
  what was written before stays readable;
* an interrupt (Ctrl-C, SIGTERM through the CLI) closes the files and
  propagates; a SIGKILL loses at most the step in progress.

Trust (:mod:`xaiframe.trust`): after a surrogate method's timed explanation of
a step (``tags.surrogate``, e.g. the LMT), the runner compares the
surrogate's prediction with the agent's action at that state and records
the gap and the verdict (``trusted``, ``trust_reason``) in the same row.
With a ``fallback`` attribution method, every step on which a surrogate is
untrusted is also explained by the fallback (after the surrogate's timed
explanation, timed on its own; once per step even when several surrogates
are untrusted on it) and written to ``records/<surrogate>_fallback.csv``.

Faithfulness metrics (:mod:`xaiframe.faithfulness`; ``metrics="fast"`` by default): on every
``metrics_every``-th step of an episode (``step % metrics_every == 0``), *after* every method's
timed explanation of that step (so no latency includes them), the attributions of the attribution
methods that succeeded there are scored on the black box in one :func:`evaluate_state` call (the
same random draws for every method, seeded by ``step_seed(seed, x)``) and written to
``metrics.csv``, one row per method. Baseline: the mean of ``FitData.sample_background(2000,
np.random.default_rng(seed))`` - 2000 states drawn uniformly over the valid ranges with the run
seed, the draw of Kernel SHAP's default background (stored in ``run.json`` as
``metrics.baseline``); feature ranges ``state_high - state_low``, output ranges the action ranges.
``"full"`` also re-explains ``n_sensitivity`` perturbed states per method (max-sensitivity); an
explainer that raises there gets NaN for that metric at that step, with the reason in the row's
``error``, and the run goes on (an explainer that keeps state between calls sees these extra
calls; the built-in ones are seeded per state).

Steps and records: a step's records are written before its trajectory row, so
an interrupted step may leave records without a trajectory row. The summary
counts only records whose ``(episode, step)`` is in ``trajectory.csv``, so
``steps == n + errors`` for every fitted method, interrupted or not.

Fanned out (``backend``, :mod:`xaiframe.distributed.episodes`): the explainers are fitted here, once, and each
episode (:func:`_explain_episode`, the same code as in-process) runs as a task that keeps its rows in memory
(:class:`_MemorySink`); the driver writes them through the same writers (:class:`_FileSink`) when the episode
and every earlier one are done, in episode order, so the folder is that of an in-process run of the same seeds.
An interrupt then keeps the episodes written; an episode whose agent or environment fails keeps its rows up to
the failure and is listed in ``failed_episodes``, and the other episodes go on.

The run folder: ``out_dir`` must be empty or absent, unless ``overwrite=True``,
which first clears it - but only if it is an xaiframe run folder (``run.json``
of format ``xaiframe-run``); any other non-empty folder is refused and left
untouched. A run holds ``RUN/.lock`` (:mod:`xaiframe.run_lock`) while it
writes; a second run into the same folder is refused.
"""
from __future__ import annotations

import json
import warnings
import shutil
import sys
import time
import traceback
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import pandas as pd

from .blackbox import BlackBox, validate_states
from .environment import EnvSpec, XaiEnv
from .explainer import Explainer, FitData
from .explanation import _jsonable, explanation_problem
from .limits import MAX_EPISODES, MAX_FIT_EPISODES, MAX_SEED, MAX_STEPS, check_count
from .names import check_name
from .faithfulness import LEVELS as METRIC_LEVELS, FaithfulnessConfig, evaluate_state
from .records import (METRICS_FILE, RUN_FORMAT, RUN_FORMAT_VERSION, MetricsWriter, RecordWriter, RunFolderWarning,
                      TrajectoryWriter, fallback_path, read_fallbacks, read_metrics, read_run, write_json)
from .rollout import rollout_states
from .run_lock import LOCK_NAME, RunFolderBusyError, RunLock
from .summary import (FAITHFULNESS_METRICS, action_change, action_smoothness_summary, episode_fidelity,
                      faithfulness_summary, fallback_stats, metric_names, metrics_cost, records_in_trajectory,
                      summarize_method)
from .trust import DEFAULT_TRUST_THRESHOLD, assess, check_trust_threshold
from .validation import error_text

__all__ = ["run_explained", "compare", "summarize_run", "default_out_dir", "RunStorageError",
           "RunFolderNotEmptyError", "RunFolderBusyError", "AgentStepError"]

try:  # the record format's own list of explanation kinds
    from .records import KINDS
except ImportError:  # pragma: no cover - older records module
    KINDS = ("attribution", "counterfactual")


class RunStorageError(OSError):
    """Writing to the run folder failed (disk full, file-size limit, folder removed, ...); the run is stopped.

    ``errno`` and ``filename`` are those of the failed write; the message says
    where the run stopped and how many steps were written before.
    """

    def __init__(self, message: str, errno: int | None = None, filename: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.errno = errno
        self.filename = filename

    def __str__(self) -> str:
        return self.message


class RunFolderNotEmptyError(ValueError):
    """``out_dir`` holds files and ``overwrite`` was not given, or it is not a run folder that may be cleared."""


class AgentStepError(ValueError):
    """The agent (black box) or the environment failed on a step; the run is stopped."""


def _progress(total: int | None, enabled: bool, desc: str):
    from tqdm.auto import tqdm

    return tqdm(total=total, disable=not enabled, desc=desc, unit="step", file=sys.stderr, leave=False)




def _reason(exc: OSError) -> str:
    return exc.strerror or str(exc) or type(exc).__name__


def _storage_error(out: Path, exc: OSError, where: str, steps_done: int | None) -> RunStorageError:
    """The one error a failed write ends a run with; ``steps_done=None`` before the steps began."""
    if steps_done is None:
        kept = ""
    elif steps_done == 0:
        kept = "; no step had been written yet"
    else:
        kept = f"; the {steps_done} step{'s' if steps_done != 1 else ''} written before {'are' if steps_done != 1 else 'is'} kept"
    return RunStorageError(f"cannot write to run folder {out}: {_reason(exc)} ({where}){kept}",
                           errno=getattr(exc, "errno", None), filename=getattr(exc, "filename", None))


#: what a run folder may hold; ``overwrite`` removes these and nothing else
_RUN_FILES = {"run.json", "summary.json", "trajectory.csv", "report.html", "metrics.csv", "loop.csv"}
_RUN_SUBDIRS = {"records": (".csv",), "fitted": (".json", ".npz")}


def _is_run_folder(path: Path) -> bool:
    """True when ``path/run.json`` is a real file (not a link) holding a valid xaiframe run description."""
    from .records import load_run_json

    run_json = path / "run.json"
    if run_json.is_symlink() or not run_json.is_file():
        return False
    try:
        load_run_json(path)
    except (OSError, ValueError):
        return False
    return True


def _foreign_entries(path: Path) -> list[str]:
    """Entries of a run folder that xaiframe did not write (a user's notes, a link, another tool's files)."""
    foreign = []
    for p in sorted(path.iterdir()):
        if p.name == LOCK_NAME:
            continue
        if p.is_symlink():
            foreign.append(p.name)
        elif p.is_dir():
            allowed = _RUN_SUBDIRS.get(p.name)
            if allowed is None:
                foreign.append(p.name + "/")
                continue
            for q in sorted(p.iterdir()):
                if q.is_symlink() or not q.is_file() or q.suffix not in allowed:
                    foreign.append(f"{p.name}/{q.name}")
        elif not (p.name in _RUN_FILES or (p.name.startswith("episode-") and p.suffix == ".gif")):
            foreign.append(p.name)
    return foreign


def _open_run_folder(out: Path, overwrite: bool, say) -> RunLock:
    """Create/lock ``out``; refuse a non-empty folder unless ``overwrite`` and it is a run folder (then clear it)."""
    if out.exists() and not out.is_dir():
        raise RunFolderNotEmptyError(f"output folder {out} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunStorageError(f"cannot create run folder {out}: {_reason(exc)}", errno=exc.errno,
                              filename=exc.filename) from exc
    lock = RunLock(out, warn=say)
    try:
        lock.acquire()
    except OSError as exc:
        raise RunStorageError(f"cannot write to run folder {out}: {_reason(exc)} (creating {LOCK_NAME})",
                              errno=exc.errno, filename=exc.filename) from exc
    try:
        entries = sorted(p for p in out.iterdir() if p.name != LOCK_NAME)
        if entries:
            shown = ", ".join(p.name for p in entries[:3]) + (", ..." if len(entries) > 3 else "")
            if not overwrite:
                raise RunFolderNotEmptyError(
                    f"output folder {out} is not empty ({shown}); choose a new folder, or overwrite the run in it "
                    f"(--overwrite; overwrite=True in the library)")
            if not _is_run_folder(out):
                raise RunFolderNotEmptyError(
                    f"refusing to overwrite {out}: it is not an xaiframe run folder (no valid run.json of format "
                    f"{RUN_FORMAT!r}) and holds {shown}; nothing was deleted")
            foreign = _foreign_entries(out)
            if foreign:
                listed = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
                raise RunFolderNotEmptyError(
                    f"refusing to overwrite {out}: besides the run it holds files xaiframe did not write ({listed}); "
                    f"move them away first; nothing was deleted")
            say(f"overwriting the run in {out}")
            for p in entries:
                try:
                    if p.is_dir() and not p.is_symlink():
                        shutil.rmtree(p)
                    else:
                        p.unlink()
                except OSError as exc:
                    raise RunStorageError(f"cannot clear run folder {out}: {_reason(exc)} ({p.name})",
                                          errno=exc.errno, filename=exc.filename) from exc
    except BaseException:
        lock.release()
        raise
    return lock


def _safe_extras(explainer: Explainer) -> dict[str, Any]:
    """``summary_extras()`` if it is a dict JSON can hold, else ``{"summary_error": why}``."""
    try:
        extras = explainer.summary_extras()
    except Exception as exc:  # noqa: BLE001 - a failing plugin must not stop the comparison
        return {"summary_error": error_text(exc)}
    if not isinstance(extras, Mapping):
        return {"summary_error": f"summary_extras returned {type(extras).__name__}, not a dict"}
    try:
        json.dumps(_jsonable(dict(extras)), allow_nan=True)
    except (TypeError, ValueError) as exc:
        return {"summary_error": f"summary_extras cannot be written as JSON: {exc}"}
    return dict(extras)


def params_json(explainer: Any) -> dict[str, Any]:
    """An explainer's parameters for ``run.json``: each as its JSON value when JSON can hold it (numbers, strings,
    lists, dicts, None), else as its ``repr`` (a constraint object, a path object)."""
    out: dict[str, Any] = {}
    for k, v in explainer.get_params().items():
        try:
            value = _jsonable(v)
            json.dumps(value, allow_nan=False)
        except (TypeError, ValueError):
            value = repr(v)
        out[k] = value if not isinstance(v, Path) else str(v)
    return out


def _relative_to_run(value: Any, root: Path) -> Any:
    """``value`` with every str/Path inside the run folder made relative to it (POSIX form); recursive."""
    if isinstance(value, Mapping):
        return {k: _relative_to_run(v, root) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_relative_to_run(v, root) for v in value]
    if isinstance(value, (str, Path)) and str(value):
        p = Path(value)
        looks_like_path = isinstance(value, Path) or p.is_absolute() or "/" in str(value) or p.exists()
        if looks_like_path:
            try:
                resolved = p.resolve()
            except (OSError, RuntimeError):
                return str(value)
            if resolved == root or root in resolved.parents:
                return resolved.relative_to(root).as_posix()
        return str(value)
    return value


def _save_fitted(explainer: Explainer, name: str, out: Path, entry: dict[str, Any], say) -> None:
    """Call ``explainer.save_fitted(out/fitted/name)`` if it has one; store its params as ``reload_params``."""
    save = getattr(explainer, "save_fitted", None)
    if not callable(save):
        return
    folder = out / "fitted"
    try:
        folder.mkdir(exist_ok=True)
        params = save(folder / name)
        if params is not None:
            if not isinstance(params, Mapping):
                raise TypeError(f"save_fitted returned {type(params).__name__}, not a dict or None")
            params = _relative_to_run(dict(params), out.resolve())
            json.dumps(_jsonable(params), allow_nan=False)
            entry["reload_params"] = params
    except Exception as exc:  # noqa: BLE001 - saving is a convenience; the run goes on without it
        entry["save_fitted_error"] = error_text(exc)
        say(f"  warning: {name}: its fitted state could not be saved: {entry['save_fitted_error']}")
    finally:
        try:
            folder.rmdir()  # only succeeds when nothing was saved
        except OSError:
            pass


def _close_all(files: Iterable[Any], out: Path, quiet: bool, where: str, steps_done: int) -> None:
    """Close every writer; the first failure raises :class:`RunStorageError` unless ``quiet`` (all are closed)."""
    first: OSError | None = None
    for f in files:
        try:
            f.close()
        except OSError as exc:
            first = first or exc
        except Exception:  # noqa: BLE001 - a secondary error while closing must not hide the first
            pass
    if first is not None and not quiet:
        raise _storage_error(out, first, where, steps_done) from first


def default_out_dir(env_name: str) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{env_name}-{stamp}"


def summarize_run(run_dir: str | Path) -> dict[str, Any]:
    """Compute ``summary.json``'s content from a run folder's records (also for interrupted runs).

    Each method's entry has ``n`` (successful explanations), ``errors``,
    ``first_error`` (the fit error, else the first failed step's message,
    else ``None``) and ``failed`` (it failed to fit, or had no successful
    step while there were steps). Only records of steps in ``trajectory.csv``
    are counted, so ``steps == n + errors``; a records file that lost rows
    (cut or damaged) adds ``missing`` (those steps) and a ``RunFolderWarning``.
    Surrogate methods (``tags.surrogate``) get ``episode_fidelity``
    (:func:`xaiframe.summary.episode_fidelity`, from the records' gap columns, or
    for runs written before them from ``pred.*`` - ``action.*`` at the default
    threshold) and, when the run had a fallback, ``fallback``
    (:func:`xaiframe.summary.fallback_stats`). Attribution methods get ``action_smoothness``
    (from their records and the trajectory) and, when the run measured faithfulness,
    ``faithfulness`` (from ``metrics.csv`` only); the run gets ``metrics`` (level, every, measured
    steps, cost per measured step).
    """
    run_dir = Path(run_dir)
    meta, trajectory, records = read_run(run_dir)
    fallbacks = read_fallbacks(run_dir, meta)
    metrics_df = read_metrics(run_dir, meta)
    m_meta = meta.get("metrics") if isinstance(meta.get("metrics"), dict) else {}
    level = m_meta.get("level")
    if level not in METRIC_LEVELS:  # an older run, or metrics "none": a metrics.csv still says what it holds
        level = None if metrics_df is None else ("full" if "max_sensitivity" in metrics_df.columns else "fast")
    every = m_meta.get("every", 1)
    every = every if isinstance(every, int) and not isinstance(every, bool) and every >= 1 else 1
    if level is not None:
        metrics_df = (metrics_df if metrics_df is not None else
                      pd.DataFrame(columns=["episode", "step", "method", "n_evaluations", "seconds"]))
        metrics_df = records_in_trajectory(metrics_df, trajectory)
    threshold = float(meta.get("trust_threshold") or DEFAULT_TRUST_THRESHOLD)
    fb_meta = meta.get("fallback") if isinstance(meta.get("fallback"), dict) else None
    fit_info = meta.get("methods", {})
    live_meta = meta.get("live") if isinstance(meta.get("live"), dict) else None
    summary: dict[str, Any] = {
        "env": meta["env"],
        "agent": meta["agent"],
        "episodes": int(trajectory["episode"].nunique()) if len(trajectory) else 0,
        "steps": int(len(trajectory)),
        "control_period_s": float(meta["control_period_s"]),
        "finished": bool(meta.get("finished", False)),
        "trust_threshold": threshold,
        "methods": {},
    }
    names = list(meta["action_names"])
    if len(trajectory) and all(f"action.{n}" in trajectory for n in names):
        ac = action_change(trajectory["episode"].to_numpy(), trajectory[[f"action.{n}" for n in names]].to_numpy(),
                           np.asarray(meta["action_low"], dtype=np.float64),
                           np.asarray(meta["action_high"], dtype=np.float64))
        summary["action_change"] = {"mean_abs_change": ac["mean_abs_change"],
                                    "per_action": dict(zip(names, ac["per_action"]))}
    summary["metrics"] = {"level": "none", "every": every} if level is None else metrics_cost(metrics_df, level,
                                                                                              every)
    if meta.get("failed_episodes"):  # a fanned-out run's episodes that failed (the others are in the files)
        summary["failed_episodes"] = meta["failed_episodes"]
    if live_meta is not None:
        summary["live"] = {k: live_meta[k] for k in ("period_s", "speed", "nproc", "threads_per_worker",
                                                       "auto_budget_s", "submitted", "loop") if k in live_meta}
    for method, info in fit_info.items():
        if info.get("fit_error"):
            summary["methods"][method] = {"kind": info["kind"], "n": 0, "errors": 1, "fit_error": info["fit_error"],
                                          "first_error": info["fit_error"], "failed": True}
            continue
        entry = dict(info.get("extras", {}))
        # records of a step whose trajectory row was never written (the step in progress when the run stopped)
        # are left out, so that steps == n + errors for every method
        rec = records_in_trajectory(records[method], trajectory)
        deadline = float(meta["control_period_s"])  # a live run's deadline is its wall-clock loop period
        if live_meta is not None and isinstance(live_meta.get("period_s"), (int, float)) and live_meta["period_s"] > 0:
            deadline = float(live_meta["period_s"])
        entry.update(summarize_method(rec, info["kind"], meta["feature_names"], meta["action_names"],
                                      deadline, n_steps=len(trajectory)))
        entry["fit_time_s"] = info.get("fit_time_s")
        missing = len(trajectory) - int(entry.get("n", 0)) - int(entry.get("errors", 0))
        if live_meta is not None:  # a live run explains the steps its workers took: the others were skipped
            from .live.stats import live_method_stats  # only for live runs: no live import at start-up

            restarts = live_meta.get("workers", {}).get(method, {}).get("restarts", 0)
            entry["live"] = live_method_stats(rec, len(trajectory), float(live_meta.get("period_s") or
                                                                          meta["control_period_s"]),
                                              int(restarts) if isinstance(restarts, int) else 0)
            missing = 0
        if missing > 0:  # the runner writes a record for every step: rows are gone (a cut or damaged file)
            entry["missing"] = missing
            warnings.warn(RunFolderWarning(f"{run_dir}/records/{method}.csv: {missing} of {len(trajectory)} steps "
                                           f"in trajectory.csv have no record (the file was cut or damaged); "
                                           f"they are counted as 'missing'"), stacklevel=2)
        if info["kind"] == "attribution":
            entry["action_smoothness"] = action_smoothness_summary(
                rec, trajectory, meta["feature_names"], names, meta["action_low"], meta["action_high"])
            if level is not None:
                entry["faithfulness"] = faithfulness_summary(metrics_df[metrics_df["method"] == method], names,
                                                             level, every)
        if info.get("tags", {}).get("surrogate"):
            fid = episode_fidelity(rec, info["kind"], meta["action_names"], meta["action_low"], meta["action_high"],
                                   threshold)
            if fid is not None:
                entry["episode_fidelity"] = fid
            if fb_meta is not None and method in fb_meta.get("surrogates", []):
                fb_rec = fallbacks.get(method)
                entry["fallback"] = fallback_stats(
                    None if fb_rec is None else records_in_trajectory(fb_rec, trajectory), str(fb_meta["method"]),
                    len(trajectory), float(meta["control_period_s"]))
            elif fb_meta is not None and fb_meta.get("fit_error"):
                entry["fallback"] = {"method": str(fb_meta["method"]), "fit_error": fb_meta["fit_error"], "runs": 0}
        summary["methods"][method] = entry
    return summary


def run_explained(
    env: XaiEnv,
    black_box: BlackBox,
    explainers: Mapping[str, Explainer],
    out_dir: str | Path,
    *,
    episodes: int = 1,
    max_steps: int | None = None,
    seed: int = 0,
    fit_episodes: int = 5,
    env_name: str = "",
    agent_name: str = "",
    progress: bool = True,
    log=None,
    overwrite: bool = False,
    trust_threshold: float = DEFAULT_TRUST_THRESHOLD,
    fallback: str | Explainer | None = None,
    metrics: str | FaithfulnessConfig = "fast",
    metrics_every: int = 1,
    extra_meta: Mapping[str, Any] | None = None,
    episode_seeds: Iterable[int] | None = None,
    backend: Any = None,
) -> dict[str, Any]:
    """Fit ``explainers`` and run ``episodes`` seeded episodes, explaining every step; returns the summary.

    ``trust_threshold`` (a fraction of each action's range, in (0, 1]) is
    where a surrogate's gap to the agent makes a step untrusted
    (:mod:`xaiframe.trust`). ``fallback``: an attribution method that is not a
    surrogate, asked on every step a surrogate is untrusted on - the name of
    one of ``explainers`` (that fitted instance is reused) or an
    :class:`Explainer` (fitted at the start, recorded under its ``name``).

    ``metrics``: faithfulness and robustness of the attribution methods, measured on the black box
    after each measured step's timed explanations (module docstring; :mod:`xaiframe.faithfulness`)
    and streamed to ``metrics.csv``: ``"none"``, ``"fast"`` (correlation, infidelity, deletion: one
    black-box call per measured step), ``"full"`` (adds max-sensitivity: re-explains
    ``n_sensitivity`` perturbed states per method) or a :class:`FaithfulnessConfig` (its level and
    parameters). ``metrics_every`` (1 to ``MAX_STEPS``): measure steps ``0, k, 2k, ...`` of each
    episode. Both are stored in ``run.json`` (``metrics``). ``extra_meta``: more JSON-able top-level
    fields for ``run.json`` (e.g. ``own_agent``: how an environment built by :func:`xaiframe.from_gym`
    is rebuilt); a key clashing with the runner's own fields is a ``ValueError``.

    Episode ``i`` starts from ``env.reset(seed=seed + i)``, or with
    ``episode_seeds`` (distinct seeds, one episode each, replacing
    ``episodes``; stored in ``run.json`` as ``episode_seeds``) from
    ``env.reset(seed=episode_seeds[i])``; the explainers are fitted on states
    sampled from ``env`` plus the agent's states over ``fit_episodes`` other
    episodes (seeds ``seed + 100000 + j``), and ``seed`` also seeds the metrics.

    ``backend``: an open :mod:`xaiframe.distributed` backend; the explainers are fitted here once and the
    episodes run as its tasks (:mod:`xaiframe.distributed.episodes`), each written whole when it and every
    earlier episode are done, in episode order, into the same files. An episode whose agent or environment
    fails (or whose task is lost after its retry) is listed in ``run.json``'s ``failed_episodes`` (and the
    summary's), its rows before the failure are kept, and the other episodes go on. ``None`` (the default):
    in-process, every row streamed as it is produced.
    ``explainers`` keys become file names and must match
    :data:`xaiframe.names.NAME_PATTERN`. ``out_dir`` must be empty or absent
    unless ``overwrite`` (see the module docstring). Raises ``ValueError``
    for bad arguments before any work, :class:`RunFolderBusyError` /
    :class:`RunFolderNotEmptyError` (both ``ValueError``) for a folder that
    cannot be used, :class:`AgentStepError` (``ValueError``) when the agent or
    environment fails on a step, and :class:`RunStorageError` (``OSError``)
    when a write to the run folder fails.
    """
    # ------------------------------------------------------------ arguments, before any work
    episodes = check_count(episodes, "episodes", 1, MAX_EPISODES)
    if episode_seeds is not None:
        episode_seeds = check_episode_seeds(episode_seeds)
        if episodes not in (1, len(episode_seeds)):
            raise ValueError(f"give episodes or episode_seeds, not both (episodes={episodes}, "
                             f"{len(episode_seeds)} episode seeds)")
        episodes = len(episode_seeds)
    if max_steps is not None:
        max_steps = check_count(max_steps, "max_steps", 1, MAX_STEPS)
    fit_episodes = check_count(fit_episodes, "fit_episodes", 0, MAX_FIT_EPISODES)
    seed = check_count(seed, "seed", 0, MAX_SEED)
    if not isinstance(black_box, BlackBox):
        raise TypeError(f"black_box must be an xaiframe BlackBox, got {type(black_box).__name__}")
    if not isinstance(explainers, Mapping):
        raise TypeError(f"explainers must be a mapping name -> explainer, got {type(explainers).__name__}")
    for name, e in explainers.items():
        if isinstance(e, type) or not isinstance(e, Explainer):
            raise TypeError(f"explainer {name!r} must be an xaiframe Explainer instance, got "
                            f"{e.__name__ + ' (a class: call it)' if isinstance(e, type) else type(e).__name__}")
    missing = [a for a in ("reset", "step", "feature_names", "action_names", "control_period_s", "unscale_action")
               if not hasattr(env, a)]
    if missing:
        raise TypeError(f"env must be an xaiframe XaiEnv (a gymnasium Env with names and scaling), got "
                        f"{type(env).__name__} without {', '.join(missing)}")
    for name, explainer in explainers.items():
        check_name(name, "explainer name")
        kind = getattr(getattr(explainer, "tags", None), "kind", None)
        if kind not in KINDS:  # the record format depends on it: refuse before any work
            raise ValueError(f"explainer {name!r} has kind {kind!r}; an explainer's tags.kind must be one of "
                             f"{', '.join(KINDS)}")
    trust_threshold = check_trust_threshold(trust_threshold)
    metrics_config, metrics_every = check_metrics(metrics, metrics_every)
    fallback_name, fallback_explainer = _check_fallback(fallback, explainers)
    _check_extra_meta(extra_meta)
    if tuple(env.feature_names) != black_box.feature_names or tuple(env.action_names) != black_box.output_names:
        raise ValueError(f"the environment's features/actions {tuple(env.feature_names)}/{tuple(env.action_names)} "
                         f"are not the black box's {black_box.feature_names}/{black_box.output_names}")
    out = Path(out_dir)
    say = log or (lambda msg: print(msg, file=sys.stderr))
    if not env_name:
        from .plugins import environment_name_of

        env_name = environment_name_of(env) or type(env).__name__
    agent_name = agent_name or black_box.name

    lock = _open_run_folder(out, overwrite, say)
    try:
        return _run(env, black_box, explainers, out, episodes=episodes, max_steps=max_steps, seed=seed,
                    fit_episodes=fit_episodes, env_name=env_name, agent_name=agent_name, progress=progress,
                    say=say, debug_tracebacks=log is None and "--debug" in sys.argv, trust_threshold=trust_threshold,
                    fallback_name=fallback_name, fallback_explainer=fallback_explainer,
                    metrics_config=metrics_config, metrics_every=metrics_every, extra_meta=extra_meta,
                    episode_seeds=episode_seeds, backend=backend)
    finally:
        lock.release()


#: metric levels ``run_explained(metrics=...)`` and ``xaiframe compare --metrics`` accept
METRICS_CHOICES = ("none",) + tuple(METRIC_LEVELS)
#: states whose mean is the metrics' baseline (the draw of Kernel SHAP's default background)
BASELINE_STATES = 2000


#: run.json fields the runner writes itself; ``extra_meta`` may not use them
_OWN_META_KEYS = frozenset({"format", "format_version", "env", "agent", "seed", "control_period_s", "feature_names",
                            "feature_units", "action_names", "action_units", "state_low", "state_high",
                            "action_low", "action_high", "started_at", "finished", "finished_at", "trust_threshold",
                            "methods", "episodes_requested", "max_steps", "fit_episodes", "metrics", "fallback",
                            "live", "episode_seeds", "backend", "failed_episodes"})


def _check_extra_meta(extra_meta: Any) -> None:
    """``extra_meta`` is ``None`` or a mapping of new string keys to JSON-able values; ``ValueError`` otherwise."""
    if extra_meta is None:
        return
    if not isinstance(extra_meta, Mapping):
        raise TypeError(f"extra_meta must be a mapping, got {type(extra_meta).__name__}")
    for key, value in extra_meta.items():
        if not isinstance(key, str) or key in _OWN_META_KEYS:
            raise ValueError(f"extra_meta key {key!r} is not allowed (run.json's own fields: "
                             f"{', '.join(sorted(_OWN_META_KEYS))})")
        try:
            json.dumps(_jsonable(value), allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"extra_meta[{key!r}] cannot be written as JSON: {exc}") from None


def check_episode_seeds(seeds: Any) -> list[int]:
    """``seeds`` as a list of distinct episode seeds, 1 to ``MAX_EPISODES`` of them, each 0 to ``MAX_SEED``;
    ``ValueError`` naming the problem (checked before any work)."""
    if isinstance(seeds, (str, bytes)) or not isinstance(seeds, Iterable):
        raise TypeError(f"episode_seeds must be a list of integers, got {type(seeds).__name__}")
    out = [check_count(v, "episode seed", 0, MAX_SEED) for v in seeds]
    if not 1 <= len(out) <= MAX_EPISODES:
        raise ValueError(f"episode_seeds must hold 1 to {MAX_EPISODES:,} seeds, got {len(out):,}")
    seen: set[int] = set()
    for v in out:
        if v in seen:
            raise ValueError(f"episode seed {v} is given twice: each seed is one episode")
        seen.add(v)
    return out


def check_metrics(metrics: Any, every: Any) -> tuple[FaithfulnessConfig | None, int]:
    """``(config or None for "none", every)`` checked before any work; ``ValueError`` naming the argument."""
    if isinstance(metrics, FaithfulnessConfig):
        config: FaithfulnessConfig | None = metrics
    elif isinstance(metrics, str) and metrics in METRICS_CHOICES:
        config = None if metrics == "none" else FaithfulnessConfig(level=metrics)
    else:
        raise ValueError(f"metrics must be one of {', '.join(METRICS_CHOICES)} (or a FaithfulnessConfig), got "
                         f"{metrics!r}")
    return config, check_count(every, "metrics_every", 1, MAX_STEPS)


class _Sensitivity:
    """``state -> attributions`` of a fitted explainer for max-sensitivity; the first failure is kept, then NaN.

    Every problem (the explainer raising, returning no attribution explanation, wrong shape, NaN) is
    turned into NaN attributions and ``error``, so :func:`evaluate_state` never stops on it and the
    runner sets that method's max-sensitivity at the step to NaN.
    """

    def __init__(self, name: str, explainer: Explainer, shape: tuple[int, int]) -> None:
        self.name, self.explainer, self.shape = name, explainer, shape
        self.error = ""

    def __call__(self, y: np.ndarray) -> np.ndarray:
        if self.error:
            return np.full(self.shape, np.nan)
        try:
            a = np.asarray(self.explainer.explain(y).attributions, dtype=np.float64)
            if a.shape != self.shape or not np.all(np.isfinite(a)):
                raise ValueError(f"attributions of shape {a.shape} (expected {self.shape}) or not finite")
        except Exception as exc:  # noqa: BLE001 - a failing re-explanation makes the metric NaN, never stops the run
            self.error = f"max_sensitivity: {self.name} failed to re-explain a perturbed state: {error_text(exc)}"
            return np.full(self.shape, np.nan)
        return a


def _is_surrogate(explainer: Any) -> bool:
    return bool(getattr(getattr(explainer, "tags", None), "surrogate", False))


def _check_fallback(fallback: Any, explainers: Mapping[str, Explainer]) -> tuple[str | None, Explainer | None]:
    """``(name, instance)`` of the fallback, checked before any work; ``(None, None)`` without one."""
    if fallback is None:
        return None, None
    if isinstance(fallback, str):
        if fallback not in explainers:
            raise ValueError(f"fallback {fallback!r} is not one of the explainers ({', '.join(explainers)}); pass "
                             f"the fallback explainer itself to fit it for the fallback only")
        name, explainer = fallback, explainers[fallback]
    elif isinstance(fallback, Explainer):
        name = getattr(fallback, "name", "")
        check_name(name, "fallback explainer name")
        explainer = fallback
    else:
        raise TypeError(f"fallback must be None, an explainer name or an Explainer, got {type(fallback).__name__}")
    tags = getattr(explainer, "tags", None)
    if getattr(tags, "kind", None) != "attribution":
        raise ValueError(f"fallback {name!r} gives {getattr(tags, 'kind', None)} explanations; the fallback must be "
                         f"an attribution method (e.g. shap_kernel)")
    if _is_surrogate(explainer):
        raise ValueError(f"fallback {name!r} is itself a surrogate (tags.surrogate): it would need the same trust "
                         f"check; choose a method that explains the agent directly (e.g. shap_kernel)")
    if name in explainers and explainers[name] is not explainer:
        raise ValueError(f"fallback explainer {name!r} is another instance than the explainer {name!r} of the "
                         f"comparison; pass the name {name!r} to reuse that one")
    surrogates = [n for n, e in explainers.items() if _is_surrogate(e)]
    if not surrogates:
        raise ValueError(f"fallback {name!r} was given, but no explainer of the comparison is a surrogate (e.g. lmt, "
                         f"cfe): there is no untrusted step to fall back on")
    for n in surrogates:
        if f"{n}_fallback" in explainers:
            raise ValueError(f"explainer name {n}_fallback clashes with the fallback records of {n!r} "
                             f"(records/{n}_fallback.csv); rename it")
    return name, explainer


def base_run_meta(domain: Any, *, env_name: str, agent_name: str, seed: int, control_period_s: float,
                  trust_threshold: float) -> dict[str, Any]:
    """``run.json``'s common part (format, names, units, bounds, timing, trust) for ``domain``; ``methods`` empty.

    The offline runner and a live session (:mod:`xaiframe.live`) both start from it.
    """
    nf, na = len(domain.feature_names), len(domain.action_names)
    return {
        "format": RUN_FORMAT,
        "format_version": RUN_FORMAT_VERSION,
        "env": env_name,
        "agent": agent_name,
        "seed": int(seed),
        "control_period_s": float(control_period_s),
        "feature_names": list(domain.feature_names),
        "feature_units": list(getattr(domain, "feature_units", None) or ("",) * nf),
        "action_names": list(domain.action_names),
        "action_units": list(getattr(domain, "action_units", None) or ("",) * na),
        "state_low": np.asarray(domain.state_low).tolist(),
        "state_high": np.asarray(domain.state_high).tolist(),
        "action_low": np.asarray(domain.action_low).tolist(),
        "action_high": np.asarray(domain.action_high).tolist(),
        "started_at": datetime.now(timezone.utc).isoformat(),
        "finished": False,
        "trust_threshold": float(trust_threshold),
        "methods": {},
    }


@dataclass
class _EpisodeSetup:
    """What explaining one episode needs, made once by the driver after fitting (picklable: a fanned-out run
    ships it to its workers once, :mod:`xaiframe.distributed.episodes`)."""

    env: Any
    black_box: BlackBox
    fitted: dict[str, Explainer]
    kinds: dict[str, str]
    surrogates: frozenset[str]
    fallback_name: str | None
    fallback: Explainer | None
    fallback_for: frozenset[str]  # the surrogates whose untrusted steps the fallback explains
    trust_threshold: float
    max_steps: int | None
    seed: int
    metrics_config: FaithfulnessConfig | None
    metrics_every: int
    metric_columns: tuple[str, ...]
    baseline: np.ndarray | None
    feature_range: np.ndarray | None
    output_range: np.ndarray | None


def _emit_record(write, args: tuple, expl: Any, err: str, trust: dict[str, Any]) -> None:
    """One record through ``write`` (a writer's ``write`` or a formatter); a row the writer refuses before writing
    it (``ValueError``/``TypeError``) becomes an error row naming why."""
    try:
        write(*args, expl, err, **trust)
    except (ValueError, TypeError) as exc:
        reason = {"trust_reason": trust["trust_reason"]} if trust.get("trust_reason") else {}
        write(*args, None, f"record could not be written: {error_text(exc)}", **reason)


class _FileSink:
    """The run folder's writers, as :func:`_explain_episode` writes to them: rows streamed as they come
    (in-process) or a finished episode's rows replayed in order (fanned out); a failed write ends the run with
    :class:`RunStorageError`."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.traj: TrajectoryWriter | None = None
        self.writers: dict[str, RecordWriter] = {}
        self.fallbacks: dict[str, RecordWriter] = {}
        self.metrics_writer: MetricsWriter | None = None
        self.bar: Any = None
        self.steps_done = 0
        self.untrusted_steps = 0

    def _failed(self, exc: OSError, ep: int, step: int, what: str = "") -> RunStorageError:
        return _storage_error(self.out, exc, f"at episode {ep}, step {step}{what}", self.steps_done)

    def _writer(self, name: str, fallback: bool) -> RecordWriter:
        return self.fallbacks[name] if fallback else self.writers[name]

    def record(self, name: str, fallback: bool, args: tuple, expl: Any, err: str, trust: dict[str, Any]) -> None:
        try:
            _emit_record(self._writer(name, fallback).write, args, expl, err, trust)
        except OSError as exc:
            raise self._failed(exc, args[0], args[1]) from exc

    def record_text(self, name: str, fallback: bool, ep: int, step: int, text: str) -> None:
        """A row another process formatted (:class:`_MemorySink`)."""
        try:
            self._writer(name, fallback).write_text(text)
        except OSError as exc:
            raise self._failed(exc, ep, step) from exc

    def metrics(self, *args: Any) -> None:
        try:
            self.metrics_writer.write(*args)
        except OSError as exc:
            raise self._failed(exc, args[0], args[1], f" ({METRICS_FILE})") from exc

    def step(self, ep: int, step: int, sim_time: float, reward: float, x: np.ndarray, action: np.ndarray,
             untrusted: bool) -> None:
        try:
            self.traj.write(ep, step, sim_time, reward, x, action)
        except OSError as exc:
            raise self._failed(exc, ep, step) from exc
        self.steps_done += 1
        if untrusted:
            self.untrusted_steps += 1
            self.bar.set_postfix_str(f"untrusted steps {self.untrusted_steps}", refresh=False)
        self.bar.update(1)


class _MemorySink:
    """One episode's rows kept in memory in the order they were made (a fanned-out episode, in its worker):
    records as the CSV text their writers would write, metrics and trajectory rows as the writers' arguments.
    :meth:`replay` writes them through a :class:`_FileSink` - the same bytes, in the same order, as in-process."""

    def __init__(self, setup: _EpisodeSetup) -> None:
        features, outputs = setup.black_box.feature_names, setup.black_box.output_names
        self.formatters = {(n, False): RecordWriter(None, n, setup.kinds[n], features, outputs,
                                                    surrogate=n in setup.surrogates) for n in setup.fitted}
        for n in setup.fallback_for:
            self.formatters[(n, True)] = RecordWriter(None, str(setup.fallback_name), "attribution", features,
                                                      outputs, fallback_for=n)
        self.events: list[tuple] = []
        self.steps_done = 0

    def record(self, name: str, fallback: bool, args: tuple, expl: Any, err: str, trust: dict[str, Any]) -> None:
        fmt = self.formatters[(name, fallback)]

        def write(*a: Any, **k: Any) -> None:
            self.events.append(("record", name, fallback, int(args[0]), int(args[1]), fmt.format_row(*a, **k)))

        _emit_record(write, args, expl, err, trust)

    def metrics(self, *args: Any) -> None:
        self.events.append(("metrics", args))

    def step(self, *args: Any, untrusted: bool) -> None:
        self.events.append(("step", args, untrusted))
        self.steps_done += 1

    @staticmethod
    def replay(events: list[tuple], sink: _FileSink) -> None:
        for ev in events:
            if ev[0] == "record":
                sink.record_text(*ev[1:])
            elif ev[0] == "metrics":
                sink.metrics(*ev[1])
            else:
                sink.step(*ev[1], untrusted=ev[2])


def _explain_episode(s: _EpisodeSetup, ep: int, reset_seed: int, sink: _FileSink | _MemorySink) -> None:
    """Run episode ``ep`` from ``env.reset(seed=reset_seed)``, explaining every step with every fitted method;
    every row goes to ``sink`` as it is made (a step's records before its trajectory row).

    The agent or the environment failing raises :class:`AgentStepError`; the rows before are in ``sink``.
    """
    env, black_box, fitted, kinds = s.env, s.black_box, s.fitted, s.kinds
    features, outputs = black_box.feature_names, black_box.output_names
    a_low, a_high = np.asarray(env.action_low, dtype=np.float64), np.asarray(env.action_high, dtype=np.float64)
    to_csv = {v: k for k, v in FAITHFULNESS_METRICS.items()}  # summary name -> faithfulness module name

    def explain_timed(name: str, explainer: Explainer, kind: str, x: np.ndarray) -> tuple[Any, str, int, int,
                                                                                          float]:
        """One explanation of ``x`` on its own read-only copy: ``(expl, err, wall0, wall1, latency_s)``."""
        xi = x.copy()  # each explainer its own read-only copy: none can change the trajectory
        xi.setflags(write=False)  # or the next explainer's input
        wall0 = time.time_ns()
        t0 = time.perf_counter_ns()
        try:
            expl = explainer.explain(xi)
            err = ""
        except Exception as exc:  # noqa: BLE001
            expl, err = None, error_text(exc)
        t1 = time.perf_counter_ns()
        wall1 = time.time_ns()
        if not err:
            try:
                problem = explanation_problem(expl, kind, features, outputs)
            except Exception as exc:  # noqa: BLE001 - what breaks the check is no explanation
                problem = f"explanation could not be checked: {error_text(exc)}"
            if problem:
                expl, err = None, f"{name}: {problem}"
        return expl, err, wall0, wall1, (t1 - t0) * 1e-9

    def measure(step: int, x: np.ndarray, explained: dict[str, Any]) -> None:
        """The step's faithfulness metrics, after its timed explanations, one metrics.csv row per method."""
        attrs = {n: np.asarray(e.attributions, dtype=np.float64) for n, e in explained.items()}
        sens = ({n: _Sensitivity(n, fitted[n], a.shape) for n, a in attrs.items()}
                if s.metrics_config.level == "full" else {})
        n0 = black_box.n_evaluations
        t0 = time.perf_counter()
        result, failure = None, ""
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN draws of a failed re-explanation
                result = evaluate_state(black_box, x, attrs, s.baseline, s.feature_range,
                                        output_range=s.output_range, config=s.metrics_config,
                                        random_state=s.seed, explainers=sens or None)
        except Exception as exc:  # noqa: BLE001 - the metrics are a measurement beside the run, never its end
            failure = f"metrics could not be computed: {error_text(exc)}"
        seconds = time.perf_counter() - t0
        n_eval = black_box.n_evaluations - n0
        nan = float("nan")
        for n in attrs:
            values: dict[str, Any] = {}
            err = failure
            if result is not None:
                got = result.methods[n]
                values = {m: got[to_csv[m]] for m in s.metric_columns if to_csv[m] in got}
                if n in sens and sens[n].error:
                    err = sens[n].error
                    values["max_sensitivity"] = {"per_output": [nan] * attrs[n].shape[0], "combined": nan}
            t_sens = result.seconds_sensitivity.get(n, nan) if result is not None else nan
            sink.metrics(ep, step, n, values, n_eval, seconds, t_sens, err)

    step = 0
    try:
        obs, _ = env.reset(seed=reset_seed)
    except Exception as exc:  # noqa: BLE001
        raise AgentStepError(f"the environment failed to reset for episode {ep}: {error_text(exc)}"
                             f"; the run is stopped") from exc
    done = False
    while not done and (s.max_steps is None or step < s.max_steps):
        try:
            x = validate_states(obs, features, what="observation")
            if x.shape[0] != 1:
                raise ValueError(f"observation has shape {np.shape(obs)}, expected ({len(features)},)")
            x = x[0].copy()  # the runner's own copy: read-only below
            action = black_box(x[None, :])[0]
        except Exception as exc:  # noqa: BLE001 - the agent keeps control; no action, no run
            raise AgentStepError(f"the agent ({black_box.name}) failed at episode {ep}, step {step}: "
                                 f"{error_text(exc)}; the run is stopped, the {sink.steps_done} steps "
                                 f"before are kept") from exc
        x.setflags(write=False)
        action.setflags(write=False)
        sim_time = step * env.control_period_s
        row = (ep, step, sim_time)
        fallback_result = None  # asked once per step, shared by the surrogates untrusted on it
        step_untrusted = False
        measured = s.metrics_config is not None and step % s.metrics_every == 0
        explained: dict[str, Any] = {}  # this step's successful attributions, for the metrics
        for name, explainer in fitted.items():
            expl, err, wall0, wall1, latency = explain_timed(name, explainer, kinds[name], x)
            args = (*row, wall0, wall1, latency, x, action)
            if name not in s.surrogates:
                sink.record(name, False, args, expl, err, {})
                if measured and not err and kinds[name] == "attribution":
                    explained[name] = expl
                continue
            # the gap to the agent: computed after the timed window, so it adds nothing to the latency
            verdict = None
            if not err:
                try:
                    verdict = assess(expl, action, a_low, a_high, outputs, s.trust_threshold)
                except Exception as exc:  # noqa: BLE001 - what cannot be checked is not trusted
                    expl, err = None, f"{name}: its gap to the agent could not be computed: {error_text(exc)}"
            sink.record(name, False, args, expl, err, {"assessment": verdict})
            if measured and not err and kinds[name] == "attribution":
                explained[name] = expl
            if verdict is None or verdict.trusted:
                continue
            step_untrusted = True
            if name in s.fallback_for:
                if fallback_result is None:
                    fallback_result = explain_timed(s.fallback_name, s.fallback, "attribution", x)
                f_expl, f_err, f_wall0, f_wall1, f_lat = fallback_result
                sink.record(name, True, (*row, f_wall0, f_wall1, f_lat, x, action), f_expl, f_err,
                            {"trust_reason": verdict.reason})
        if explained:  # after every timed explanation of the step: no latency includes the metrics
            measure(step, x, explained)
        try:
            obs, reward, terminated, truncated, _ = env.step(env.unscale_action(action).astype(np.float32))
        except Exception as exc:  # noqa: BLE001
            raise AgentStepError(f"the environment failed at episode {ep}, step {step}: "
                                 f"{error_text(exc)}; the run is stopped, the {sink.steps_done} steps "
                                 f"before are kept") from exc
        sink.step(ep, step, sim_time, float(reward), x, action, untrusted=step_untrusted)
        done = bool(terminated or truncated)
        step += 1


def _run(env: XaiEnv, black_box: BlackBox, explainers: Mapping[str, Explainer], out: Path, *, episodes: int,
         max_steps: int | None, seed: int, fit_episodes: int, env_name: str, agent_name: str, progress: bool,
         say, debug_tracebacks: bool, trust_threshold: float = DEFAULT_TRUST_THRESHOLD,
         fallback_name: str | None = None, fallback_explainer: Explainer | None = None,
         metrics_config: FaithfulnessConfig | None = None, metrics_every: int = 1,
         extra_meta: Mapping[str, Any] | None = None, episode_seeds: list[int] | None = None,
         backend: Any = None) -> dict[str, Any]:
    seeds = [seed + i for i in range(episodes)] if episode_seeds is None else list(episode_seeds)

    def save_meta(where: str, steps_done: int | None = None) -> None:
        try:
            write_json(out / "run.json", meta)
        except OSError as exc:
            raise _storage_error(out, exc, where, steps_done) from exc

    meta = base_run_meta(env, env_name=env_name, agent_name=agent_name, seed=seed,
                         control_period_s=float(env.control_period_s), trust_threshold=trust_threshold)
    meta.update({"episodes_requested": int(episodes), "max_steps": max_steps, "fit_episodes": int(fit_episodes),
                 "metrics": {"level": "none" if metrics_config is None else metrics_config.level,
                             "every": int(metrics_every)}})
    if metrics_config is not None:
        meta["metrics"].update({
            "seed": int(seed),
            "parameters": {k: v for k, v in vars(metrics_config).items() if k != "level"},
            "baseline_source": f"mean of {BASELINE_STATES} states of sample_states with the run seed (the draw of "
                               f"Kernel SHAP's default background)",
            "metrics": metric_names(metrics_config.level),
        })
    if episode_seeds is not None:
        meta["episode_seeds"] = [int(v) for v in seeds]
    if backend is not None:
        from .distributed.episodes import backend_meta

        meta["backend"] = backend_meta(backend)
    for key, value in (extra_meta or {}).items():
        meta[key] = _jsonable(value)
    if fallback_name is not None:
        meta["fallback"] = {"method": fallback_name, "in_comparison": fallback_name in explainers,
                            "surrogates": []}
    save_meta("writing run.json")
    try:
        (out / "records").mkdir(exist_ok=True)
    except OSError as exc:
        raise _storage_error(out, exc, "creating records/", None) from exc

    # The record files are created as soon as they can be (the trajectory first, each method's right after its
    # fit and before run.json lists it), so a run interrupted at any point, even while fitting, reads back.
    files: list[Any] = []
    writers: dict[str, RecordWriter] = {}
    sink = _FileSink(out)
    clean = False
    try:
        try:
            sink.traj = traj_writer = TrajectoryWriter(out / "trajectory.csv", env.feature_names, env.action_names)
        except OSError as exc:
            raise _storage_error(out, exc, "creating trajectory.csv", None) from exc
        files.append(traj_writer)

        # ------------------------------------------------------------ fitting
        say(f"collecting agent trajectories for fitting ({fit_episodes} episodes)")
        try:
            traj = rollout_states(env, black_box, fit_episodes, seed=seed + 100_000, max_steps=max_steps) \
                if fit_episodes else None
        except Exception as exc:  # noqa: BLE001 - the agent or environment is broken: say so, not a deep traceback
            raise AgentStepError(f"the agent ({black_box.name}) or environment failed while collecting the fit "
                                 f"trajectories: {error_text(exc)}") from exc
        data = FitData(domain=env, trajectory_states=traj, env_name=env_name)
        metrics_writer: MetricsWriter | None = None
        baseline = feature_range = output_range = None
        if metrics_config is not None:
            try:
                baseline = data.sample_background(BASELINE_STATES, np.random.default_rng(seed)).mean(axis=0)
            except Exception as exc:  # noqa: BLE001 - the environment cannot draw states: say so before the steps
                raise AgentStepError(f"the environment failed to draw the metrics' baseline states: "
                                     f"{error_text(exc)}") from exc
            meta["metrics"]["baseline"] = baseline.tolist()
            feature_range = np.asarray(env.state_high, dtype=np.float64) - np.asarray(env.state_low, dtype=np.float64)
            output_range = np.asarray(env.action_high, dtype=np.float64) - np.asarray(env.action_low,
                                                                                      dtype=np.float64)
            try:
                metrics_writer = MetricsWriter(out / METRICS_FILE, env.action_names,
                                               metric_names(metrics_config.level))
            except OSError as exc:
                raise _storage_error(out, exc, f"creating {METRICS_FILE}", None) from exc
            files.append(metrics_writer)
            save_meta("writing run.json")
        fitted: dict[str, Explainer] = {}
        kinds: dict[str, str] = {}
        for name, explainer in explainers.items():
            kind = explainer.tags.kind  # checked in run_explained
            entry: dict[str, Any] = {"kind": kind,
                                     "class": f"{type(explainer).__module__}.{type(explainer).__name__}"}
            say(f"fitting {name} ...")
            t0 = time.perf_counter()
            try:
                entry["tags"] = dict(vars(explainer.tags))
                entry["params"] = params_json(explainer)
                explainer.fit(black_box, data)
            except Exception as exc:  # noqa: BLE001 - a failing plugin must not stop the comparison
                entry["fit_error"] = error_text(exc)
                say(f"  {name} failed to fit and is left out: {entry['fit_error']}")
                if debug_tracebacks:
                    traceback.print_exc()
            else:
                entry["fit_time_s"] = time.perf_counter() - t0
                entry["extras"] = _safe_extras(explainer)
                _save_fitted(explainer, name, out, entry, say)
                try:
                    w = RecordWriter(out / "records" / f"{name}.csv", name, kind, env.feature_names,
                                     env.action_names, surrogate=_is_surrogate(explainer))
                except OSError as exc:
                    raise _storage_error(out, exc, f"creating records/{name}.csv", None) from exc
                files.append(w)
                writers[name] = w
                fitted[name] = explainer
                kinds[name] = kind
                say(f"  {name} fitted in {entry['fit_time_s']:.2f} s")
            meta["methods"][name] = entry
            save_meta(f"after fitting {name}")

        # ------------------------------------------------------------ the fallback (fitted once, like the others)
        fallback: Explainer | None = None
        fb_writers: dict[str, RecordWriter] = {}
        if fallback_name is not None:
            fb_entry = meta["fallback"]
            if fallback_name in explainers:
                fallback = fitted.get(fallback_name)
                if fallback is None:
                    fb_entry["fit_error"] = meta["methods"][fallback_name].get("fit_error") or "not fitted"
            else:
                fb_entry["class"] = f"{type(fallback_explainer).__module__}.{type(fallback_explainer).__name__}"
                say(f"fitting the fallback {fallback_name} ...")
                t0 = time.perf_counter()
                try:
                    fb_entry["params"] = params_json(fallback_explainer)
                    fallback_explainer.fit(black_box, data)
                except Exception as exc:  # noqa: BLE001 - no fallback, but the comparison goes on
                    fb_entry["fit_error"] = error_text(exc)
                    if debug_tracebacks:
                        traceback.print_exc()
                else:
                    fb_entry["fit_time_s"] = time.perf_counter() - t0
                    fallback = fallback_explainer
                    say(f"  {fallback_name} fitted in {fb_entry['fit_time_s']:.2f} s")
            if fallback is None:
                say(f"  warning: the fallback {fallback_name} failed to fit, so untrusted steps get no fallback: "
                    f"{fb_entry['fit_error']}")
            else:
                for name, explainer in fitted.items():
                    if not _is_surrogate(explainer):
                        continue
                    try:
                        fw = RecordWriter(fallback_path(out, name), fallback_name, "attribution", env.feature_names,
                                          env.action_names, fallback_for=name)
                    except OSError as exc:
                        raise _storage_error(out, exc, f"creating records/{name}_fallback.csv", None) from exc
                    files.append(fw)
                    fb_writers[name] = fw
                    fb_entry["surrogates"].append(name)
            save_meta("after fitting the fallback")
        setup = _EpisodeSetup(
            env=env, black_box=black_box, fitted=fitted, kinds=kinds,
            surrogates=frozenset(n for n, e in fitted.items() if _is_surrogate(e)), fallback_name=fallback_name,
            fallback=fallback, fallback_for=frozenset(fb_writers), trust_threshold=trust_threshold,
            max_steps=max_steps, seed=seed, metrics_config=metrics_config if metrics_writer is not None else None,
            metrics_every=metrics_every,
            metric_columns=tuple(metrics_writer.metrics) if metrics_writer is not None else (),
            baseline=baseline, feature_range=feature_range, output_range=output_range)
        sink.writers, sink.fallbacks, sink.metrics_writer = writers, fb_writers, metrics_writer

        # ------------------------------------------------------------ running
        per_episode = max_steps or getattr(getattr(env, "spec", None), "max_episode_steps", None)
        sink.bar = bar = _progress(len(seeds) * per_episode if per_episode else None, progress,
                                   f"explaining {env_name}")
        try:
            if backend is None:  # in-process: every row streamed as it is produced
                for ep, ep_seed in enumerate(seeds):
                    _explain_episode(setup, ep, ep_seed, sink)
            else:  # episodes as tasks of a backend (xaiframe.distributed); written whole, in episode order
                from .distributed.episodes import fan_out_episodes

                def failed(entry: dict[str, Any]) -> None:
                    meta["failed_episodes"].append(entry)
                    say(f"  episode {entry['episode']} (seed {entry['seed']}) failed: {entry['error']}")
                    save_meta("after a failed episode", sink.steps_done)

                meta["failed_episodes"] = []
                fan_out_episodes(backend, setup, seeds, sink, failed, meta["backend"])
        finally:
            bar.close()
        clean = True
    finally:
        # on the way out of an error, a secondary error while closing (a full disk) is suppressed
        steps_done = sink.steps_done
        _close_all(files, out, not clean, f"closing the record files after {steps_done} steps", steps_done)

    # extras that depend on the explanations made (e.g. a counterfactual explainer's validity) are final now
    for name, explainer in fitted.items():
        meta["methods"][name]["extras"] = _safe_extras(explainer)
    meta["finished"] = True
    meta["finished_at"] = datetime.now(timezone.utc).isoformat()
    save_meta("writing run.json at the end", steps_done)
    summary = summarize_run(out)
    try:
        write_json(out / "summary.json", summary)
    except OSError as exc:
        raise _storage_error(out, exc, "writing summary.json", steps_done) from exc
    return summary


def compare(
    env: str = "pendulum",
    explainers: Iterable[str] | None = None,
    *,
    params: Mapping[str, Mapping[str, Any]] | None = None,
    episodes: int = 1,
    max_steps: int | None = None,
    seed: int = 0,
    out_dir: str | Path | None = None,
    fit_episodes: int | None = None,
    progress: bool = True,
    log=None,
    overwrite: bool = False,
    trust_threshold: float = DEFAULT_TRUST_THRESHOLD,
    fallback: str | None = None,
    metrics: str | FaithfulnessConfig = "fast",
    metrics_every: int = 1,
    extra_meta: Mapping[str, Any] | None = None,
    episode_seeds: Iterable[int] | None = None,
    backend: Any = None,
) -> tuple[dict[str, Any], Path]:
    """Compare installed explainers on an installed environment and its shipped agent.

    ``trust_threshold``, ``fallback`` (an installed attribution method's
    name; built like the others, with ``params[fallback]`` when given, and
    reused when it is also in the comparison), ``metrics``, ``metrics_every``
    ``extra_meta``, ``episode_seeds`` and ``backend`` are those of :func:`run_explained`.

    ``explainers`` are plugin names (default: every installed explainer);
    ``params[name]`` are constructor keyword arguments, applied over the
    environment's own defaults for that explainer; explainers that take a
    ``random_state`` get ``seed`` unless one is given, so the whole comparison
    is reproducible from ``seed``. ``fit_episodes`` defaults to the
    environment's own (``EnvSpec.fit_episodes``). ``overwrite`` replaces a
    previous run in ``out_dir`` (see :func:`run_explained`). Returns
    ``(summary, run_dir)``.
    """
    from .plugins import explainers as installed, get_environment, get_explainer

    check_count(episodes, "episodes", 1, MAX_EPISODES)  # before loading anything
    if episode_seeds is not None:
        episode_seeds = check_episode_seeds(episode_seeds)
    if max_steps is not None:
        check_count(max_steps, "max_steps", 1, MAX_STEPS)
    if fit_episodes is not None:
        check_count(fit_episodes, "fit_episodes", 0, MAX_FIT_EPISODES)
    check_count(seed, "seed", 0, MAX_SEED)
    trust_threshold = check_trust_threshold(trust_threshold)
    check_metrics(metrics, metrics_every)
    if fallback is not None and not isinstance(fallback, str):
        raise TypeError(f"fallback must be an explainer name or None, got {type(fallback).__name__}")

    spec: EnvSpec = get_environment(env)
    names = list(explainers) if explainers is not None else sorted(installed())
    classes = {n: get_explainer(n) for n in names}  # unknown names fail before any work
    if fallback is not None and fallback not in classes:
        classes_all = {**classes, fallback: get_explainer(fallback)}
    else:
        classes_all = classes
    if spec.load_agent is None:
        raise ValueError(f"environment {spec.name!r} ships no agent")
    params = dict(params or {})
    unknown = set(params) - set(classes_all)
    if unknown:
        raise ValueError(f"parameters given for explainers not in the comparison: {', '.join(sorted(unknown))}")
    instances: dict[str, Explainer] = {}
    for n, cls in classes_all.items():
        kwargs = {**spec.explainer_defaults.get(n, {}), **params.get(n, {})}
        if "random_state" in cls._param_names():
            kwargs.setdefault("random_state", seed)  # a comparison is reproducible from its one seed
        try:
            instances[n] = cls(**kwargs)
        except TypeError as exc:
            raise ValueError(f"bad parameters for explainer {n!r}: {exc}") from None
    fallback_arg: str | Explainer | None = fallback
    if fallback is not None and fallback not in classes:
        fallback_arg = instances.pop(fallback)
    environment = spec.make_env()
    black_box = spec.load_agent()
    run_dir = Path(out_dir) if out_dir is not None else default_out_dir(spec.name)
    summary = run_explained(environment, black_box, instances, run_dir, episodes=episodes, max_steps=max_steps,
                            seed=seed, fit_episodes=spec.fit_episodes if fit_episodes is None else fit_episodes,
                            env_name=spec.name,
                            agent_name=spec.agent_description or black_box.name, progress=progress, log=log,
                            overwrite=overwrite, trust_threshold=trust_threshold, fallback=fallback_arg,
                            metrics=metrics, metrics_every=metrics_every, extra_meta=extra_meta,
                            episode_seeds=episode_seeds, backend=backend)
    return summary, run_dir
