"""The live runner: step an environment on a wall clock, the agent acting on time, explainers beside it.

:func:`run_live` (``xaiframe live``) builds the environment, its shipped
agent and the explainers exactly as :func:`xaiframe.run.runner.compare` does
(the environment's ``explainer_defaults`` under ``params``, ``random_state``
= ``seed``, fit on the valid ranges plus ``fit_episodes`` agent episodes with
seeds ``seed + 100000 + j``), fits them, and then:

1. *baseline* (``baseline_seconds > 0``): the control loop alone - the same
   environment stepping and agent forward, no explainer process exists yet -
   on its own episodes (seeds ``seed + 200000 + j``), for that many seconds;
2. *attached*: a :class:`~xaiframe.live.LiveSession` is started with the
   fitted explainers and the loop runs again with it, for ``episodes``
   episodes (episode ``i`` from ``env.reset(seed=seed + i)``) or
   ``duration_s`` seconds (episodes restarted as they end, seeds counting on).

The loop ticks at ``period = control_period_s / speed`` on
``time.monotonic()``: tick ``k`` is due at ``t0 + k * period``. It sleeps
until ``SPIN_S`` before the tick and spins the rest (a short spin takes the
sleep's wake-up jitter out; it never spins a whole period). At a tick it
reads the observation (the state's time), computes the agent's action (black
box, physical units: *the tick time* is when it has acted), steps the
environment with it, and submits the state to the session with the state's
time, the action and the step's reward (so ``trajectory.csv`` is the offline
format's, reward included; staleness still counts from the observation, so
the environment's step is inside it). A tick found late by more than a
period is not caught up by bursting: the loop goes on at the next tick still
in the future, counting an *overrun* and the ticks it skipped.

Both phases' tick times give :func:`xaiframe.run.live_stats.period_error_stats`
(period error and lateness, lateness against the real schedule even across
skipped ticks), stored in ``run.json`` and ``summary.json`` under
``live.loop``: ``baseline``, ``attached``, ``speed`` (and the machine's load
average at the start of each phase: other processes disturb the loop too).
Every tick is in ``loop.csv`` (:data:`LOOP_FILE`: ``phase, tick, scheduled_s,
acted_s``, seconds since the phase's first tick was due) for the report's
period-error figure.

While the loop runs, the objects built before it (fitted explainers, fit data) are frozen out of the
garbage collector's reach (``gc.freeze``: a full collection walking them stalled the loop 165 ms with
lmt and cfe fitted) and the interpreter's thread switch interval is 0.5 ms (``SWITCH_INTERVAL_S``; the
session's collector thread could keep the loop waiting for the GIL up to the default 5 ms); both are
restored afterwards, like torch's thread count (``agent_threads``).

The spin: on a 2-core machine with other work running, sleeping right up to
the tick woke the loop 120 µs late at the median and 3.7 ms at p99; sleeping
to 0.2 ms before and spinning the rest, 8 µs and 13 µs.

Ctrl-C (or SIGTERM through the CLI) closes the session - every finished
explanation is written, the summary too, the loop's figures so far under
``live.loop`` with ``interrupted: true`` - and the interrupt is re-raised.
"""
from __future__ import annotations

import gc
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from xaiframe.core.artifacts import write_text_atomic
from xaiframe.core.blackbox import BlackBox, validate_states
from xaiframe.core.environment import EnvSpec
from xaiframe.core.explainer import Explainer, FitData
from xaiframe.core.jit import warm_kernels
from xaiframe.core.limits import DEFAULT_DURATION_S, MAX_BASELINE_S, MAX_DURATION_S, MAX_SPEED, check_count
from xaiframe.core.rollout import rollout_states
from xaiframe.core.validation import error_text
from xaiframe.live import LiveSession
from xaiframe.live.sinks import check_sinks
from xaiframe.live.watchdog import check_hang_timeout, check_rss_limit
from xaiframe.plugins import get_environment
from xaiframe.run.config import RunConfig, resolve_config
from xaiframe.run.episode import AgentStepError
from xaiframe.run.fitted import params_json
from xaiframe.run.folder import RunFolderNotEmptyError, default_out_dir, foreign_entries, is_run_folder
from xaiframe.run.live_stats import p50_p99_max, period_error_stats
from xaiframe.run.loop_file import LOOP_FILE, LOOP_HEAD
from xaiframe.run.progress import progress_bar
from xaiframe.run.runner import build_explainers

