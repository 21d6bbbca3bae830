"""The runner: drive an agent in an environment and explain every step with every chosen method.

The black box keeps control; explainers run beside it, one after another on
the same state, each timed (wall-clock timestamps in ns since the epoch and a
monotonic latency). Every explanation is streamed to the run folder as it is
produced (format in :mod:`xaiframe.run.records`), so an interrupted run keeps
everything up to its last step.

Faults and how they end:

* an explainer that fails to fit is reported and left out; one that raises on
  a step, returns something that is not a usable explanation of its kind
  (``None``, a dict, the other kind, wrong names or shapes, NaN/inf, extras
  JSON cannot hold; :func:`xaiframe.core.explanation.explanation_problem`), writes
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

Trust (:mod:`xaiframe.run.trust`): after a surrogate method's timed explanation of
a step (``tags.surrogate``, e.g. the LMT), the runner compares the
surrogate's prediction with the agent's action at that state and records
the gap and the verdict (``trusted``, ``trust_reason``) in the same row.
With a ``fallback`` attribution method, every step on which a surrogate is
untrusted is also explained by the fallback (after the surrogate's timed
explanation, timed on its own; once per step even when several surrogates
are untrusted on it) and written to ``records/<surrogate>_fallback.csv``.

Faithfulness metrics (:mod:`xaiframe.run.faithfulness`; ``metrics="fast"`` by default): on every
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

Fanned out (``backend``, :mod:`xaiframe.run.fanout`): the explainers are fitted here, once, and each
episode (:func:`explain_episode`, the same code as in-process) runs as a task that keeps its rows in memory
(:class:`MemorySink`); the driver writes them through the same writers (:class:`FileSink`) when the episode
and every earlier one are done, in episode order, so the folder is that of an in-process run of the same seeds.
An interrupt then keeps the episodes written; an episode whose agent or environment fails keeps its rows up to
the failure and is listed in ``failed_episodes``, and the other episodes go on.

The run folder: ``out_dir`` must be empty or absent, unless ``overwrite=True``,
which first clears it - but only if it is an xaiframe run folder (``run.json``
of format ``xaiframe-run``); any other non-empty folder is refused and left
untouched. A run holds ``RUN/.lock`` (:mod:`xaiframe.run.lock`) while it
writes; a second run into the same folder is refused.
"""
from __future__ import annotations

import sys
import time
import traceback
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from xaiframe.core.blackbox import BlackBox
from xaiframe.core.environment import EnvSpec, XaiEnv
from xaiframe.core.explainer import Explainer, FitData
from xaiframe.core.explanation import jsonable
from xaiframe.core.names import check_name
from xaiframe.core.rollout import rollout_states
from xaiframe.core.validation import error_text
from xaiframe.plugins import environment_name_of, get_environment, get_explainer
from xaiframe.plugins import explainers as installed_explainers
from xaiframe.run.config import (
    BASELINE_STATES,
    DEFAULT_FIT_EPISODES,
    RunConfig,
    check_fallback,
    is_surrogate,
    resolve_config,
)
from xaiframe.run.episode import AgentStepError, EpisodeSetup, FileSink, explain_episode
from xaiframe.run.fanout import backend_meta, fan_out_episodes
from xaiframe.run.fitted import params_json, safe_extras, save_fitted
from xaiframe.run.folder import (
    RunFolderNotEmptyError,
    RunStorageError,
    base_run_meta,
    close_all,
    default_out_dir,
    open_run_folder,
    storage_error,
)
from xaiframe.run.lock import RunFolderBusyError
from xaiframe.run.progress import progress_bar
from xaiframe.run.records import (
    KINDS,
    METRICS_FILE,
    MetricsWriter,
    RecordWriter,
    TrajectoryWriter,
    fallback_path,
    write_json,
)
from xaiframe.run.summarize import summarize_run
from xaiframe.run.summary import metric_names

__all__ = ["run_explained", "compare", "summarize_run", "default_out_dir", "RunStorageError",
           "RunFolderNotEmptyError", "RunFolderBusyError", "AgentStepError"]


