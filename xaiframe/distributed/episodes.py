"""A comparison's episodes as backend tasks: ``xaiframe compare --backend ray --seeds 0-9``.

The driver (:func:`xaiframe.runner.run_explained` with a ``backend``) fits the explainers once, as in-process,
and shares what one episode needs (:class:`xaiframe.runner._EpisodeSetup`: the environment, the agent, the
fitted explainers and the fallback, the trust and metrics settings) with the workers once. Each task runs one
episode exactly as the in-process runner does (:func:`xaiframe.runner._explain_episode`), keeping its rows in
memory (records as the CSV text their writers would write), and returns them; the driver writes each episode
whole into the one run folder when it and every earlier episode are done, in episode order, so the files are
those of an in-process run of the same seeds (byte for byte, apart from timestamps and latencies) and
``summarize_run``, ``report`` and ``view`` read them unchanged.

An episode whose agent or environment fails keeps its rows up to the failure, like an in-process run, and
is listed in ``run.json``'s ``failed_episodes``; a task that raised otherwise or whose worker was lost is
retried once and then listed the same way (no rows). The other episodes go on either way.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from ..runner import (
    AgentStepError,
    _EpisodeSetup,
    _explain_episode,
    _FileSink,
    _MemorySink,
)
from .backend import Backend, TaskOutcome
from ..threads import driver_threads, use_threads

__all__ = ["backend_meta", "explain_episode_task", "fan_out_episodes"]


def backend_meta(backend: Backend) -> dict[str, Any]:
    """``run.json``'s ``backend``: its name and task slots; the episodes' workers are added as they are written."""
    return {"name": str(backend.name), "workers": int(backend.workers), "episodes": []}


def explain_episode_task(task: tuple[int, int], shared: tuple[_EpisodeSetup, dict[str, int]]) -> dict[str, Any]:
    """One episode ``(index, reset seed)`` on a worker: its rows in order, its steps, and the agent's or the
    environment's failure (``None`` when the episode ran to its end).

    The worker computes with the driver's thread counts (:mod:`xaiframe.threads`), so the episode
    is the one the driver would have run.
    """
    setup, threads = shared
    use_threads(threads)
    ep, seed = task
    sink = _MemorySink(setup)
    error = None
    try:
        _explain_episode(setup, ep, seed, sink)
    except AgentStepError as exc:
        error = str(exc)
    return {"events": sink.events, "steps": sink.steps_done, "error": error}


def fan_out_episodes(backend: Backend, setup: _EpisodeSetup, seeds: Sequence[int], sink: _FileSink,
                     failed: Callable[[dict[str, Any]], None], meta: dict[str, Any] | None = None) -> None:
    """Run episode ``i`` from ``seeds[i]`` as a task of ``backend``; write each through ``sink`` in episode order.

    An episode finished before an earlier one waits in memory until the earlier ones are written. ``failed``
    gets ``{"episode", "seed", "error", "steps_written", "worker", "attempts"}`` of each failed episode, in
    episode order; ``meta["episodes"]`` (``run.json``'s ``backend``) gets each written episode's worker.
    """
    ref = backend.share((setup, driver_threads()))
    tasks = [(i, int(s)) for i, s in enumerate(seeds)]
    waiting: dict[int, TaskOutcome] = {}
    next_ep = 0
    for outcome in backend.run(explain_episode_task, tasks, shared=ref, retries=1):
        waiting[outcome.index] = outcome
        while next_ep in waiting:
            done = waiting.pop(next_ep)
            error, steps = done.error, 0
            if done.error is None:
                _MemorySink.replay(done.value["events"], sink)
                error, steps = done.value["error"], int(done.value["steps"])
            if meta is not None:
                meta["episodes"].append({"episode": next_ep, "seed": tasks[next_ep][1], "worker": done.worker,
                                         "attempts": done.attempts})
            if error is not None:
                failed({"episode": next_ep, "seed": tasks[next_ep][1], "error": error, "steps_written": steps,
                        "worker": done.worker, "attempts": done.attempts})
            next_ep += 1
