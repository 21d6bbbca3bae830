"""A comparison's episodes as backend tasks: ``xaiframe compare --backend ray --seeds 0-9``.

The driver (:func:`xaiframe.run.runner.run_explained` with a ``backend``) fits the explainers once, as in-process,
and shares what one episode needs (:class:`xaiframe.run.episode.EpisodeSetup`: the environment, the agent, the
fitted explainers and the fallback, the trust and metrics settings) with the workers once. Each task runs one
episode exactly as the in-process runner does (:func:`xaiframe.run.episode.explain_episode`), keeping its rows in
memory (records as the CSV text their writers would write), and returns them; the driver writes each episode
whole into the one run folder when it and every earlier episode are done, in episode order, so the files are
those of an in-process run of the same seeds (byte for byte, apart from timestamps and latencies) and
``summarize_run``, ``report`` and ``view`` read them unchanged.

An episode whose agent or environment fails keeps its rows up to the failure, like an in-process run, and
is listed in ``run.json``'s ``failed_episodes``; a task that raised otherwise or whose worker was lost is
retried once and then listed the same way (no rows). The other episodes go on either way.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

from xaiframe.core.threads import driver_threads, use_threads
from xaiframe.run.config import RunConfig
from xaiframe.run.episode import AgentStepError, EpisodeSetup, FileSink, MemorySink, explain_episode
from xaiframe.run.tasks import Backend, TaskOutcome

__all__ = ["backend_meta", "explain_episode_task", "fan_out_episodes"]


def backend_meta(backend: Backend) -> dict[str, Any]:
    """``run.json``'s ``backend``: its name and task slots; the episodes' workers are added as they are written."""
    return {"name": str(backend.name), "workers": int(backend.workers), "episodes": []}


def explain_episode_task(task: tuple[int, int], shared: tuple[EpisodeSetup, dict[str, int]]) -> dict[str, Any]:
    """One episode ``(index, reset seed)`` on a worker: its rows in order, its steps, and the agent's or the
    environment's failure (``None`` when the episode ran to its end).

    The worker computes with the driver's thread counts (:mod:`xaiframe.core.threads`), so the episode
    is the one the driver would have run.
    """
    setup, threads = shared
    use_threads(threads)
    ep, seed = task
    sink = MemorySink(setup)
    error = None
    try:
        explain_episode(setup, ep, seed, sink)
    except AgentStepError as exc:
        error = str(exc)
    return {"events": sink.events, "steps": sink.steps_done, "error": error}


def fan_out_episodes(config: RunConfig, setup: EpisodeSetup, sink: FileSink,
                     failed: Callable[[dict[str, Any]], None], meta: dict[str, Any] | None = None) -> None:
    """Run the configuration's episodes (``config.reset_seeds``) as tasks of ``config.backend``; write each through
    ``sink`` in episode order.

    An episode finished before an earlier one waits in memory until the earlier ones are written. ``failed``
    gets ``{"episode", "seed", "error", "steps_written", "worker", "attempts"}`` of each failed episode, in
    episode order; ``meta["episodes"]`` (``run.json``'s ``backend``) gets each written episode's worker.
    """
    backend: Backend = config.backend
    if backend is None:
        raise ValueError("fan_out_episodes needs a configuration with a backend (config.backend is None)")
    ref = backend.share((setup, driver_threads()))
    tasks = [(i, int(s)) for i, s in enumerate(config.reset_seeds)]
    waiting: dict[int, TaskOutcome] = {}
    next_ep = 0
    for outcome in backend.run(explain_episode_task, tasks, shared=ref, retries=1):
        waiting[outcome.index] = outcome
        while next_ep in waiting:
            done = waiting.pop(next_ep)
            error, steps = done.error, 0
            if done.error is None:
                MemorySink.replay(done.value["events"], sink)
                error, steps = done.value["error"], int(done.value["steps"])
            if meta is not None:
                meta["episodes"].append({"episode": next_ep, "seed": tasks[next_ep][1], "worker": done.worker,
                                         "attempts": done.attempts})
            if error is not None:
                failed({"episode": next_ep, "seed": tasks[next_ep][1], "error": error, "steps_written": steps,
                        "worker": done.worker, "attempts": done.attempts})
            next_ep += 1