def run_explained(env: XaiEnv, black_box: BlackBox, explainers: Mapping[str, Explainer], out_dir: str | Path,
                  config: RunConfig | None = None, *, env_name: str = "", agent_name: str = "",
                  log: Callable[[str], Any] | None = None, **options: Any) -> dict[str, Any]:
    """Fit ``explainers`` and run the configured episodes, explaining every step; returns the summary.

    ``config``: a :class:`~xaiframe.run.config.RunConfig` (its fields say what each option does), or its
    fields as keywords (``run_explained(env, bb, explainers, out, episodes=2, seed=7)``), not both.
    ``fit_episodes`` left to the mode is ``DEFAULT_FIT_EPISODES`` here.

    Trust (``trust_threshold``, :mod:`xaiframe.run.trust`): a surrogate's gap to the agent above it makes a
    step untrusted. ``fallback``: an attribution method that is not a surrogate, asked on every step a
    surrogate is untrusted on - the name of one of ``explainers`` (that fitted instance is reused) or an
    :class:`Explainer` (fitted at the start, recorded under its ``name``).

    ``metrics``: faithfulness and robustness of the attribution methods, measured on the black box after
    each measured step's timed explanations (module docstring; :mod:`xaiframe.run.faithfulness`) and
    streamed to ``metrics.csv``; both ``metrics`` and ``metrics_every`` are stored in ``run.json``.
    ``extra_meta`` (e.g. ``own_agent``: how an environment built by :func:`xaiframe.from_gym` is rebuilt)
    may not clash with the runner's own ``run.json`` fields.

    Episode ``i`` starts from ``env.reset(seed=seed + i)``, or from ``env.reset(seed=episode_seeds[i])``;
    the explainers are fitted on states sampled from ``env`` plus the agent's states over ``fit_episodes``
    other episodes (seeds ``seed + 100000 + j``), and ``seed`` also seeds the metrics.

    ``backend``: an open :mod:`xaiframe.distributed` backend; the explainers are fitted here once and the
    episodes run as its tasks (:mod:`xaiframe.run.fanout`), each written whole when it and every earlier
    episode are done, in episode order, into the same files. An episode whose agent or environment fails
    (or whose task is lost after its retry) is listed in ``run.json``'s ``failed_episodes`` (and the
    summary's), its rows before the failure are kept, and the other episodes go on. ``None`` (the
    default): in-process, every row streamed as it is produced.

    ``explainers`` keys become file names and must match :data:`xaiframe.core.names.NAME_PATTERN`.
    ``out_dir`` must be empty or absent unless ``overwrite`` (see the module docstring). Raises
    ``ValueError`` for bad arguments before any work, :class:`RunFolderBusyError` /
    :class:`RunFolderNotEmptyError` (both ``ValueError``) for a folder that cannot be used,
    :class:`AgentStepError` (``ValueError``) when the agent or environment fails on a step, and
    :class:`RunStorageError` (``OSError``) when a write to the run folder fails.
    """
    config = resolve_config(config, options, "run_explained")  # every option checked, before any work
    if not isinstance(black_box, BlackBox):
        raise TypeError(f"black_box must be an xaiframe BlackBox, got {type(black_box).__name__}")
    check_explainers(explainers)
    missing = [a for a in ("reset", "step", "feature_names", "action_names", "control_period_s", "unscale_action")
               if not hasattr(env, a)]
    if missing:
        raise TypeError(f"env must be an xaiframe XaiEnv (a gymnasium Env with names and scaling), got "
                        f"{type(env).__name__} without {', '.join(missing)}")
    fallback_name, fallback_explainer = check_fallback(config.fallback, explainers)
    if tuple(env.feature_names) != black_box.feature_names or tuple(env.action_names) != black_box.output_names:
        raise ValueError(f"the environment's features/actions {tuple(env.feature_names)}/{tuple(env.action_names)} "
                         f"are not the black box's {black_box.feature_names}/{black_box.output_names}")
    out = Path(out_dir)
    say = log or (lambda msg: print(msg, file=sys.stderr))
    run = _Run(env, black_box, out, config, env_name=env_name or environment_name_of(env) or type(env).__name__,
               agent_name=agent_name or black_box.name, say=say,
               debug_tracebacks=log is None and "--debug" in sys.argv)
    lock = open_run_folder(out, config.overwrite, say)
    try:
        return run.go(explainers, fallback_name, fallback_explainer)
    finally:
        lock.release()