__all__ = ["run_live", "MAX_SPEED", "MAX_DURATION_S", "MAX_BASELINE_S", "DEFAULT_DURATION_S",
           "SPIN_S", "SWITCH_INTERVAL_S", "BASELINE_SEED_OFFSET", "LiveFitError", "LOOP_FILE"]

#: the loop sleeps until this long before a tick and spins the rest
SPIN_S = 0.0002
#: the baseline's episodes start from ``env.reset(seed=seed + BASELINE_SEED_OFFSET + j)``
BASELINE_SEED_OFFSET = 200_000
#: the interpreter's thread switch interval while the loop runs (default 5 ms): the session's collector thread
#: holding the GIL no longer keeps the loop thread waiting for up to 5 ms after a system call
SWITCH_INTERVAL_S = 0.0005


class LiveFitError(ValueError):
    """No explainer of a live run could be fitted: there is nothing to run live."""


def _number(value: Any, name: str, low: float, high: float, *, low_open: bool) -> float:
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    v = float(value) if ok else float("nan")
    if not ok or not math.isfinite(v) or v > high or v < low or (low_open and v == low):
        shown = f"{'(' if low_open else '['}{low:g}, {high:g}]"
        raise ValueError(f"{name} must be a number in {shown}, got {value!r}")
    return v


def _precheck_out(out: Path, overwrite: bool) -> None:
    """The run folder checks of :func:`xaiframe.run.folder.open_run_folder` that need no lock, before the long fitting."""
    if out.exists() and not out.is_dir():
        raise RunFolderNotEmptyError(f"output folder {out} exists and is not a folder")
    if not out.is_dir():
        return
    entries = sorted(p.name for p in out.iterdir() if p.name != ".xaiframe.lock")
    if not entries:
        return
    shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
    if not overwrite:
        raise RunFolderNotEmptyError(f"output folder {out} is not empty ({shown}); choose a new folder, or overwrite "
                                     f"the run in it (--overwrite; overwrite=True in the library)")
    if not is_run_folder(out):
        raise RunFolderNotEmptyError(f"refusing to overwrite {out}: it is not an xaiframe run folder and holds "
                                     f"{shown}; nothing was deleted")
    foreign = foreign_entries(out)
    if foreign:
        raise RunFolderNotEmptyError(f"refusing to overwrite {out}: besides the run it holds files xaiframe did not "
                                     f"write ({', '.join(foreign[:5])}); move them away first; nothing was deleted")


def _loop_csv(loops: Mapping[str, "_Loop"]) -> str:
    lines = [LOOP_HEAD]
    for phase, lp in loops.items():
        t0 = lp.t0
        lines += [f"{phase},{k},{s - t0:.9f},{a - t0:.9f}\n" for k, (s, a) in enumerate(zip(lp.scheduled, lp.ticks))]
    return "".join(lines)


def _loadavg() -> float | None:
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):
        return None


def _sleep_until(target: float) -> None:
    """Sleep until ``SPIN_S`` before ``target`` (``time.monotonic()`` s), then spin up to it."""
    clock = time.monotonic
    while True:
        remaining = target - clock()
        if remaining <= SPIN_S:
            break
        time.sleep(remaining - SPIN_S)
    while clock() < target:
        pass


