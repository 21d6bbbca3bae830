"""build-tree's trees as backend tasks (``xaiframe_lmt.fanout``): the same tree as a local build.

The ``n_trees`` seeds (times the outputs in separate mode) of every fit - of every Algorithm 2 round - are one
task each; the driver keeps the data, the seeds and the choice of the best tree, so the tree and the saved file
(but its build time, date and checksum) equal the local build's, on the local backend and on a local Ray with
2 CPUs bound to 127.0.0.1 (skipped when the ray extra is not installed).
"""
from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from xaiframe_lmt.fanout import TreeJobsFailed, trees_on
from xaiframe_lmt.serialize import load_tree
from xaiframe_lmt.tree import LinearModelTree

from xaiframe.cli.main import main
from xaiframe.distributed import LocalBackend, TaskOutcome, open_backend

#: fields of a saved tree that say when and how fast it was built (and the checksum over them)
TIMING_FIELDS = ("build_seconds", "created")


class Counting:
    """A backend that passes everything to ``inner`` and keeps each task's outcome."""

    def __init__(self, inner) -> None:
        self.inner, self.name, self.workers = inner, inner.name, inner.workers
        self.outcomes: list[TaskOutcome] = []

    def share(self, obj):
        return self.inner.share(obj)

    def run(self, fn, tasks, shared=None, retries=1):
        for out in self.inner.run(fn, tasks, shared=shared, retries=retries):
            self.outcomes.append(out)
            yield out


class LosesTask(LocalBackend):
    """Task 1 of every run fails on every attempt, as a lost worker does."""

    def run(self, fn, tasks, shared=None, retries=1):
        for out in super().run(fn, tasks, shared=shared, retries=retries):
            yield TaskOutcome(1, None, "WorkerCrashedError: the worker died", "lost", retries + 1) \
                if out.index == 1 else out


def data(n: int = 600, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (n, 3))
    Y = np.c_[np.where(X[:, 0] > 0, 2 * X[:, 1], -X[:, 2]), np.sin(3 * X[:, 0]) + X[:, 1] * X[:, 2]]
    return X, Y


def same_trees(a: LinearModelTree, b: LinearModelTree) -> None:
    assert len(a.trees_) == len(b.trees_)
    for ta, tb in zip(a.trees_, b.trees_):
        for f in ("feature", "threshold", "left", "right", "coef", "intercept", "n_samples"):
            np.testing.assert_array_equal(getattr(ta, f), getattr(tb, f), err_msg=f)
    X = np.random.default_rng(9).uniform(-1.5, 1.5, (500, 3))
    assert np.array_equal(a.predict(X), b.predict(X))  # bitwise


def tree_params(**kw) -> dict:
    return {"max_leaves": 12, "min_samples_leaf": 10, "jitter": 0.5, "random_state": 3, **kw}


@pytest.mark.parametrize("params, tasks", [({"n_trees": 3}, 3),
                                           ({"n_trees": 2, "multi_output": "separate"}, 4)])
def test_local_backend_builds_the_local_tree(params, tasks):
    X, Y = data()
    plain = LinearModelTree(**tree_params(**params)).fit(X, Y)
    backend = Counting(LocalBackend())
    with trees_on(backend):
        fanned = LinearModelTree(**tree_params(**params)).fit(X, Y)
    assert sorted(o.index for o in backend.outcomes) == list(range(tasks))
    same_trees(plain, fanned)
    assert fanned.validation_scores_ == plain.validation_scores_
    # the trees differ by seed, so picking the best is a real choice
    assert len(set(plain.validation_scores_[0])) > 1
    # outside the block the fit is local again
    LinearModelTree(**tree_params(**params)).fit(X, Y)
    assert len(backend.outcomes) == tasks


def test_a_tree_that_fails_on_every_attempt_fails_the_build():
    X, Y = data()
    with trees_on(LosesTask()), pytest.raises(TreeJobsFailed, match=r"tree 2 of 3 \(seed \d+, outputs \[0, 1\]\) "
                                                                     r"failed on worker lost after 2 attempts"):
        LinearModelTree(**tree_params(n_trees=3)).fit(X, Y)


def test_jobs_goes_with_the_local_backend(capsys):
    assert main(["build-tree", "--seeds", "2", "--jobs", "2", "--backend", "ray"]) == 2
    assert "--jobs sizes a build on this machine" in capsys.readouterr().err


# ----------------------------------------------------------------------------- Ray
@pytest.fixture(scope="module")
def ray_backend():
    ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'xaiframe[ray]')")
    from ray import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    with open_backend("ray", workers=2) as backend:
        yield backend
    assert not ray.is_initialized()


def test_ray_builds_the_local_tree(ray_backend):
    X, Y = data()
    plain = LinearModelTree(**tree_params(n_trees=4)).fit(X, Y)
    backend = Counting(ray_backend)
    with trees_on(backend):
        fanned = LinearModelTree(**tree_params(n_trees=4)).fit(X, Y)
    same_trees(plain, fanned)
    assert sorted(o.index for o in backend.outcomes) == [0, 1, 2, 3]
    assert all(o.ok and o.worker != "local" and o.worker.count("/") == 1 for o in backend.outcomes)


def test_build_tree_on_ray_saves_the_local_file(tmp_path, ray_backend, capsys):
    """Pendulum, 3 seeds and 2 Algorithm 2 rounds (the rounds stay in the driver, each round's trees fan out)."""
    common = ["build-tree", "--env", "pendulum", "--leaves", "16", "--samples", "1500", "--episodes", "1",
              "--seeds", "3", "--iterations", "2", "--no-on-policy", "--no-progress"]
    assert main([*common, "--out", str(tmp_path / "local.json")]) == 0, capsys.readouterr().err
    assert main([*common, "--backend", "ray", "--out", str(tmp_path / "ray.json")]) == 0, capsys.readouterr().err
    docs = [json.loads((tmp_path / f).read_text()) for f in ("local.json", "ray.json")]
    assert len(docs[0]["metadata"]["history"]) == 2
    for d, name in zip(docs, ("local.json", "ray.json")):
        for f in TIMING_FIELDS:
            d["metadata"].pop(f)
        d.pop("checksum")
        # the command that rebuilds it: the same but for its own --out (the backend changes nothing, so it is not in it)
        command = d["metadata"].pop("command")
        assert command.endswith(f"--out {tmp_path / name}") and "--backend" not in command
    assert docs[0] == docs[1]
    local, ray_tree = load_tree(tmp_path / "local.json"), load_tree(tmp_path / "ray.json")
    X = np.random.default_rng(1).uniform([-1, -1, -8], [1, 1, 8], (1000, 3))
    assert np.array_equal(local.predict(X), ray_tree.predict(X))