def check_explainers(explainers: Any) -> None:
    """``explainers`` is a mapping of valid names to explainer instances of a known kind; else an error naming it."""
    if not isinstance(explainers, Mapping):
        raise TypeError(f"explainers must be a mapping name -> explainer, got {type(explainers).__name__}")
    for name, e in explainers.items():
        if isinstance(e, type) or not isinstance(e, Explainer):
            raise TypeError(f"explainer {name!r} must be an xaiframe Explainer instance, got "
                            f"{e.__name__ + ' (a class: call it)' if isinstance(e, type) else type(e).__name__}")
    for name, explainer in explainers.items():
        check_name(name, "explainer name")
        kind = getattr(getattr(explainer, "tags", None), "kind", None)
        if kind not in KINDS:  # the record format depends on it: refuse before any work
            raise ValueError(f"explainer {name!r} has kind {kind!r}; an explainer's tags.kind must be one of "
                             f"{', '.join(KINDS)}")


class _Run:
    """One offline run into its folder: ``run.json`` kept current, record files opened as soon as they can be."""

    def __init__(self, env: XaiEnv, black_box: BlackBox, out: Path, config: RunConfig, *, env_name: str,
                 agent_name: str, say: Callable[[str], Any], debug_tracebacks: bool) -> None:
        self.env, self.black_box, self.out, self.config, self.say = env, black_box, out, config, say
        self.env_name, self.debug_tracebacks = env_name, debug_tracebacks
        self.fit_episodes = DEFAULT_FIT_EPISODES if config.fit_episodes is None else config.fit_episodes
        self.metrics_config = config.faithfulness
        self.meta = base_run_meta(env, env_name=env_name, agent_name=agent_name, seed=config.seed,
                                  control_period_s=float(env.control_period_s),
                                  trust_threshold=config.trust_threshold)
        self.files: list[Any] = []
        self.sink = FileSink(out)

    def save_meta(self, where: str, steps_done: int | None = None) -> None:
        try:
            write_json(self.out / "run.json", self.meta)
        except OSError as exc:
            raise storage_error(self.out, exc, where, steps_done) from exc

    def create(self, make: Callable[[], Any], what: str) -> Any:
        """A record file opened by ``make()``, closed with the others at the end; a failure is a storage error."""
        try:
            f = make()
        except OSError as exc:
            raise storage_error(self.out, exc, f"creating {what}", None) from exc
        self.files.append(f)
        return f

    def go(self, explainers: Mapping[str, Explainer], fallback_name: str | None,
           fallback_explainer: Explainer | None) -> dict[str, Any]:
        self.start_meta(explainers, fallback_name)
        # The record files are created as soon as they can be (the trajectory first, each method's right after
        # its fit and before run.json lists it), so a run interrupted at any point, even while fitting, reads back.
        clean = False
        try:
            env = self.env
            self.sink.traj = self.create(
                lambda: TrajectoryWriter(self.out / "trajectory.csv", env.feature_names, env.action_names),
                "trajectory.csv")
            data = self.fit_data()
            metrics_writer, baseline, feature_range, output_range = self.prepare_metrics(data)
            writers, fitted, kinds = self.fit_methods(explainers, data)
            fallback, fb_writers = self.fit_fallback(explainers, fitted, fallback_name, fallback_explainer, data)
            setup = EpisodeSetup(
                env=env, black_box=self.black_box, fitted=fitted, kinds=kinds,
                surrogates=frozenset(n for n, e in fitted.items() if is_surrogate(e)), fallback_name=fallback_name,
                fallback=fallback, fallback_for=frozenset(fb_writers), trust_threshold=self.config.trust_threshold,
                max_steps=self.config.max_steps, seed=self.config.seed,
                metrics_config=self.metrics_config if metrics_writer is not None else None,
                metrics_every=self.config.metrics_every,
                metric_columns=tuple(metrics_writer.metrics) if metrics_writer is not None else (),
                baseline=baseline, feature_range=feature_range, output_range=output_range)
            self.sink.writers, self.sink.fallbacks, self.sink.metrics_writer = writers, fb_writers, metrics_writer
            self.explain_episodes(setup)
            clean = True
        finally:
            # on the way out of an error, a secondary error while closing (a full disk) is suppressed
            steps_done = self.sink.steps_done
            close_all(self.files, self.out, not clean, f"closing the record files after {steps_done} steps",
                      steps_done)
        return self.finish(fitted, steps_done)

    def start_meta(self, explainers: Mapping[str, Explainer], fallback_name: str | None) -> None:
        """``run.json`` before any work: the configuration, then the ``records/`` folder."""
        config, meta, mc = self.config, self.meta, self.metrics_config
        meta.update({"episodes_requested": config.n_episodes, "max_steps": config.max_steps,
                     "fit_episodes": int(self.fit_episodes),
                     "metrics": {"level": "none" if mc is None else mc.level, "every": int(config.metrics_every)}})
        if mc is not None:
            meta["metrics"].update({
                "seed": int(config.seed),
                "parameters": {k: v for k, v in vars(mc).items() if k != "level"},
                "baseline_source": f"mean of {BASELINE_STATES} states of sample_states with the run seed (the draw "
                                   f"of Kernel SHAP's default background)",
                "metrics": metric_names(mc.level),
            })
        if config.episode_seeds is not None:
            meta["episode_seeds"] = [int(v) for v in config.episode_seeds]
        if config.backend is not None:
            meta["backend"] = backend_meta(config.backend)
        for key, value in (config.extra_meta or {}).items():
            meta[key] = jsonable(value)
        if fallback_name is not None:
            meta["fallback"] = {"method": fallback_name, "in_comparison": fallback_name in explainers,
                                "surrogates": []}
        self.save_meta("writing run.json")
        try:
            (self.out / "records").mkdir(exist_ok=True)
        except OSError as exc:
            raise storage_error(self.out, exc, "creating records/", None) from exc

    def fit_data(self) -> FitData:
        """States to fit on: the environment's ranges plus the agent's own over ``fit_episodes`` episodes."""
        n = self.fit_episodes
        self.say(f"collecting agent trajectories for fitting ({n} episodes)")
        try:
            traj = rollout_states(self.env, self.black_box, n, seed=self.config.seed + 100_000,
                                  max_steps=self.config.max_steps) if n else None
        except Exception as exc:  # noqa: BLE001 - the agent or environment is broken: say so, not a deep traceback
            raise AgentStepError(f"the agent ({self.black_box.name}) or environment failed while collecting the fit "
                                 f"trajectories: {error_text(exc)}") from exc
        return FitData(domain=self.env, trajectory_states=traj, env_name=self.env_name)

    def prepare_metrics(self, data: FitData) -> tuple[MetricsWriter | None, Any, Any, Any]:
        """The metrics' writer, baseline and ranges (all ``None`` without metrics)."""
        if self.metrics_config is None:
            return None, None, None, None
        env = self.env
        try:
            baseline = data.sample_background(BASELINE_STATES, np.random.default_rng(self.config.seed)).mean(axis=0)
        except Exception as exc:  # noqa: BLE001 - the environment cannot draw states: say so before the steps
            raise AgentStepError(f"the environment failed to draw the metrics' baseline states: "
                                 f"{error_text(exc)}") from exc
        self.meta["metrics"]["baseline"] = baseline.tolist()
        feature_range = np.asarray(env.state_high, dtype=np.float64) - np.asarray(env.state_low, dtype=np.float64)
        output_range = np.asarray(env.action_high, dtype=np.float64) - np.asarray(env.action_low, dtype=np.float64)
        writer = self.create(lambda: MetricsWriter(self.out / METRICS_FILE, env.action_names,
                                                   metric_names(self.metrics_config.level)), METRICS_FILE)
        self.save_meta("writing run.json")
        return writer, baseline, feature_range, output_range

    def fit_methods(self, explainers: Mapping[str, Explainer], data: FitData
                    ) -> tuple[dict[str, RecordWriter], dict[str, Explainer], dict[str, str]]:
        """Fit every explainer; one that fails is reported and left out, the others go on."""
        writers: dict[str, RecordWriter] = {}
        fitted: dict[str, Explainer] = {}
        kinds: dict[str, str] = {}
        env = self.env
        for name, explainer in explainers.items():
            kind = explainer.tags.kind  # checked in run_explained
            entry: dict[str, Any] = {"kind": kind,
                                     "class": f"{type(explainer).__module__}.{type(explainer).__name__}"}
            self.say(f"fitting {name} ...")
            t0 = time.perf_counter()
            try:
                entry["tags"] = dict(vars(explainer.tags))
                entry["params"] = params_json(explainer)
                explainer.fit(self.black_box, data)
            except Exception as exc:  # noqa: BLE001 - a failing plugin must not stop the comparison
                entry["fit_error"] = error_text(exc)
                self.say(f"  {name} failed to fit and is left out: {entry['fit_error']}")
                if self.debug_tracebacks:
                    traceback.print_exc()
            else:
                entry["fit_time_s"] = time.perf_counter() - t0
                entry["extras"] = safe_extras(explainer)
                save_fitted(explainer, name, self.out, entry, self.say)
                writers[name] = self.create(
                    lambda: RecordWriter(self.out / "records" / f"{name}.csv", name, kind, env.feature_names,
                                         env.action_names, surrogate=is_surrogate(explainer)),
                    f"records/{name}.csv")
                fitted[name] = explainer
                kinds[name] = kind
                self.say(f"  {name} fitted in {entry['fit_time_s']:.2f} s")
            self.meta["methods"][name] = entry
            self.save_meta(f"after fitting {name}")
        return writers, fitted, kinds

    def fit_fallback(self, explainers: Mapping[str, Explainer], fitted: dict[str, Explainer],
                     fallback_name: str | None, fallback_explainer: Explainer | None, data: FitData
                     ) -> tuple[Explainer | None, dict[str, RecordWriter]]:
        """The fallback (fitted once, like the others, unless it is one of them) and its record files."""
        fb_writers: dict[str, RecordWriter] = {}
        if fallback_name is None:
            return None, fb_writers
        fallback: Explainer | None = None
        fb_entry = self.meta["fallback"]
        if fallback_name in explainers:
            fallback = fitted.get(fallback_name)
            if fallback is None:
                fb_entry["fit_error"] = self.meta["methods"][fallback_name].get("fit_error") or "not fitted"
        else:
            fb_entry["class"] = f"{type(fallback_explainer).__module__}.{type(fallback_explainer).__name__}"
            self.say(f"fitting the fallback {fallback_name} ...")
            t0 = time.perf_counter()
            try:
                fb_entry["params"] = params_json(fallback_explainer)
                fallback_explainer.fit(self.black_box, data)
            except Exception as exc:  # noqa: BLE001 - no fallback, but the comparison goes on
                fb_entry["fit_error"] = error_text(exc)
                if self.debug_tracebacks:
                    traceback.print_exc()
            else:
                fb_entry["fit_time_s"] = time.perf_counter() - t0
                fallback = fallback_explainer
                self.say(f"  {fallback_name} fitted in {fb_entry['fit_time_s']:.2f} s")
        if fallback is None:
            self.say(f"  warning: the fallback {fallback_name} failed to fit, so untrusted steps get no fallback: "
                     f"{fb_entry['fit_error']}")
        else:
            env = self.env
            for name, explainer in fitted.items():
                if not is_surrogate(explainer):
                    continue
                fb_writers[name] = self.create(
                    lambda: RecordWriter(fallback_path(self.out, name), fallback_name, "attribution",
                                         env.feature_names, env.action_names, fallback_for=name),
                    f"records/{name}_fallback.csv")
                fb_entry["surrogates"].append(name)
        self.save_meta("after fitting the fallback")
        return fallback, fb_writers

    def explain_episodes(self, setup: EpisodeSetup) -> None:
        """Every episode: in-process, each row streamed as produced; on a backend, each written whole, in order."""
        config, sink = self.config, self.sink
        seeds = config.reset_seeds
        per_episode = config.max_steps or getattr(getattr(self.env, "spec", None), "max_episode_steps", None)
        sink.bar = bar = progress_bar(len(seeds) * per_episode if per_episode else None, config.progress,
                                      f"explaining {self.env_name}")
        try:
            if config.backend is None:
                for ep, ep_seed in enumerate(seeds):
                    explain_episode(setup, ep, ep_seed, sink)
            else:
                def failed(entry: dict[str, Any]) -> None:
                    self.meta["failed_episodes"].append(entry)
                    self.say(f"  episode {entry['episode']} (seed {entry['seed']}) failed: {entry['error']}")
                    self.save_meta("after a failed episode", sink.steps_done)

                self.meta["failed_episodes"] = []
                fan_out_episodes(config, setup, sink, failed, self.meta["backend"])
        finally:
            bar.close()

    def finish(self, fitted: Mapping[str, Explainer], steps_done: int) -> dict[str, Any]:
        """``run.json`` marked finished, ``summary.json`` written; the summary returned."""
        # extras that depend on the explanations made (e.g. a counterfactual explainer's validity) are final now
        for name, explainer in fitted.items():
            self.meta["methods"][name]["extras"] = safe_extras(explainer)
        self.meta["finished"] = True
        self.meta["finished_at"] = datetime.now(timezone.utc).isoformat()
        self.save_meta("writing run.json at the end", steps_done)
        summary = summarize_run(self.out)
        try:
            write_json(self.out / "summary.json", summary)
        except OSError as exc:
            raise storage_error(self.out, exc, "writing summary.json", steps_done) from exc
        return summary