class _Loop:
    """One phase of the control loop: its ticks, overruns and episodes."""

    def __init__(self, env: Any, black_box: BlackBox, period: float, seed0: int, *,
                 submit: Callable[..., Any] | None, bar: Any, postfix: Callable[[], str] | None) -> None:
        self.env, self.bb, self.period, self.seed0 = env, black_box, period, seed0
        self.submit, self.bar, self.postfix = submit, bar, postfix
        self.ticks: list[float] = []  # when the agent's action was ready (tick + forward)
        self.wakes: list[float] = []  # when the loop woke for the tick (its clock alone)
        self.scheduled: list[float] = []
        self.overruns = 0
        self.ticks_skipped = 0
        self.episodes_done = 0
        self.episodes_started = 0
        self.steps = 0
        self.t0 = float("nan")
        self.loadavg = _loadavg()

    def _reset(self) -> np.ndarray:
        seed = self.seed0 + self.episodes_started
        try:
            obs, _ = self.env.reset(seed=seed)
        except Exception as exc:  # noqa: BLE001
            raise AgentStepError(f"the environment failed to reset (seed {seed}): {error_text(exc)}") from exc
        self.episodes_started += 1
        return obs

    def run(self, *, episodes: int | None, duration_s: float | None) -> None:
        features = self.bb.feature_names
        period = self.period
        clock = time.monotonic
        obs = self._reset()
        ep, step = 0, 0
        self.t0 = t0 = clock()
        end = None if duration_s is None else t0 + duration_s
        k = 0
        last_postfix = t0
        while True:
            target = t0 + k * period
            if end is not None and target >= end:
                break
            _sleep_until(target)
            t_obs = clock()
            self.wakes.append(t_obs)
            try:
                x = validate_states(obs, features, what="observation")
                if x.shape[0] != 1:
                    raise ValueError(f"observation has shape {np.shape(obs)}, expected ({len(features)},)")
                x = x[0]
                action = self.bb(x[None, :])[0]
            except Exception as exc:  # noqa: BLE001 - the agent keeps control; no action, no run
                raise AgentStepError(f"the agent ({self.bb.name}) failed at episode {ep}, step {step}: "
                                     f"{error_text(exc)}; the run is stopped") from exc
            t_act = clock()
            self.ticks.append(t_act)
            self.scheduled.append(target)
            try:
                obs, reward, terminated, truncated, _ = self.env.step(
                    self.env.unscale_action(action).astype(np.float32))
            except Exception as exc:  # noqa: BLE001
                raise AgentStepError(f"the environment failed at episode {ep}, step {step}: {error_text(exc)}; "
                                     f"the run is stopped") from exc
            if self.submit is not None:
                self.submit(x, t_obs, action, float(reward), ep, step)
            self.steps += 1
            step += 1
            if self.bar is not None:
                self.bar.update(1)
                if self.postfix is not None and t_act - last_postfix > 0.5:
                    self.bar.set_postfix_str(self.postfix(), refresh=False)
                    last_postfix = t_act
            if terminated or truncated:
                self.episodes_done += 1
                if episodes is not None and self.episodes_done >= episodes:
                    break
                obs = self._reset()
                ep, step = ep + 1, 0
            k += 1
            now = clock()
            if now > t0 + (k + 1) * period:  # late by more than a period: no burst, the next tick ahead
                nxt = int(math.floor((now - t0) / period)) + 1
                self.overruns += 1
                self.ticks_skipped += nxt - k
                k = nxt

    def stats(self) -> dict[str, Any]:
        s = period_error_stats(self.ticks, self.period, self.scheduled)  # lateness against the real schedule
        if len(self.wakes) >= 2:  # the loop's clock alone, without the agent's forward pass
            s["tick_period_error_s"] = period_error_stats(self.wakes, self.period)["period_error_s"]
            s["agent_forward_s"] = p50_p99_max(np.asarray(self.ticks) - np.asarray(self.wakes[: len(self.ticks)]))
        s.update({"steps": self.steps, "episodes": self.episodes_started, "episodes_finished": self.episodes_done,
                  "overruns": self.overruns, "ticks_skipped": self.ticks_skipped,
                  "duration_s": (self.ticks[-1] - self.t0) if self.ticks else 0.0,
                  "first_seed": self.seed0, "loadavg_1min": self.loadavg})
        return s


