"""A loaded tree's held-out states are never its training rows (issue 25 item 0, xaiframe_lmt.heldout)."""
from __future__ import annotations

import numpy as np
import pytest
from toy import ToyCartEnv, toy_policy

from xaiframe import FitData
from xaiframe.core.rollout import rollout_states
from xaiframe_lmt import tree as lmt_tree
from xaiframe_lmt.explainer import LMTExplainer
from xaiframe_lmt.fidelity import fidelity_table
from xaiframe_lmt.heldout import decode_row_hashes, drop_training_rows, encode_row_hashes, held_out_rng, row_hashes
from xaiframe_lmt.serialize import load_tree


@pytest.fixture(scope="module")
def toy():
    """The toy cart and its PD policy (row-major uniform sampling: a stream reused shows as identical rows)."""
    return ToyCartEnv(horizon=40), toy_policy()


def _rows(X: np.ndarray) -> set[bytes]:
    return {r.tobytes() for r in np.ascontiguousarray(X, dtype=np.float64)}


def _build_capturing(monkeypatch, env, agent, seed, traj, tmp_path):
    """A tree built (and saved) at ``seed``; the rows its builder was given."""
    seen = []
    real_fit = lmt_tree.LinearModelTree.fit

    def spy(self, X, Y, *a, **k):
        seen.append(np.array(X, dtype=np.float64))
        return real_fit(self, X, Y, *a, **k)

    monkeypatch.setattr(lmt_tree.LinearModelTree, "fit", spy)
    e = LMTExplainer(n_samples=2000, max_leaves=8, random_state=seed, use_shipped=False).fit(
        agent, FitData(env, trajectory_states=traj, env_name="toy"))
    monkeypatch.setattr(lmt_tree.LinearModelTree, "fit", real_fit)
    params = e.save_fitted(tmp_path / "t")
    return e, params, np.concatenate(seen)


def test_loaded_tree_at_the_builds_seed_never_tests_on_its_training_rows(monkeypatch, tmp_path, toy):
    env, agent = toy
    # two fit episodes: fewer trajectory rows than the training mix wants, so the random training states are the
    # first draw of default_rng(seed), the draw the held-out states once came from
    traj = rollout_states(env, agent, 2, seed=7 + 100_000)
    built, params, X_train = _build_capturing(monkeypatch, env, agent, 7, traj, tmp_path)
    train = _rows(X_train)
    # the same seed and the same trajectories, as compare --tree at the build's seed hands them in
    loaded = LMTExplainer(n_samples=2000, random_state=7, **params).fit(
        agent, FitData(env, trajectory_states=traj, env_name="toy"))
    assert loaded.source_ == "loaded"
    assert len(loaded.test_states_) >= 400 and not (_rows(loaded.test_states_) & train)
    # the reported error is the error on these fresh states, recomputed from scratch
    fresh = loaded.test_states_
    table = fidelity_table(agent(fresh), load_tree(params["tree_path"]).predict(fresh), agent.output_names,
                           env.action_low, env.action_high, built.tree_model_.structure())
    assert table["outputs"]["force"]["mae"] == pytest.approx(loaded.fidelity_["outputs"]["force"]["mae"], rel=1e-12)


def test_trajectory_rows_a_loaded_tree_trained_on_are_dropped(monkeypatch, tmp_path, toy):
    env, agent = toy
    traj = rollout_states(env, agent, 5, seed=7 + 100_000)
    _, params, X_train = _build_capturing(monkeypatch, env, agent, 7, traj, tmp_path)
    train = _rows(X_train)
    # fewer fit episodes than the build: the tail of these trajectories is partly the tree's training data
    short = rollout_states(env, agent, 2, seed=7 + 100_000)
    assert _rows(short[-80:]) & train  # (the premise)
    loaded = LMTExplainer(n_samples=2000, random_state=7, **params).fit(
        agent, FitData(env, trajectory_states=short, env_name="toy"))
    assert loaded.n_test_dropped_ > 0 and not (_rows(loaded.test_states_) & train)


def test_held_out_stream_is_not_the_training_stream():
    a = held_out_rng(0).random(5)
    assert not np.allclose(a, np.random.default_rng(0).random(5))
    np.testing.assert_array_equal(a, held_out_rng(0).random(5))  # reproducible from the seed
    assert not np.allclose(a, held_out_rng(1).random(5))


def test_row_hashes_round_trip_and_drop_exactly_the_listed_rows():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(3000, 4))
    h = row_hashes(X)
    assert h.dtype == np.uint32 and len(np.unique(h)) >= 2990
    np.testing.assert_array_equal(row_hashes(np.where(X == 0, -0.0, X)), h)
    Z = X.copy()
    Z[:, 2] = -0.0
    np.testing.assert_array_equal(row_hashes(Z), row_hashes(np.where(Z == 0, 0.0, Z)))  # -0.0 counts as 0.0
    doc = encode_row_hashes(X[:1000])
    np.testing.assert_array_equal(decode_row_hashes(doc), np.unique(h[:1000]))
    kept, n = drop_training_rows(X, decode_row_hashes(doc))
    assert n >= 1000 and len(kept) == len(X) - n and not (_rows(kept) & _rows(X[:1000]))
    assert n <= 1002  # a false match is rare (n / 2**32 per row)
    with pytest.raises(ValueError, match="training_rows"):
        decode_row_hashes({"kind": "other", "data": ""})
    with pytest.raises(ValueError, match="cannot decode"):
        decode_row_hashes({**doc, "data": "!!!"})