def compare(env: str = "pendulum", explainers: Iterable[str] | None = None, config: RunConfig | None = None, *,
            params: Mapping[str, Mapping[str, Any]] | None = None, out_dir: str | Path | None = None,
            log: Callable[[str], Any] | None = None, **options: Any) -> tuple[dict[str, Any], Path]:
    """Compare installed explainers on an installed environment and its shipped agent.

    ``config``: a :class:`~xaiframe.run.config.RunConfig`, or its fields as keywords, not both (those of
    :func:`run_explained`); ``fit_episodes`` left to the mode is the environment's own
    (``EnvSpec.fit_episodes``), and a ``fallback`` is an installed attribution method's name (built like
    the others, with ``params[fallback]`` when given, and reused when it is also in the comparison).

    ``explainers`` are plugin names (default: every installed explainer); ``params[name]`` are constructor
    keyword arguments, applied over the environment's own defaults for that explainer; explainers that
    take a ``random_state`` get ``seed`` unless one is given, so the whole comparison is reproducible from
    ``seed``. ``out_dir`` defaults to ``runs/ENV-TIMESTAMP``. Returns ``(summary, run_dir)``.
    """
    config = resolve_config(config, options, "compare")  # before loading anything
    fallback = config.fallback
    if fallback is not None and not isinstance(fallback, str):
        raise TypeError(f"fallback must be an explainer name or None, got {type(fallback).__name__}")
    spec: EnvSpec = get_environment(env)
    names = list(explainers) if explainers is not None else sorted(installed_explainers())
    extra = [fallback] if fallback is not None and fallback not in names else []
    instances = build_explainers(spec, names + extra, params, config.seed, where="comparison")  # names first
    if spec.load_agent is None:
        raise ValueError(f"environment {spec.name!r} ships no agent")
    if extra:
        config = config.replace(fallback=instances.pop(fallback))
    if config.fit_episodes is None:
        config = config.replace(fit_episodes=spec.fit_episodes)
    environment = spec.make_env()
    black_box = spec.load_agent()
    run_dir = Path(out_dir) if out_dir is not None else default_out_dir(spec.name)
    summary = run_explained(environment, black_box, instances, run_dir, config, env_name=spec.name,
                            agent_name=spec.agent_description or black_box.name, log=log)
    return summary, run_dir


