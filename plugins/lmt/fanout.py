"""``xaiframe build-tree --backend ray``: a fit's randomised trees as backend tasks (:mod:`xaiframe.distributed`).

What is independent fans out: the ``n_trees`` seeds of a fit (``--seeds``; times the outputs with
``--separate``) are one task each, on the fit's training data shared with the workers once. Algorithm 2's
``iterations`` stay sequential, in the driver: each round adds the states where the previous round's best tree
disagrees with the agent, so round k + 1 needs round k; within every round its ``n_trees`` trees fan out. (With
``--seeds 1`` there is one tree per round and nothing to fan out.) The driver keeps the seeds, the data and the
choice of the best tree, and the workers compute with its thread counts
(:mod:`xaiframe.core.threads`), so the tree - and the saved file, but its build time and date - is
the one a local build makes.
"""
from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from xaiframe.distributed import Backend
from xaiframe.core.threads import driver_threads, use_threads

from .structure import TreeArrays
from .tree import TREE_JOBS

__all__ = ["TreeJobsFailed", "trees_on"]


class TreeJobsFailed(RuntimeError):
    """A tree task failed (raised, or its worker was lost) on every attempt; the build has no tree."""


def _tree_task(job: tuple[int, list[int]], shared: tuple[Callable[..., TreeArrays], tuple, dict[str, int]]
               ) -> TreeArrays:
    """On a worker: one tree ``(seed, outputs)`` with the driver's thread counts."""
    build, data, threads = shared
    use_threads(threads)
    return build(job, data)


@contextmanager
def trees_on(backend: Backend, progress: bool = False) -> Iterator[None]:
    """Within the block, every :class:`~xaiframe_lmt.tree.LinearModelTree` fit with more than one tree builds
    its trees as tasks of ``backend`` (retried once; one still failing raises :class:`TreeJobsFailed`)."""

    def run(build: Callable[..., TreeArrays], jobs: list[tuple[int, list[int]]], data: tuple) -> list:
        from tqdm.auto import tqdm

        ref = backend.share((build, data, driver_threads()))
        trees: list[Any] = [None] * len(jobs)
        with tqdm(total=len(jobs), desc=f"LMT trees ({backend.name})", unit="tree", file=sys.stderr,
                  disable=not progress, leave=False) as bar:
            for out in backend.run(_tree_task, jobs, shared=ref, retries=1):
                if out.error is not None:
                    seed, outs = jobs[out.index]
                    raise TreeJobsFailed(f"tree {out.index + 1} of {len(jobs)} (seed {seed}, outputs {outs}) failed "
                                         f"on worker {out.worker} after {out.attempts} attempts: {out.error}")
                trees[out.index] = out.value
                bar.update(1)
        return trees

    token = TREE_JOBS.set(run)
    try:
        yield
    finally:
        TREE_JOBS.reset(token)
