"""LiveSession: explain a running agent beside its control loop, never in its way.

The user's control loop calls :meth:`LiveSession.submit` with each state it
acts on; that publishes the state to shared memory and returns at once (a
few tens of µs, plus a trajectory row when the session writes a run folder).
Each explainer runs in its own worker process (:mod:`xaiframe.live.worker`),
fitted once here and inherited by the fork, so neither the GIL nor torch's
thread pools couple it to the loop. A worker that becomes free takes the
newest state (latest wins; the states it skipped are counted), explains it,
and sends back the finished record; a collector thread here writes it to the
run folder (the offline runner's format plus the live columns of
:mod:`xaiframe.run.records`), keeps the newest explanation per method for
:meth:`latest`, wakes :meth:`wait` and :meth:`results`, calls
``on_result`` and hands the record to the ``sinks`` (:mod:`xaiframe.live.sinks`,
e.g. a Foxglove server; a sink that fails is dropped, the session goes on).
A worker that dies is restarted (the step it was explaining
gets an error record; restarts are counted in ``run.json`` and the summary)
and the session goes on; so is one whose explanation runs past
``hang_timeout_s`` (killed: a ``hang``) and one that grew past
``max_worker_rss_mb`` (between explanations: a ``memory`` restart, no step
lost), and workers end with the process that holds the session, even when it
is killed (:mod:`xaiframe.live.watchdog`). :meth:`close` stops the workers within its timeout
(killing those that do not stop), writes every finished record, and the
summary; nothing finished is lost, and a killed session's folder still reads
back (records stream to disk as they arrive).

Clocks: a state's time ``t`` is ``time.monotonic()`` seconds (the default:
when ``submit`` is called), comparable across processes on one machine;
staleness is "explanation end - state time". Deadlines are one period,
``period_s`` (the control period divided by the speed the loop runs at).

Threads per worker: ``threads_per_worker`` (default 1) caps torch
(``torch.set_num_threads``) and the OpenMP/BLAS pools (``threadpoolctl``) in
each worker; ``cpus`` pins worker ``i`` to ``cpus[i % len(cpus)]``, and the session's collector thread
(which receives the results and writes the records) to all of ``cpus``: with ``cpus`` leaving out the
control loop's CPU (``run_live(loop_cpu=...)``, ``xaiframe live --loop-cpu``) nothing of the explainers
runs on the loop's core.

Priority: workers run niced (``worker_nice``, default +10) under Linux's
``SCHED_BATCH`` policy (no wake-up preemption), so when explainers and the loop
compete for the cores the loop wins: on the 2-core test machine, four workers
on the pendulum leave the loop's lateness p99 at the loop-alone baseline.

Start method: workers are forked (POSIX), so the black box and the fitted
explainers need not be picklable; every worker, the first ones and restarts,
is forked from the collector thread (as ``multiprocessing.Pool`` does), which
lives as long as the session: Linux's parent-death signal is tied to the
thread that forked.
"""
from __future__ import annotations

import copy
import multiprocessing as mp
import os
import sys
import threading
import time
from collections import OrderedDict, deque
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from xaiframe.core.blackbox import BlackBox, validate_states
from xaiframe.core.explainer import Explainer, FitData
from xaiframe.core.limits import MAX_SEED, check_count
from xaiframe.core.names import check_name
from xaiframe.core.validation import error_text
from xaiframe.live.collector import RESULTS_KEPT, RING, Collector, WorkerHandle
from xaiframe.live.inputs import check_action, check_label, check_reward, state_time_ns
from xaiframe.live.result import LiveResult, auto_budget, usable_cpu_count
from xaiframe.live.sinks import LiveStep, SinkHub, check_sinks
from xaiframe.live.slot import StateSlot
from xaiframe.live.watchdog import check_hang_timeout, check_rss_limit, hang_timeout_for
from xaiframe.live.worker import WorkerConfig
from xaiframe.plugins import environment_name_of
from xaiframe.run.fitted import params_json, safe_extras, save_fitted
from xaiframe.run.folder import base_run_meta, open_run_folder
from xaiframe.run.records import KINDS, RecordWriter, TrajectoryWriter, write_json
from xaiframe.run.summarize import summarize_run
from xaiframe.run.trust import DEFAULT_TRUST_THRESHOLD, check_trust_threshold

__all__ = ["LiveSession", "LiveResult", "auto_budget"]