def build_explainers(spec: EnvSpec, names: Iterable[str] | None, params: Mapping[str, Mapping[str, Any]] | None,
                     seed: int, where: str = "run") -> dict[str, Explainer]:
    """Installed explainers by name, as every mode builds them: the environment's defaults under ``params``,
    and ``random_state`` = ``seed`` for those that take one, so a run is reproducible from its one seed.

    ``names`` default to every installed explainer; an unknown or repeated name, parameters for an explainer
    not in ``names``, or parameters its constructor refuses are a ``ValueError`` (``where`` names the run in
    the message), before any work.
    """
    names = list(names) if names is not None else sorted(installed_explainers())
    if not names:
        raise ValueError("no explainers to run (none installed or none given)")
    if len(set(names)) != len(names):
        raise ValueError(f"explainers named twice: {', '.join(sorted({n for n in names if names.count(n) > 1}))}")
    classes = {n: get_explainer(n) for n in names}  # unknown names fail before any work
    params = dict(params or {})
    unknown = set(params) - set(classes)
    if unknown:
        raise ValueError(f"parameters given for explainers not in the {where}: {', '.join(sorted(unknown))}")
    out: dict[str, Explainer] = {}
    for n, cls in classes.items():
        kwargs = {**spec.defaults_for(n, cls), **dict(params.get(n, {}))}
        if "random_state" in cls.param_names():
            kwargs.setdefault("random_state", seed)
        try:
            out[n] = cls(**kwargs)
        except TypeError as exc:
            raise ValueError(f"bad parameters for explainer {n!r}: {exc}") from None
    return out