def reserve_loop_cpu(loop_cpu: Any) -> tuple[int, ...]:
    """Check ``loop_cpu`` is one of this process's CPUs and leaves at least one other; the others, sorted."""
    if not hasattr(os, "sched_setaffinity"):
        raise ValueError("loop_cpu needs CPU affinity (Linux)")
    allowed = sorted(os.sched_getaffinity(0))
    loop_cpu = check_count(loop_cpu, "loop_cpu", 0, 1 << 16)
    if loop_cpu not in allowed:
        raise ValueError(f"loop_cpu {loop_cpu} is not one of this process's CPUs {allowed}")
    if len(allowed) < 2:
        raise ValueError(f"loop_cpu {loop_cpu} would leave no CPU for the explainers (this process has "
                         f"{len(allowed)})")
    return tuple(c for c in allowed if c != loop_cpu)


#: RunConfig fields live mode has no use for (an offline run's step limit, seed list, fallback, metrics, backend)
LIVE_UNUSED = ("max_steps", "episode_seeds", "fallback", "metrics", "metrics_every", "backend")


def run_live(env: str | EnvSpec = "pendulum", explainers: Iterable[str] | None = None,
             config: RunConfig | None = None, *, params: Mapping[str, Mapping[str, Any]] | None = None,
             speed: float = 1.0, duration_s: float | None = None, baseline_seconds: float = 0.0,
             out_dir: str | Path | None = None, log: Callable[[str], Any] | None = None,
             threads_per_worker: int = 1, close_timeout: float = 10.0, agent_threads: int | None = 1,
             loop_cpu: int | None = None, hang_timeout_s: float | str | None = "auto",
             max_worker_rss_mb: float | str | None = "auto", sinks: Iterable[Any] | None = None,
             **options: Any) -> tuple[dict[str, Any], Path]:
    """Run an environment's agent on a wall clock with explainers attached live (module docstring).

    ``env``: an installed environment's name or its :class:`EnvSpec`; ``explainers``: plugin names (default:
    every installed one); ``config``: a :class:`~xaiframe.run.config.RunConfig` or its fields as keywords
    (live mode uses ``seed``, ``episodes``, ``fit_episodes``, ``trust_threshold``, ``overwrite``,
    ``progress`` and ``extra_meta``, and refuses the others set); ``params[name]``: constructor parameters over the environment's defaults (a
    ``time_budget_s="auto"`` becomes :func:`~xaiframe.live.auto_budget` per worker). ``speed`` in
    ``(0, MAX_SPEED]``: simulated seconds per wall-clock second (1 = real time). ``episodes`` (1 to
    ``MAX_EPISODES``) or ``duration_s`` (seconds, ``(0, MAX_DURATION_S]``), not both; neither:
    ``DEFAULT_DURATION_S``. ``baseline_seconds`` in ``[0, MAX_BASELINE_S]``: the loop alone first (0: no
    baseline). ``out_dir``: the run folder (default ``runs/ENV-TIMESTAMP``), empty or new unless
    ``overwrite``. ``threads_per_worker``: compute threads of each explainer process. ``agent_threads``:
    torch's intra-op threads in this process while the loop runs (the agent's forward pass; restored after;
    ``None`` leaves them: torch's default of one per core made a small policy's forward stall on a loaded
    machine, which is also why the CLI's ``--threads`` defaults to 1). ``loop_cpu``: a CPU reserved for the
    control loop (Linux): the loop (baseline and attached alike) runs pinned to it and the explainer workers
    and the session's collector on the process's other CPUs (``None``, the default: all share every CPU,
    the loop winning by priority). ``hang_timeout_s``, ``max_worker_rss_mb``: the session's watchdog
    (:class:`~xaiframe.live.LiveSession`, :mod:`xaiframe.live.watchdog`). ``sinks``: the session's sinks
    (:mod:`xaiframe.live.sinks`, e.g. a :class:`~xaiframe.export.foxglove.FoxgloveSink`). Returns
    ``(summary, run_dir)``. Raises ``ValueError`` for bad arguments before any work (a
    :class:`LiveFitError` when no explainer could be fitted), the runner's ``AgentStepError`` when the agent
    or environment fails, and re-raises ``KeyboardInterrupt`` after closing the session.
    """

    # ------------------------------------------------------------ arguments, before any work
    config = resolve_config(config, options, "run_live")
    config.check_unused("live mode", LIVE_UNUSED)
    episodes, seed, fit_episodes = config.episodes, config.seed, config.fit_episodes
    overwrite, progress, trust_threshold, extra_meta = (config.overwrite, config.progress, config.trust_threshold,
                                                        config.extra_meta)
    speed = _number(speed, "speed", 0.0, MAX_SPEED, low_open=True)
    hang_timeout_s, max_worker_rss_mb = check_hang_timeout(hang_timeout_s), check_rss_limit(max_worker_rss_mb)
    if episodes is not None and duration_s is not None:
        raise ValueError("give episodes or duration_s, not both")
    if duration_s is not None:
        duration_s = _number(duration_s, "duration_s", 0.0, MAX_DURATION_S, low_open=True)
    elif episodes is None:
        duration_s = DEFAULT_DURATION_S
    baseline_seconds = _number(baseline_seconds, "baseline_seconds", 0.0, MAX_BASELINE_S, low_open=False)
    threads_per_worker = check_count(threads_per_worker, "threads_per_worker", 1, 256)
    close_timeout = _number(close_timeout, "close_timeout", 0.0, 3600.0, low_open=False)
    if agent_threads is not None:
        agent_threads = check_count(agent_threads, "agent_threads", 1, 256)
    worker_cpus = None if loop_cpu is None else reserve_loop_cpu(loop_cpu)
    sinks = check_sinks(sinks)
    say = log or (lambda msg: print(msg, file=sys.stderr))

    spec = env if isinstance(env, EnvSpec) else get_environment(env)
    if spec.load_agent is None:
        raise ValueError(f"environment {spec.name!r} ships no agent")
    instances = build_explainers(spec, explainers, params, seed)
    run_dir = Path(out_dir) if out_dir is not None else default_out_dir(spec.name)
    _precheck_out(run_dir, overwrite)
    environment = spec.make_env()
    black_box = spec.load_agent()
    period = float(environment.control_period_s) / speed

    # ------------------------------------------------------------ fitting (as compare)
    n_fit = spec.fit_episodes if fit_episodes is None else fit_episodes
    say(f"collecting agent trajectories for fitting ({n_fit} episodes)")
    try:
        traj = rollout_states(environment, black_box, n_fit, seed=seed + 100_000) if n_fit else None
    except Exception as exc:  # noqa: BLE001
        raise AgentStepError(f"the agent ({black_box.name}) or environment failed while collecting the fit "
                             f"trajectories: {error_text(exc)}") from exc
    data = FitData(domain=environment, trajectory_states=traj, env_name=spec.name)
    fitted: dict[str, Explainer] = {}
    fit_info: dict[str, dict[str, Any]] = {}
    for name, explainer in instances.items():
        say(f"fitting {name} ...")
        t0 = time.perf_counter()
        try:
            explainer.fit(black_box, data)
        except Exception as exc:  # noqa: BLE001 - a failing plugin is left out; the others go live
            fit_info[name] = {"kind": explainer.tags.kind,
                              "class": f"{type(explainer).__module__}.{type(explainer).__name__}",
                              "tags": dict(vars(explainer.tags)),
                              "params": params_json(explainer),
                              "fit_error": error_text(exc)}
            say(f"  {name} failed to fit and is left out: {fit_info[name]['fit_error']}")
            continue
        fit_info[name] = {"fit_time_s": time.perf_counter() - t0}
        fitted[name] = explainer
        say(f"  {name} fitted in {fit_info[name]['fit_time_s']:.2f} s")
    if not fitted:
        raise LiveFitError("no explainer could be fitted: " + "; ".join(
            f"{n}: {i['fit_error']}" for n, i in fit_info.items()))

    torch = sys.modules.get("torch")
    old_threads = None
    if agent_threads is not None and torch is not None:
        old_threads = torch.get_num_threads()
        torch.set_num_threads(agent_threads)
    # Everything built so far (the fitted explainers, the fit data) lives for the whole run: frozen out of the
    # collector's reach, a full collection in the loop no longer walks it (it took 165 ms with lmt and cfe).
    gc.collect()
    gc.freeze()
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(min(old_switch, SWITCH_INTERVAL_S))
    old_affinity = None
    if worker_cpus is not None:  # this thread (the loop) on its CPU; threads it starts re-pin themselves
        old_affinity = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {loop_cpu})
    try:
        return _run_phases(environment, black_box, spec, fitted, fit_info, traj, run_dir, period=period, speed=speed,
                           episodes=episodes, duration_s=duration_s, baseline_seconds=baseline_seconds, seed=seed,
                           overwrite=overwrite, progress=progress, say=say, trust_threshold=trust_threshold,
                           threads_per_worker=threads_per_worker, n_fit=n_fit, close_timeout=close_timeout,
                           agent_threads=agent_threads, extra_meta=extra_meta, loop_cpu=loop_cpu,
                           worker_cpus=worker_cpus, watchdog={"hang_timeout_s": hang_timeout_s,
                                                              "max_worker_rss_mb": max_worker_rss_mb},
                           sinks=sinks)
    finally:
        if old_affinity is not None:
            os.sched_setaffinity(0, old_affinity)
        sys.setswitchinterval(old_switch)
        gc.unfreeze()
        if old_threads is not None:
            torch.set_num_threads(old_threads)