class LiveSession(Collector):
    """Explain the states a control loop submits, each explainer in its own process, latest state first.

    Parameters
    ----------
    black_box:
        the agent (an :class:`xaiframe.BlackBox`, physical units); used to fit the explainers and, when
        ``submit`` gets no ``action``, to compute it.
    domain:
        names, bounds and ``sample_states`` (an :class:`xaiframe.XaiEnv`, or a :class:`xaiframe.BoxDomain`).
    explainers:
        ``{name: Explainer}``; unfitted ones are fitted here on ``domain`` (plus ``trajectory_states``).
    out_dir:
        a run folder to stream records to (must be empty or absent unless ``overwrite``); ``None``: none.
    period_s:
        the deadline of an explanation, one period of the loop in wall-clock seconds (default: the domain's
        ``control_period_s``; a loop running ``speed`` times faster than real time passes
        ``control_period_s / speed``).
    control_period_s:
        simulated seconds per step (for ``sim_time_s``); default the domain's, else ``period_s``.
    threads_per_worker, cpus, worker_nice:
        thread cap, CPU pinning and priority of the workers (module docstring).
    max_restarts:
        restarts of one worker after a crash or a hang before its method is given up (the others go on).
    hang_timeout_s:
        seconds an explanation may run before its worker is killed and restarted; ``"auto"`` (default): 20 x the
        longer of the method's time budget and the period, at least 2 s with a budget, 10 s without; ``None``: no
        limit (:mod:`xaiframe.live.watchdog`).
    max_worker_rss_mb:
        a worker's memory limit (resident set, MB), checked after each explanation: over it, the worker is
        replaced by a fresh one; ``"auto"`` (default): twice its RSS at start, at least 1024 MB; ``None``: none.
    on_result:
        ``callable(LiveResult)`` called (in the collector thread: keep it quick) for every finished record.
    sinks:
        objects with ``open(meta)``, ``steps(steps)``, ``write(result, record)`` and ``close()`` that get the
        run's steps and records as they come (e.g. :class:`xaiframe.export.foxglove.FoxgloveSink`); when, from
        which thread and what a failing one does: :mod:`xaiframe.live.sinks`.
    auto_budget_share:
        the share of a period ``time_budget_s="auto"`` hands out (see :func:`auto_budget`).
    """

    def __init__(self, black_box: BlackBox, domain: Any, explainers: Mapping[str, Explainer],
                 out_dir: str | Path | None = None, *, period_s: float | None = None,
                 control_period_s: float | None = None, trajectory_states: np.ndarray | None = None,
                 threads_per_worker: int = 1, cpus: tuple[int, ...] | None = None, max_restarts: int = 5,
                 on_result: Callable[[LiveResult], Any] | None = None, overwrite: bool = False, seed: int = 0,
                 env_name: str = "", agent_name: str = "", trust_threshold: float = DEFAULT_TRUST_THRESHOLD,
                 auto_budget_share: float = 0.8, log: Callable[[str], Any] | None = None,
                 ready_timeout: float = 60.0, worker_nice: int = 10, hang_timeout_s: float | str | None = "auto",
                 max_worker_rss_mb: float | str | None = "auto", sinks: Sequence[Any] | None = None) -> None:
        sink_list = check_sinks(sinks)
        if not isinstance(black_box, BlackBox):
            raise TypeError(f"black_box must be an xaiframe BlackBox, got {type(black_box).__name__}")
        if not isinstance(explainers, Mapping) or not explainers:
            raise ValueError("explainers must be a non-empty mapping name -> Explainer")
        for name, e in explainers.items():
            check_name(name, "explainer name")
            if isinstance(e, type) or not isinstance(e, Explainer):
                raise TypeError(f"explainer {name!r} must be an xaiframe Explainer instance, got {type(e).__name__}")
            if getattr(e.tags, "kind", None) not in KINDS:
                raise ValueError(f"explainer {name!r} has kind {e.tags.kind!r}, expected one of {', '.join(KINDS)}")
        if tuple(domain.feature_names) != black_box.feature_names or \
                tuple(domain.action_names) != black_box.output_names:
            raise ValueError(f"the domain's features/actions {tuple(domain.feature_names)}/"
                             f"{tuple(domain.action_names)} are not the black box's "
                             f"{black_box.feature_names}/{black_box.output_names}")
        default_period = getattr(domain, "control_period_s", None)
        period = period_s if period_s is not None else default_period
        if not isinstance(period, (int, float)) or isinstance(period, bool) or not (0 < float(period) < 1e6):
            raise ValueError(f"period_s must be a positive number of seconds (the domain has no control_period_s), "
                             f"got {period!r}")
        self.period_s = float(period)
        cp = control_period_s if control_period_s is not None else (default_period or self.period_s)
        if not isinstance(cp, (int, float)) or not (0 < float(cp) < 1e6):
            raise ValueError(f"control_period_s must be a positive number of seconds, got {cp!r}")
        self.control_period_s = float(cp)
        threads_per_worker = check_count(threads_per_worker, "threads_per_worker", 1, 256)
        max_restarts = check_count(max_restarts, "max_restarts", 0, 1000)
        self._nice = check_count(worker_nice, "worker_nice", 0, 19)
        seed = check_count(seed, "seed", 0, MAX_SEED)
        trust_threshold = check_trust_threshold(trust_threshold)
        if not (isinstance(auto_budget_share, (int, float)) and 0 < auto_budget_share <= 1):
            raise ValueError(f"auto_budget_share must be in (0, 1], got {auto_budget_share!r}")
        if on_result is not None and not callable(on_result):
            raise TypeError("on_result must be callable")
        self._hang_timeout = check_hang_timeout(hang_timeout_s)
        self._rss_limit = check_rss_limit(max_worker_rss_mb)
        if "fork" not in mp.get_all_start_methods():
            raise RuntimeError("LiveSession needs the 'fork' start method (Linux, macOS)")
        self._ctx = mp.get_context("fork")
        self.black_box, self.domain = black_box, domain
        self.features, self.outputs = black_box.feature_names, black_box.output_names
        self._say = log or (lambda msg: print(msg, file=sys.stderr))
        self._user_on_result = on_result
        self._hub = SinkHub(sink_list, self._say) if sink_list else None
        self._on_result = self._dispatch if self._hub is not None else on_result
        self._sink_rows: dict[str, str | bytes] = {}
        self._formatters: dict[str, RecordWriter] = {}
        self._max_restarts = max_restarts
        self._threads, self._cpus = threads_per_worker, tuple(cpus) if cpus else None
        self._closed = False
        self._cond = threading.Condition()
        self._latest: dict[str, LiveResult] = {}
        self._results: deque[LiveResult] = deque(maxlen=RESULTS_KEPT)
        self._ring: OrderedDict[int, tuple] = OrderedDict()
        self._by_seq: dict[tuple[str, int], LiveResult] = {}
        self._seq = 0
        self._last_key: tuple[int, int] | None = None
        self._storage_error: str = ""
        self._callback_error: str = ""
        self.out = None if out_dir is None else Path(out_dir)
        self._lock = None
        self._traj: TrajectoryWriter | None = None
        self.meta: dict[str, Any] | None = None
        n_cpus = len(set(self._cpus)) if self._cpus else usable_cpu_count()  # the cores the workers get
        self._n_cpus, self._share = n_cpus, float(auto_budget_share)
        # every worker counted until the fits say which keep a core busy (_share_budgets)
        self.auto_budget_s = auto_budget(self.period_s, len(explainers), n_cpus, self._share)

        # ------------------------------------------------------------ the run folder, fitting
        if not env_name:
            env_name = environment_name_of(domain) or type(domain).__name__
        if self.out is not None:
            self._lock = open_run_folder(self.out, overwrite, self._say)
            self.meta = base_run_meta(domain, env_name=env_name,
                                      agent_name=agent_name or black_box.name, seed=seed,
                                      control_period_s=self.control_period_s, trust_threshold=trust_threshold)
            self.meta["metrics"] = {"level": "none", "every": 1}
            self.meta["live"] = {"period_s": self.period_s, "speed": self.control_period_s / self.period_s,
                                 "nproc": n_cpus, "threads_per_worker": threads_per_worker,
                                 "auto_budget_s": self.auto_budget_s, "hang_timeout_s": self._hang_timeout,
                                 "max_worker_rss_mb": self._rss_limit, "workers": {}}
        self._workers: dict[str, WorkerHandle] = {}
        try:
            if self.out is not None:
                self._save_meta()
                (self.out / "records").mkdir(exist_ok=True)
                self._traj = TrajectoryWriter(self.out / "trajectory.csv", self.features, self.outputs)
            data = FitData(domain=domain, trajectory_states=trajectory_states, env_name=env_name)
            a_low = np.asarray(domain.action_low, dtype=np.float64)
            a_high = np.asarray(domain.action_high, dtype=np.float64)
            for name, explainer in explainers.items():
                self._fit_one(name, explainer, data, a_low, a_high, trust_threshold)
            if not self._workers:
                raise ValueError("no explainer could be fitted: " + "; ".join(
                    f"{n}: {e['fit_error']}" for n, e in (self.meta or {}).get("methods", {}).items()))
            self._share_budgets()
            if self._hub is not None:  # before the workers fork: a sink's server starts here, once
                self._open_sinks(env_name, agent_name or black_box.name, seed, trust_threshold)
            # ------------------------------------------------------------ the workers
            self._slot = StateSlot(len(self.features), len(self.outputs), self._ctx)
            self._spawned = threading.Event()
            self._spawn_error: BaseException | None = None
            self._collector = threading.Thread(target=self._collect, name="xaiframe-live-collector", daemon=True)
            self._collector.start()  # it forks the workers
            deadline = time.monotonic() + ready_timeout
            if not self._spawned.wait(ready_timeout):
                raise RuntimeError(f"the worker processes were not started within {ready_timeout:g} s")
            if self._spawn_error is not None:
                raise self._spawn_error
            for w in self._workers.values():
                w.ready.wait(max(0.0, deadline - time.monotonic()))
        except BaseException:
            self._abort()
            raise

    # ------------------------------------------------------------------ setup
    # ------------------------------------------------------------------ setup
    def _fit_one(self, name: str, explainer: Explainer, data: FitData, a_low: np.ndarray, a_high: np.ndarray,
                 trust_threshold: float) -> None:
        kind = explainer.tags.kind
        surrogate = bool(getattr(explainer.tags, "surrogate", False))
        entry: dict[str, Any] = {"kind": kind, "class": f"{type(explainer).__module__}.{type(explainer).__name__}",
                                 "tags": dict(vars(explainer.tags)),
                                 "params": params_json(explainer)}
        t0 = time.perf_counter()
        try:
            if getattr(explainer, "black_box_", None) is not self.black_box:
                self._say(f"fitting {name} ...")
                explainer.fit(self.black_box, data)
            entry["fit_time_s"] = time.perf_counter() - t0
        except Exception as exc:  # noqa: BLE001 - a failing plugin is reported; the others go live
            entry["fit_error"] = error_text(exc)
            self._say(f"  {name} failed to fit and is left out: {entry['fit_error']}")
            if self.meta is not None:
                self.meta["methods"][name] = entry
                self._save_meta()
            return

        entry["extras"] = safe_extras(explainer)
        writer = None
        if self.out is not None:
            save_fitted(explainer, name, self.out, entry, self._say)
            writer = RecordWriter(self.out / "records" / f"{name}.csv", name, kind, self.features, self.outputs,
                                  surrogate=surrogate, live=True)
        budget = getattr(explainer, "time_budget_s", None)
        auto = self.auto_budget_s if budget == "auto" else None  # shared out again by _share_budgets
        if auto is not None:
            entry["time_budget_s"] = auto
        budget_s = auto if auto is not None else (float(budget) if isinstance(budget, (int, float)) and
                                                  not isinstance(budget, bool) else None)
        config = WorkerConfig(method=name, kind=kind, surrogate=surrogate, feature_names=self.features,
                              output_names=self.outputs, action_low=a_low, action_high=a_high,
                              control_period_s=self.control_period_s, trust_threshold=trust_threshold,
                              threads=self._threads, auto_budget_s=auto, nice=self._nice, parent_pid=os.getpid(),
                              max_rss_mb=self._rss_limit,
                              discrete=getattr(self.domain, "discrete_actions", None) is not None)
        w = WorkerHandle(name, explainer, config, writer)
        w.hang_timeout_s = hang_timeout_for(self._hang_timeout, budget_s=budget_s, period_s=self.period_s)
        self._workers[name] = w
        if self.meta is not None:
            self.meta["methods"][name] = entry
            self.meta["live"]["workers"][name] = {
                "restarts": 0, "restart_reasons": {}, "crashes": [], "memory_restarts": [], "pids": [],
                "hang_timeout_s": w.hang_timeout_s,
                "max_worker_rss_mb": self._rss_limit}  # "auto" until the worker says what it came to
            self._save_meta()

    def _share_budgets(self) -> None:
        """``time_budget_s="auto"``: the period shared among the workers that keep a core busy, not all of them.

        A worker whose explainer is tagged ``light`` (an explanation is a tree look-up or a network forward:
        microseconds, ``lmt``, ``shap_amortized``) leaves its core to the others and is not counted. When the
        busy workers and the control loop outnumber the cores, the log says so and what the session does.
        Kept in ``run.json``'s ``live`` (``busy_workers``, ``light_workers``, ``auto_budget_s``).
        """
        busy = [n for n, w in self._workers.items() if not getattr(w.explainer.tags, "light", False)]
        light = [n for n in self._workers if n not in busy]
        self.auto_budget_s = auto_budget(self.period_s, max(1, len(busy)), self._n_cpus, self._share)
        if len(busy) + 1 > self._n_cpus:  # the loop needs a core too
            self._say(f"warning: {len(busy)} busy explainer worker(s) ({', '.join(busy)}) and the control loop on "
                      f"{self._n_cpus} core(s): the workers run at lower priority (nice +{self._nice}) and share the "
                      f"cores, so the loop keeps its period; an auto budget is {self.auto_budget_s * 1e3:.1f} ms of "
                      f"the {self.period_s * 1e3:.1f} ms period, and a worker still busy skips to the newest state. "
                      f"Fewer explainers, or a core kept for the loop (--loop-cpu), leave it more room")
        for name, w in self._workers.items():
            if getattr(w.explainer, "time_budget_s", None) != "auto":
                continue
            w.config = replace(w.config, auto_budget_s=self.auto_budget_s)
            w.hang_timeout_s = hang_timeout_for(self._hang_timeout, budget_s=self.auto_budget_s, period_s=self.period_s)
            if self.meta is not None:
                self.meta["methods"][name]["time_budget_s"] = self.auto_budget_s
                self.meta["live"]["workers"][name]["hang_timeout_s"] = w.hang_timeout_s
        if self.meta is not None:
            self.meta["live"].update(auto_budget_s=self.auto_budget_s, busy_workers=busy, light_workers=light)
            self._save_meta()

    def _open_sinks(self, env_name: str, agent_name: str, seed: int, trust_threshold: float) -> None:
        """Open the sinks with run.json as it is now (built alike without a run folder) and each method's columns."""
        assert self._hub is not None
        if self.meta is not None:
            meta = copy.deepcopy(self.meta)  # the sinks' own: the session (and run_live) go on changing theirs
        else:
            meta = base_run_meta(self.domain, env_name=env_name, agent_name=agent_name, seed=seed,
                                 control_period_s=self.control_period_s, trust_threshold=trust_threshold)
            meta["live"] = {"period_s": self.period_s, "speed": self.control_period_s / self.period_s}
            meta["methods"] = {n: {"kind": w.config.kind, "tags": dict(vars(w.explainer.tags))}
                               for n, w in self._workers.items()}
        for n, w in self._workers.items():
            c = w.config
            self._formatters[n] = RecordWriter(None, n, c.kind, c.feature_names, c.output_names,
                                               surrogate=c.surrogate, live=True)
        self._hub.open(meta, {n: f.columns for n, f in self._formatters.items()})

    def _write_row(self, w: WorkerHandle, text: str | bytes) -> None:
        if self._hub is not None:  # the row the next result of w.method goes with (_dispatch)
            self._sink_rows[w.method] = text
        super()._write_row(w, text)

    def _dispatch(self, result: LiveResult) -> None:
        """``on_result`` with sinks: the sinks get the result and its row, then the user's callback."""
        assert self._hub is not None
        row = self._sink_rows.pop(result.method, None)
        if row is None:  # a lost step's error record in a session without a run folder: formatted here
            item = self._ring.get(result.seq)
            fmt = self._formatters.get(result.method)
            if item is not None and fmt is not None:
                episode, step, x, a, t_wall, _ = item
                end = time.time_ns()
                try:
                    row = fmt.format_row(episode, step, step * self.control_period_s,
                                         end - int(result.latency_s * 1e9), end, result.latency_s, x, a, None,
                                         result.error, live=(t_wall, result.staleness_s, 0, result.worker))
                except (TypeError, ValueError):  # pragma: no cover - the same fields _lost_step formats
                    row = None
        self._hub.result(result, row)
        if self._user_on_result is not None:
            self._user_on_result(result)

    # ------------------------------------------------------------------ the control loop's side
    def submit(self, state: Any, t: float | None = None, *, action: Any = None, reward: float = float("nan"),
               episode: int = 0, step: int | None = None) -> int:
        """Hand the newest state to the explainers; returns its sequence number (for :meth:`wait`).

        ``t`` is when the state was produced (``time.monotonic()`` seconds, not after now; default now).
        ``action`` is the agent's action at it (physical units; default: the black box is called here, in the
        caller's thread). ``episode``/``step`` label its records (integers from 0 to 10**12; default: episode 0,
        step = sequence number); ``(episode, step)`` must increase. ``reward`` (a number; NaN: unknown) goes to
        ``trajectory.csv``. Call it from one thread.

        Raises ``TypeError`` for an argument of the wrong kind (a bool, a string, ``None`` where a number or an
        integer is meant) and ``ValueError`` for one out of range (a state or action of the wrong shape or not
        finite, a negative, non-finite or future ``t``, a negative ``step``, a step not after the previous one),
        all before anything is published; a refused state takes no sequence number.
        """
        if self._closed:
            raise RuntimeError("this LiveSession is closed")
        now_mono = time.monotonic_ns()
        x = validate_states(state, self.features, what="state")
        if x.shape[0] != 1:
            raise ValueError(f"submit takes one state of shape ({len(self.features)},), got {np.shape(state)}")
        x = x[0]
        t_mono = state_time_ns(t, now_mono)
        seq = self._seq
        key = (check_label(episode, "episode"), check_label(seq if step is None else step, "step"))
        if self._last_key is not None and key <= self._last_key:
            raise ValueError(f"episode/step {key} does not come after the previous {self._last_key}")
        reward = check_reward(reward)
        a = self.black_box(x[None, :])[0] if action is None else check_action(action, self.outputs)
        t_wall = time.time_ns() - (time.monotonic_ns() - t_mono)
        self._slot.publish(seq, t_mono, t_wall, key[0], key[1], x, a)
        for w in self._workers.values():
            if w.wake is not None:
                w.wake.wake()
        self._seq += 1
        self._last_key = key
        self._ring[seq] = (key[0], key[1], x, a, t_wall, t_mono)
        if len(self._ring) > RING:
            self._ring.popitem(last=False)
        if self._hub is not None:  # a deque append (copies: the caller may reuse its buffer); sent by the collector
            self._hub.add_step(LiveStep(seq, key[0], key[1], key[1] * self.control_period_s, x.copy(), a.copy(), reward,
                                        t_wall))
        if self._traj is not None and not self._storage_error:
            try:
                self._traj.write(key[0], key[1], key[1] * self.control_period_s, reward, x, a)
            except OSError as exc:  # the loop keeps running; the session reports it and stops writing
                self._storage_error = f"cannot write trajectory.csv: {exc}"
                self._say(f"warning: {self._storage_error}; records are no longer written")
        return seq

    # ------------------------------------------------------------------ reading results
    @property
    def methods(self) -> list[str]:
        """The methods running live (fitted)."""
        return list(self._workers)

    def latest(self, method: str) -> LiveResult | None:
        """The newest successful explanation of ``method`` (its ``age_s`` is how old its state is), or ``None``."""
        if method not in self._workers:
            raise KeyError(f"{method!r} is not a live method of this session ({', '.join(self._workers)})")
        with self._cond:
            return self._latest.get(method)

    def wait(self, seq: int, timeout: float | None = None) -> dict[str, LiveResult | None]:
        """Wait until every live method has handled state ``seq`` (explained, or skipped past it) or ``timeout``.

        Returns ``{method: its result for seq, or None}`` (``None``: skipped, failed for good, or not yet
        at the timeout).
        """
        end = None if timeout is None else time.monotonic() + timeout
        got: dict[str, LiveResult | None] = {}

        def settled() -> bool:
            return all(w.last_seq >= seq or w.failed or w.stopped for w in self._workers.values())

        with self._cond:
            while not settled():
                remaining = None if end is None else end - time.monotonic()
                if remaining is not None and remaining <= 0:
                    break
                self._cond.wait(remaining if remaining is not None else 0.5)
            for name in self._workers:
                got[name] = self._by_seq.get((name, seq))
        return got

    def results(self, timeout: float | None = None) -> Iterator[LiveResult]:
        """Finished results in arrival order (the last 10 000 are kept until read); ends after ``timeout`` s
        without a new one, or when the session is closed and everything was read."""
        while True:
            with self._cond:
                end = None if timeout is None else time.monotonic() + timeout
                while not self._results:
                    if self._closed and not self._collector.is_alive():
                        return
                    remaining = None if end is None else end - time.monotonic()
                    if remaining is not None and remaining <= 0:
                        return
                    self._cond.wait(0.25 if remaining is None else min(remaining, 0.25))
                item = self._results.popleft()
            yield item

    # ------------------------------------------------------------------ ending
    @property
    def restarts(self) -> dict[str, int]:
        """Worker restarts per method so far (crashes, hangs and memory; ``run.json`` has them by reason)."""
        return {n: w.restarts for n, w in self._workers.items()}

    @property
    def worker_pids(self) -> dict[str, int]:
        """The process id of each method's current worker."""
        return {n: w.pid for n, w in self._workers.items()}

    def close(self, timeout: float = 10.0, live_info: Mapping[str, Any] | None = None) -> dict[str, Any] | None:
        """Stop the workers (each finishes its current explanation and the newest state if it has not explained
        it yet; those still busy at ``timeout`` s are killed
        and their step gets an error record), write everything received, ``run.json`` (``finished``, plus
        ``live_info`` under ``live``) and ``summary.json``; returns the summary (``None`` without a run folder).
        Returns after ``timeout`` plus at most about 1.5 s of killing (0.2 s to terminate, 0.5 s to kill, 0.5 s
        for the collector thread), plus writing the summary. Safe to call twice."""
        if self._closed:
            return getattr(self, "_summary", None)
        end = time.monotonic() + max(0.0, float(timeout))
        self._closed = True
        self._slot.request_stop()
        for w in self._workers.values():
            if w.wake is not None:
                w.wake.wake()
        for w in self._workers.values():
            if w.process is not None:
                w.process.join(max(0.0, end - time.monotonic()))
        killed = []
        for w in self._workers.values():
            p = w.process
            if p is not None and p.is_alive():
                p.terminate()
                p.join(0.2)
                if p.is_alive():
                    p.kill()
                    p.join(0.5)
                killed.append(w.method)
        self._collector.join(max(0.5, end - time.monotonic() + 0.5))
        for w in self._workers.values():  # the collector has stopped: read what is left ourselves
            if w.conn is not None:
                self._drain(w)
            if w.method in killed:
                self._lost_step(w, f"not finished: its worker was stopped by close() after {timeout:g} s")
            self._release(w)
        with self._cond:
            self._cond.notify_all()
        if self._hub is not None:  # every record is handed over: the sinks' last steps, then their close()
            self._hub.close()
        self._summary = self._finish(killed, live_info)
        return self._summary

    def _finish(self, killed: list[str], live_info: Mapping[str, Any] | None) -> dict[str, Any] | None:
        try:
            for w in self._workers.values():
                if w.writer is not None:
                    w.writer.close()
            if self._traj is not None:
                self._traj.close()
            if self.meta is None or self.out is None:
                return None
            live = self.meta["live"]
            live["submitted"] = self._seq
            live["killed_at_close"] = killed
            if self._storage_error:
                live["storage_error"] = self._storage_error
            if self._hub is not None:
                live["sinks"] = self._hub.report()
            if live_info:
                live.update(dict(live_info))
            self.meta["finished"] = True
            self.meta["finished_at"] = datetime.now(timezone.utc).isoformat()
            self._save_meta()
            summary = summarize_run(self.out)
            write_json(self.out / "summary.json", summary)
            return summary
        finally:
            if self._lock is not None:
                self._lock.release()
                self._lock = None

    def _abort(self) -> None:
        """Undo a failed start: kill what was started, close the files, release the folder."""
        self._closed = True
        slot = getattr(self, "_slot", None)
        if slot is not None:
            slot.request_stop()
        for w in self._workers.values():
            if w.process is not None and w.process.is_alive():
                w.process.kill()
                w.process.join(1.0)
            self._release(w)
            if w.writer is not None:
                w.writer.close()
        if self._traj is not None:
            self._traj.close()
        hub = getattr(self, "_hub", None)
        if hub is not None:
            hub.close()
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __enter__(self) -> "LiveSession":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - a session dropped without close(): do not leave processes
        try:
            if not self._closed:
                self._abort()
        except Exception:  # noqa: BLE001
            pass
