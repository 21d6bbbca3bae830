"""One episode explained step by step: the agent acts, every method explains, the rows go to a sink.

The same code runs in-process (rows streamed to the run folder through :class:`FileSink`) and as a
backend task (rows kept in a :class:`MemorySink` and written by the driver, :mod:`xaiframe.run.fanout`)."""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from xaiframe.core.blackbox import BlackBox, validate_states
from xaiframe.core.explainer import Explainer
from xaiframe.core.explanation import explanation_problem
from xaiframe.core.validation import error_text
from xaiframe.run.faithfulness import FaithfulnessConfig, evaluate_state
from xaiframe.run.folder import RunStorageError, storage_error
from xaiframe.run.records import METRICS_FILE, MetricsWriter, RecordWriter, TrajectoryWriter
from xaiframe.run.summary import FAITHFULNESS_METRICS
from xaiframe.run.trust import assess, choice_extras


class AgentStepError(ValueError):
    """The agent (black box) or the environment failed on a step; the run is stopped."""


class Sensitivity:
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


@dataclass
class EpisodeSetup:
    """What explaining one episode needs, made once by the driver after fitting (picklable: a fanned-out run
    ships it to its workers once, :mod:`xaiframe.run.fanout`)."""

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


def emit_record(write, args: tuple, expl: Any, err: str, trust: dict[str, Any]) -> None:
    """One record through ``write`` (a writer's ``write`` or a formatter); a row the writer refuses before writing
    it (``ValueError``/``TypeError``) becomes an error row naming why."""
    try:
        write(*args, expl, err, **trust)
    except (ValueError, TypeError) as exc:
        reason = {"trust_reason": trust["trust_reason"]} if trust.get("trust_reason") else {}
        write(*args, None, f"record could not be written: {error_text(exc)}", **reason)


class FileSink:
    """The run folder's writers, as :func:`explain_episode` writes to them: rows streamed as they come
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
        return storage_error(self.out, exc, f"at episode {ep}, step {step}{what}", self.steps_done)

    def _writer(self, name: str, fallback: bool) -> RecordWriter:
        return self.fallbacks[name] if fallback else self.writers[name]

    def record(self, name: str, fallback: bool, args: tuple, expl: Any, err: str, trust: dict[str, Any]) -> None:
        try:
            emit_record(self._writer(name, fallback).write, args, expl, err, trust)
        except OSError as exc:
            raise self._failed(exc, args[0], args[1]) from exc

    def record_text(self, name: str, fallback: bool, ep: int, step: int, text: str) -> None:
        """A row another process formatted (:class:`MemorySink`)."""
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


class MemorySink:
    """One episode's rows kept in memory in the order they were made (a fanned-out episode, in its worker):
    records as the CSV text their writers would write, metrics and trajectory rows as the writers' arguments.
    :meth:`replay` writes them through a :class:`FileSink` - the same bytes, in the same order, as in-process."""

    def __init__(self, setup: EpisodeSetup) -> None:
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

        emit_record(write, args, expl, err, trust)

    def metrics(self, *args: Any) -> None:
        self.events.append(("metrics", args))

    def step(self, *args: Any, untrusted: bool) -> None:
        self.events.append(("step", args, untrusted))
        self.steps_done += 1

    @staticmethod
    def replay(events: list[tuple], sink: FileSink) -> None:
        for ev in events:
            if ev[0] == "record":
                sink.record_text(*ev[1:])
            elif ev[0] == "metrics":
                sink.metrics(*ev[1])
            else:
                sink.step(*ev[1], untrusted=ev[2])


def explain_episode(s: EpisodeSetup, ep: int, reset_seed: int, sink: FileSink | MemorySink) -> None:
    """Run episode ``ep`` from ``env.reset(seed=reset_seed)``, explaining every step with every fitted method;
    every row goes to ``sink`` as it is made (a step's records before its trajectory row).

    The agent or the environment failing raises :class:`AgentStepError`; the rows before are in ``sink``.
    """
    env, black_box, fitted, kinds = s.env, s.black_box, s.fitted, s.kinds
    features, outputs = black_box.feature_names, black_box.output_names
    a_low, a_high = np.asarray(env.action_low, dtype=np.float64), np.asarray(env.action_high, dtype=np.float64)
    discrete = getattr(env, "discrete_actions", None) is not None  # outputs per action, the argmax acts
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
        sens = ({n: Sensitivity(n, fitted[n], a.shape) for n, a in attrs.items()}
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
                if discrete and expl is not None:
                    expl.extras = {**expl.extras, **choice_extras(action, outputs)}
                sink.record(name, False, args, expl, err, {})
                if measured and not err and kinds[name] == "attribution":
                    explained[name] = expl
                continue
            # the gap to the agent: computed after the timed window, so it adds nothing to the latency
            verdict = None
            if not err:
                try:
                    verdict = assess(expl, action, a_low, a_high, outputs, s.trust_threshold, discrete=discrete)
                except Exception as exc:  # noqa: BLE001 - what cannot be checked is not trusted
                    expl, err = None, f"{name}: its gap to the agent could not be computed: {error_text(exc)}"
            if discrete and expl is not None:
                expl.extras = {**expl.extras, **choice_extras(action, outputs, verdict)}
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
