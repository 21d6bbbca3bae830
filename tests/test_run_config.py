"""One run configuration: RunConfig checks every option once, every mode takes it, the old keyword form still works."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from toy import ExactLinearExplainer, ToyCartEnv, toy_policy  # tests/toy.py

from xaiframe.core.limits import MAX_EPISODES, MAX_SEED
from xaiframe.run.config import RUN_CONFIG_FIELDS, RunConfig, resolve_config
from xaiframe.run.faithfulness import FaithfulnessConfig
from xaiframe.run.runner import compare, run_explained


def test_defaults_are_those_of_the_old_keywords():
    c = RunConfig()
    assert (c.n_episodes, c.max_steps, c.seed, c.episode_seeds, c.fit_episodes) == (1, None, 0, None, None)
    assert (c.trust_threshold, c.fallback, c.metrics, c.metrics_every) == (0.05, None, "fast", 1)
    assert (c.overwrite, c.progress, c.backend, c.extra_meta) == (False, True, None, None)
    assert c.reset_seeds == [0]
    assert isinstance(c.faithfulness, FaithfulnessConfig) and c.faithfulness.level == "fast"


@pytest.mark.parametrize("fields, error, says", [
    ({"episodes": 0}, ValueError, "episodes"),
    ({"episodes": MAX_EPISODES + 1}, ValueError, "episodes"),
    ({"episodes": 1.5}, (TypeError, ValueError), "episodes"),
    ({"seed": -1}, ValueError, "seed"),
    ({"seed": MAX_SEED + 1}, ValueError, "seed"),
    ({"max_steps": 0}, ValueError, "max_steps"),
    ({"fit_episodes": -1}, ValueError, "fit_episodes"),
    ({"episode_seeds": [3, 3]}, ValueError, "given twice"),
    ({"episode_seeds": []}, ValueError, "episode_seeds"),
    ({"episode_seeds": "0-3"}, TypeError, "episode_seeds"),
    ({"episodes": 2, "episode_seeds": [1, 2, 3]}, ValueError, "not both"),
    ({"trust_threshold": 0.0}, ValueError, "trust"),
    ({"trust_threshold": float("nan")}, ValueError, "trust"),
    ({"metrics": "everything"}, ValueError, "metrics"),
    ({"metrics_every": 0}, ValueError, "metrics_every"),
    ({"fallback": 3}, TypeError, "fallback"),
    ({"overwrite": "yes"}, TypeError, "overwrite"),
    ({"progress": 1}, TypeError, "progress"),
    ({"backend": object()}, TypeError, "backend"),
    ({"extra_meta": {"seed": 1}}, ValueError, "extra_meta"),
    ({"extra_meta": {"x": object()}}, ValueError, "extra_meta"),
])
def test_a_bad_value_is_refused_when_the_config_is_made_naming_the_field(fields, error, says):
    with pytest.raises(error, match=says):
        RunConfig(**fields)


def test_values_are_normalised_once_and_the_config_is_frozen():
    c = RunConfig(episode_seeds=[5, 2, 9], extra_meta={"own": 1})
    assert c.episode_seeds == (5, 2, 9) and c.episodes == 3 and c.reset_seeds == [5, 2, 9]
    assert c.extra_meta == {"own": 1}
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.seed = 3  # type: ignore[misc]
    assert c.replace(seed=4).seed == 4 and c.seed == 0
    with pytest.raises(ValueError, match="seed"):
        c.replace(seed=-4)  # a copy is checked like a new configuration


def test_the_keyword_form_and_the_config_are_one_or_the_other():
    assert resolve_config(None, {"seed": 3}, "f") == RunConfig(seed=3)
    c = RunConfig(seed=1)
    assert resolve_config(c, {}, "f") is c
    with pytest.raises(TypeError, match="not both"):
        resolve_config(c, {"seed": 2}, "f")
    with pytest.raises(TypeError, match="unexpected keyword argument.*stepz"):
        resolve_config(None, {"stepz": 2}, "f")
    with pytest.raises(TypeError, match="RunConfig"):
        resolve_config({"seed": 2}, {}, "f")  # type: ignore[arg-type]


def test_a_mode_refuses_a_field_it_does_not_use():
    RunConfig(seed=3).check_unused("live mode", ("metrics", "backend"))
    with pytest.raises(ValueError, match="live mode does not use metrics"):
        RunConfig(metrics="none").check_unused("live mode", ("metrics", "backend"))


def _toy():
    return ToyCartEnv(), toy_policy(), {"lin": ExactLinearExplainer()}


def test_run_explained_gives_the_same_run_from_a_config_as_from_keywords(tmp_path):
    env, bb, ex = _toy()
    a = run_explained(env, bb, ex, tmp_path / "kw", episodes=2, max_steps=7, seed=3, fit_episodes=1,
                      progress=False, log=lambda m: None, metrics="none")
    env, bb, ex = _toy()
    config = RunConfig(episodes=2, max_steps=7, seed=3, fit_episodes=1, progress=False, metrics="none")
    b = run_explained(env, bb, ex, tmp_path / "cfg", config, log=lambda m: None)
    assert a["methods"]["lin"]["n"] == b["methods"]["lin"]["n"] == 14
    ta = (tmp_path / "kw" / "trajectory.csv").read_text()
    tb = (tmp_path / "cfg" / "trajectory.csv").read_text()
    assert ta == tb  # the same episodes, step for step
    ra = np.genfromtxt(tmp_path / "kw" / "records" / "lin.csv", delimiter=",", names=True, dtype=None,
                       encoding="utf-8")
    rb = np.genfromtxt(tmp_path / "cfg" / "records" / "lin.csv", delimiter=",", names=True, dtype=None,
                       encoding="utf-8")
    attr = [n for n in ra.dtype.names if n.startswith("attr")]
    assert attr and all(np.array_equal(ra[n], rb[n]) for n in attr)
    meta = json.loads((tmp_path / "cfg" / "run.json").read_text())
    assert (meta["episodes_requested"], meta["max_steps"], meta["seed"], meta["fit_episodes"]) == (2, 7, 3, 1)


def test_run_explained_refuses_bad_options_before_touching_the_folder(tmp_path):
    env, bb, ex = _toy()
    with pytest.raises(ValueError, match="seed"):
        run_explained(env, bb, ex, tmp_path / "r", seed=-1, progress=False)
    with pytest.raises(TypeError, match="unexpected keyword"):
        run_explained(env, bb, ex, tmp_path / "r", episodez=2, progress=False)
    with pytest.raises(TypeError, match="not both"):
        run_explained(env, bb, ex, tmp_path / "r", RunConfig(), seed=2)
    assert not (tmp_path / "r").exists()


def test_compare_takes_a_config_or_the_old_keywords(tmp_path):
    kw, _ = compare("pendulum", ["lmt"], episodes=1, max_steps=4, seed=2, fit_episodes=0, progress=False,
                    metrics="none", out_dir=tmp_path / "kw", log=lambda m: None)
    cfg, run_dir = compare("pendulum", ["lmt"], RunConfig(max_steps=4, seed=2, fit_episodes=0, progress=False,
                                                          metrics="none"),
                           out_dir=tmp_path / "cfg", log=lambda m: None)
    assert run_dir == tmp_path / "cfg"
    assert kw["methods"]["lmt"]["n"] == cfg["methods"]["lmt"]["n"] == 4
    assert (tmp_path / "kw" / "trajectory.csv").read_text() == (tmp_path / "cfg" / "trajectory.csv").read_text()
    with pytest.raises(ValueError, match="episodes"):
        compare("pendulum", ["lmt"], episodes=0, out_dir=tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


def test_every_mode_takes_a_run_config():
    import inspect

    from xaiframe.dataset import explain_dataset
    from xaiframe.live.loop import run_live
    from xaiframe.run.fanout import fan_out_episodes

    for fn in (run_explained, compare, run_live, explain_dataset):
        assert "config" in inspect.signature(fn).parameters, fn.__name__
    # the Ray fan-out runs the episodes of a run's configuration (its backend and seeds), nothing of its own
    assert list(inspect.signature(fan_out_episodes).parameters)[:2] == ["config", "setup"]
    with pytest.raises(ValueError, match="backend"):
        fan_out_episodes(RunConfig(), None, None, print)
    assert set(RUN_CONFIG_FIELDS) >= {"episodes", "max_steps", "seed", "episode_seeds", "trust_threshold",
                                      "fallback", "metrics", "backend", "overwrite"}


def test_live_and_explain_dataset_refuse_what_they_do_not_use(tmp_path):
    from xaiframe.dataset import explain_dataset
    from xaiframe.live.loop import run_live

    with pytest.raises(ValueError, match="live mode does not use metrics"):
        run_live("pendulum", ["lmt"], RunConfig(metrics="none"), out_dir=tmp_path / "l")
    with pytest.raises(ValueError, match="explain_dataset does not use seed"):
        explain_dataset(np.zeros((2, 3)), object(), tmp_path / "d", RunConfig(seed=3))
    assert not (tmp_path / "l").exists() and not (tmp_path / "d").exists()
