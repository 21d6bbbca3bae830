"""Trust-driven tree repair (xaiframe_lmt.repair, LMTExplainer(extra_states=...), build-tree --add-states)."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from toy import ToyCartEnv

from xaiframe import BlackBox, FitData
from xaiframe.cli.main import main as cli_main
from xaiframe.run.runner import run_explained
from xaiframe_lmt.explainer import LMTExplainer
from xaiframe_lmt.repair import (RepairInputError, episode_fidelity, read_run_states, repair_tree,
                                 untrusted_mask)
from xaiframe_lmt.serialize import load_tree

#: the bump: a region where the policy jumps by 1.5 N (37.5 % of the 4 N range); random states rarely land in it
BUMP_P, BUMP_V = (0.5, 0.55), (-0.05, 0.05)


def _bump_policy(X: np.ndarray) -> np.ndarray:
    base = 2.0 * np.tanh(-1.5 * X[:, :1] - X[:, 1:2])
    inside = ((X[:, 0] >= BUMP_P[0]) & (X[:, 0] <= BUMP_P[1]) & (X[:, 1] >= BUMP_V[0]) & (X[:, 1] <= BUMP_V[1]))
    return np.clip(base + 1.5 * inside[:, None], -2.0, 2.0)


def bump_bb() -> BlackBox:
    return BlackBox.from_callable(_bump_policy, ("p", "v"), ("force",), name="bump policy")


def small(**kw) -> LMTExplainer:
    return LMTExplainer(**{"max_leaves": 8, "min_samples_leaf": 20, "n_samples": 2000, "jitter": 0.0,
                           "use_shipped": False, **kw})


def _gap_pct(est, bb, X):
    return 100 * np.abs(est.predict(X) - bb(X))[:, 0] / 4.0


def test_extra_states_repair_the_region_the_tree_missed():
    """Known answer: the first tree smooths the bump away; with the bump's states added, it is within 5 %."""
    bb, env = bump_bb(), ToyCartEnv()
    rng = np.random.default_rng(3)
    inner = np.column_stack([rng.uniform(0.51, 0.54, 30), rng.uniform(-0.04, 0.04, 30)])
    before = small().fit(bb, FitData(env))
    assert _gap_pct(before.tree_model_, bb, inner).min() > 20.0
    after = small(extra_states=inner, extra_copies=20).fit(bb, FitData(env))
    assert after.n_extra_ == 600 and after.n_train_ == before.n_train_ + 600
    assert _gap_pct(after.tree_model_, bb, inner).max() < 5.0  # below the trust threshold
    # fresh states of the bump (not the ones added) are repaired too: the leaf covers the region, not points
    fresh = np.column_stack([rng.uniform(0.51, 0.54, 200), rng.uniform(-0.04, 0.04, 200)])
    assert np.mean(_gap_pct(after.tree_model_, bb, fresh) < 5.0) > 0.95
    # the held-out test states are the same with and without extras (drawn before them): a fair before/after
    np.testing.assert_array_equal(after._test[0], before._test[0])
    assert after.test_fidelity(before.tree_model_) == before.fidelity_


def test_neighbours_jitter_used_features_only_and_copies_are_exact():
    bb, env = bump_bb(), ToyCartEnv()
    X = np.array([[0.55, 0.0], [-0.3, 0.4]])
    e = small(extra_states=X, extra_copies=5, extra_radius=0.05, exclude_features=["v"]).fit(bb, FitData(env))
    added = e._extra_training_states(bb, env.sample_states(2000, np.random.default_rng(0)), ("p", "v"))
    assert added.shape == (10, 2)
    np.testing.assert_array_equal(added[:2], X)
    np.testing.assert_array_equal(added[2:, 1], np.repeat(X[:, 1], 4))  # excluded feature unchanged
    assert 0 < np.abs(added[2:, 0] - np.repeat(X[:, 0], 4)).max() < 0.5
    copies = small(extra_states=X, extra_copies=3)._extra_training_states(bb, X, ("p", "v"))
    np.testing.assert_array_equal(copies, np.concatenate([X, np.repeat(X, 2, axis=0)]))


@pytest.mark.parametrize("kw, msg", [
    ({"extra_states": "abc"}, "extra_states must be None or a 2-D array"),
    ({"extra_states": [[1.0, np.nan]]}, "row 0 is not finite"),
    ({"extra_states": np.zeros((0, 2))}, "non-empty 2-D array"),
    ({"extra_states": [1.0, 2.0]}, "non-empty 2-D array"),
    ({"extra_copies": 0}, "extra_copies"),
    ({"extra_radius": 2.0}, "extra_radius"),
    ({"extra_states": [[0.0, 0.0]], "tree_path": __file__}, "tree_path"),
])
def test_extra_parameters_are_validated(kw, msg):
    e = LMTExplainer(**kw)
    with pytest.raises(ValueError, match=msg):
        e.validate_params()