def _run_phases(environment: Any, black_box: BlackBox, spec: EnvSpec, fitted: dict[str, Explainer],
                fit_info: dict[str, dict[str, Any]], traj: Any, run_dir: Path, *, period: float, speed: float,
                episodes: int | None, duration_s: float | None, baseline_seconds: float, seed: int,
                overwrite: bool, progress: bool, say: Callable[[str], Any], trust_threshold: float,
                threads_per_worker: int, n_fit: int, close_timeout: float,
                agent_threads: int | None, extra_meta: Mapping[str, Any] | None = None, loop_cpu: int | None = None,
                worker_cpus: tuple[int, ...] | None = None,
                watchdog: Mapping[str, Any] | None = None,
                sinks: list[Any] | None = None) -> tuple[dict[str, Any], Path]:

    # the agent's first one-state call may compile or load its kernel (xaiframe.core.jit: up to a second the first time
    # on a machine): before any clock starts, and before the workers fork, so that they inherit it
    obs, _ = environment.reset(seed=seed)
    warm_kernels(black_box, np.asarray(obs)[None, :])

    # ------------------------------------------------------------ (a) the loop alone
    loop_info: dict[str, Any] = {"speed": speed, "period_s": period, "spin_s": SPIN_S, "agent_threads": agent_threads}
    baseline: _Loop | None = None
    if baseline_seconds > 0:
        say(f"baseline: the control loop alone for {baseline_seconds:g} s (period {period * 1e3:.3g} ms)")
        bar = progress_bar(int(baseline_seconds / period), progress, f"baseline {spec.name}")
        baseline = _Loop(environment, black_box, period, seed + BASELINE_SEED_OFFSET, submit=None, bar=bar,
                         postfix=None)
        try:
            baseline.run(episodes=None, duration_s=baseline_seconds)
        finally:
            bar.close()
        loop_info["baseline"] = baseline.stats()

    # ------------------------------------------------------------ (b) with the explainers attached
    worst: dict[str, float] = {}

    def on_result(r: Any) -> None:
        if r.ok and not (r.staleness_s <= worst.get(r.method, -1.0)):
            worst[r.method] = r.staleness_s

    session = LiveSession(black_box, environment, fitted, run_dir, overwrite=overwrite, period_s=period,
                          control_period_s=float(environment.control_period_s), trajectory_states=traj, seed=seed,
                          env_name=spec.name, agent_name=spec.agent_description or black_box.name,
                          trust_threshold=trust_threshold, threads_per_worker=threads_per_worker, log=say,
                          on_result=on_result, cpus=worker_cpus, sinks=sinks, **(watchdog or {}))
    meta = session.meta
    if meta is not None:
        meta["live"]["loop_cpu"] = loop_cpu
        meta["live"]["worker_cpus"] = None if worker_cpus is None else list(worker_cpus)
    if meta is not None and extra_meta:  # e.g. own_agent: how to rebuild the environment (runner's extra_meta)
        meta.update({k: v for k, v in extra_meta.items()})
    if meta is not None:  # fitted here, before the session: its own fit times and the methods that failed
        for name, info in fit_info.items():
            if "fit_error" in info:
                meta["methods"][name] = info
            elif name in meta["methods"]:
                meta["methods"][name]["fit_time_s"] = info["fit_time_s"]
        meta.update({"episodes_requested": episodes, "duration_s": duration_s, "fit_episodes": int(n_fit)})

    def submit(x: np.ndarray, t: float, action: np.ndarray, reward: float, ep: int, step: int) -> None:
        session.submit(x, t, action=action, reward=reward, episode=ep, step=step)

    def postfix() -> str:
        if not worst:
            return ""
        m = max(worst, key=worst.get)
        return f"worst staleness {worst[m] * 1e3:.1f} ms ({m})"

    total = None
    if duration_s is not None:
        total = int(duration_s / period)
    elif getattr(getattr(environment, "spec", None), "max_episode_steps", None):
        total = episodes * environment.spec.max_episode_steps
    what = f"{episodes} episode(s)" if episodes is not None else f"{duration_s:g} s"
    say(f"live: {', '.join(fitted)} beside the loop for {what} at speed {speed:g} (period {period * 1e3:.3g} ms)")
    attached = _Loop(environment, black_box, period, seed, submit=submit, bar=None, postfix=postfix)
    interrupted: BaseException | None = None
    bar = progress_bar(total, progress, f"live {spec.name}")
    attached.bar = bar
    try:
        attached.run(episodes=episodes, duration_s=duration_s)
    except BaseException as exc:  # Ctrl-C, an agent failure: close the session (nothing lost), then re-raise
        interrupted = exc
        raise
    finally:
        bar.close()
        loop_info["attached"] = attached.stats()
        if interrupted is not None:
            loop_info["interrupted"] = True
            loop_info["stopped_by"] = type(interrupted).__name__
        loops = {"baseline": baseline, "attached": attached} if baseline is not None else {"attached": attached}
        if session.out is not None:
            try:
                write_text_atomic(session.out / LOOP_FILE, _loop_csv(loops))
            except OSError as exc:
                say(f"warning: cannot write {LOOP_FILE}: {exc}")
        try:
            summary = session.close(timeout=close_timeout, live_info={"loop": loop_info})
        except Exception:  # noqa: BLE001 - on the way out of an interrupt the interrupt is what is raised
            if interrupted is None:
                raise
            summary = None
    assert summary is not None
    return summary, run_dir