def test_extra_states_of_the_wrong_width_fail_in_fit():
    with pytest.raises(ValueError, match="extra_states"):
        small(extra_states=[[0.0, 0.0, 0.0]]).fit(bump_bb(), FitData(ToyCartEnv()))


# ------------------------------------------------------------------ run folders
@pytest.fixture(scope="module")
def bump_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "bump"
    lmt = LMTExplainer(max_leaves=4, min_samples_leaf=20, n_samples=500, use_shipped=False)
    run_explained(ToyCartEnv(), bump_bb(), {"lmt": lmt}, out, episodes=4, fit_episodes=2, seed=0, progress=False,
                  log=lambda m: None)
    return out


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _manual_untrusted(rows, threshold_pct):
    gap = np.array([abs(float(r["pred.force"]) - float(r["action.force"])) / 4.0 * 100 for r in rows])
    return (gap > threshold_pct) | ~np.isfinite(gap) | np.array([r["ok"] != "1" for r in rows])


def test_states_read_from_a_run_are_exactly_its_untrusted_rows(bump_run):
    rows = _rows(bump_run / "records" / "lmt.csv")
    for thr in (5.0, 1.0, 20.0):
        rs = read_run_states(bump_run, threshold_pct=thr)
        want = _manual_untrusted(rows, thr)
        np.testing.assert_array_equal(rs.untrusted, want)
        states = np.array([[float(r["state.p"]), float(r["state.v"])] for r in rows])
        np.testing.assert_array_equal(rs.untrusted_states, states[want])
        assert rs.verdict_source == "computed" and rs.threshold_pct == thr
    assert 0 < read_run_states(bump_run, threshold_pct=5.0).untrusted.sum() < len(rows)
    if "trusted" in rows[0]:  # the runner's own verdict is used as written
        rs = read_run_states(bump_run)
        assert rs.verdict_source == "trusted column"
        np.testing.assert_array_equal(rs.untrusted, np.array([r["trusted"] == "0" for r in rows]))


def test_old_run_folders_without_a_trusted_column_are_judged_from_pred_and_action(bump_run, tmp_path):
    import shutil

    old = tmp_path / "old"
    shutil.copytree(bump_run, old)
    rows = _rows(old / "records" / "lmt.csv")
    drop = {c for c in rows[0] if c in ("trusted", "trust_reason") or c.startswith(("gap.", "gap_pct."))}
    cols = [c for c in rows[0] if c not in drop]
    with open(old / "records" / "lmt.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, cols, extrasaction="ignore", lineterminator="\r\n")
        w.writeheader()
        w.writerows(rows)
    rs = read_run_states(old)
    assert rs.verdict_source == "computed" and rs.threshold_pct == 5.0
    np.testing.assert_array_equal(rs.untrusted, _manual_untrusted(rows, 5.0))


def test_repair_tree_from_a_run_lowers_the_untrusted_share(bump_run):
    bb, env = bump_bb(), ToyCartEnv()
    res = repair_tree(bb, env, [bump_run], threshold_pct=5.0, extra_copies=20, extra_radius=0.01)
    assert res.recorded_match  # the run's saved tree reproduces its recorded predictions
    assert res.n_untrusted == int(read_run_states(bump_run, threshold_pct=5.0).untrusted.sum())
    assert res.n_added == 20 * res.n_untrusted
    assert res.explainer.max_leaves == 4  # the old tree's parameters, from its file
    assert res.episodes_after["untrusted_share"] < res.episodes_before["untrusted_share"]
    assert res.episodes_before == episode_fidelity(res.old_tree, res.runs, 5.0)
    d = res.as_dict()
    json.dumps(d)
    assert d["heldout_after"]["n_test"] == d["heldout_before"]["n_test"]


def test_untrusted_mask_known_answers():
    gap = np.array([[1.0, 2.0], [6.0, 0.0], [np.nan, 0.0], [0.0, 5.0]])
    np.testing.assert_array_equal(untrusted_mask(gap, 5.0), [False, True, True, False])
    np.testing.assert_array_equal(untrusted_mask(gap, 5.0, judged=[False, True]), [False, False, False, False])


def test_bad_run_folders_give_clear_errors(bump_run, tmp_path):
    with pytest.raises(ValueError, match="no such directory"):
        read_run_states(tmp_path / "nope")
    with pytest.raises(RepairInputError, match="is a run of environment 'ToyCartEnv', not 'pendulum'"):
        read_run_states(bump_run, env="pendulum")
    with pytest.raises(RepairInputError, match=r"features \['p', 'v'\] are not the tree's \['a', 'b'\]"):
        read_run_states(bump_run, feature_names=["a", "b"])
    with pytest.raises(RepairInputError, match="trust threshold"):
        read_run_states(bump_run, threshold_pct=0)
    other = BlackBox.from_callable(lambda X: np.zeros((len(X), 1)), ("p", "v"), ("force",), name="zero")
    with pytest.raises(RepairInputError, match="does not reproduce the run's recorded actions"):
        repair_tree(other, ToyCartEnv(), [bump_run])
    with pytest.raises(RepairInputError, match="nothing to repair"):
        repair_tree(bump_bb(), ToyCartEnv(), [bump_run], threshold_pct=100.0)
    # a run without lmt records
    from toy import ExactLinearExplainer

    no_lmt = tmp_path / "nolmt"
    run_explained(ToyCartEnv(), bump_bb(), {"toy_exact": ExactLinearExplainer()}, no_lmt, episodes=1, fit_episodes=0,
                  progress=False, log=lambda m: None)
    with pytest.raises(RepairInputError, match="has no lmt records .*toy_exact"):
        read_run_states(no_lmt)
    # a run whose tree was not saved
    import shutil

    nofit = tmp_path / "nofit"
    shutil.copytree(bump_run, nofit)
    shutil.rmtree(nofit / "fitted")
    with pytest.raises(RepairInputError, match="has no saved tree.*--tree"):
        repair_tree(bump_bb(), ToyCartEnv(), [nofit])


# ------------------------------------------------------------------ CLI
@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory):
    from xaiframe.run.runner import compare

    out = tmp_path_factory.mktemp("prun") / "run"
    compare("pendulum", ["lmt"], params={"lmt": {"max_leaves": 6, "n_samples": 2000, "use_shipped": False}},
            episodes=1, fit_episodes=1, out_dir=out, progress=False, log=lambda m: None)
    return out


@pytest.mark.slow
def test_build_tree_add_states_end_to_end_on_pendulum(pendulum_run, tmp_path, capsys):
    out = tmp_path / "repaired.json"
    code = cli_main(["build-tree", "--add-states", str(pendulum_run), "--samples", "3000", "--leaves", "16",
                     "--no-progress", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    assert "untrusted" in text and "MAE before" in text and "held-out" in text and "saved" in text
    est, meta = load_tree(out, with_metadata=True)
    assert est.structure()["leaves"] == 16 and meta["env"] == "pendulum"
    rs = read_run_states(pendulum_run)
    rep = meta["repair"]
    assert rep["n_untrusted"] == int(rs.untrusted.sum()) > 0 and rep["n_added"] == 20 * rep["n_untrusted"]
    assert len(meta["extra_states"]) == rep["n_untrusted"]
    assert "extra_states" not in meta["explainer_params"]
    assert rep["episodes_after"]["untrusted_share"] < rep["episodes_before"]["untrusted_share"]
    # a second round on the repaired tree keeps the first round's states (the data set only grows)
    out2 = tmp_path / "again.json"
    assert cli_main(["build-tree", "--add-states", str(pendulum_run), "--tree", str(out), "--trust-threshold", "2",
                     "--samples", "3000", "--leaves", "16", "--extra-copies", "5", "--no-progress",
                     "--out", str(out2)]) == 0
    meta2 = load_tree(out2, with_metadata=True)[1]
    n2 = int(read_run_states(pendulum_run, threshold_pct=2.0).untrusted.sum())
    assert len(meta2["extra_states"]) == rep["n_untrusted"] + n2
    assert meta2["repair"]["threshold_pct"] == 2.0 and meta2["repair"]["n_added"] == 5 * len(meta2["extra_states"])


def _err(capsys, argv):
    code = cli_main(argv)
    err = capsys.readouterr().err.strip()
    return code, err


def test_build_tree_add_states_bad_input(pendulum_run, bump_run, tmp_path, capsys):
    code, err = _err(capsys, ["build-tree", "--tree", "x.json"])
    assert code == 2 and "--tree only applies to a repair" in err and len(err.splitlines()) == 1
    code, err = _err(capsys, ["build-tree", "--add-states", str(tmp_path / "nope")])
    assert code == 2 and "no such directory" in err and len(err.splitlines()) == 1
    code, err = _err(capsys, ["build-tree", "--env", "docking", "--add-states", str(pendulum_run)])
    assert code == 2 and "is a run of environment 'pendulum', not 'docking'" in err
    code, err = _err(capsys, ["build-tree", "--add-states", str(pendulum_run), "--trust-threshold", "0"])
    assert code == 2 and "--trust-threshold" in err
    code, err = _err(capsys, ["build-tree", "--add-states", str(pendulum_run), "--add-states", str(bump_run)])
    assert code == 2 and "is a run of environment 'ToyCartEnv', not 'pendulum'" in err
    code, err = _err(capsys, ["build-tree", "--add-states", str(pendulum_run), "--tree", str(bump_run / "fitted" /
                                                                                         "lmt.tree.json")])
    assert code == 2 and "has features ['p', 'v']" in err
