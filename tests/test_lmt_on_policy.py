"""On-policy training data for the LMT (xaiframe_lmt.on_policy, LMTExplainer(on_policy=...), build-tree --on-policy)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from xaiframe import FitData
from xaiframe.cli.main import main as cli_main
from xaiframe.core.limits import MAX_FIT_EPISODES, MAX_SEED
from xaiframe.core.rollout import run_episode
from xaiframe.plugins import get_environment
from xaiframe_lmt.cli import parse_on_policy
from xaiframe_lmt.explainer import LMTExplainer
from xaiframe_lmt.heldout import row_hashes
from xaiframe_lmt.on_policy import (KINDS, SEED_BASE, OnPolicySpec, check_on_policy, collect_on_policy, episode_seed,
                                    resolve_on_policy, trajectory_gap_pct)
from xaiframe_lmt.serialize import load_tree

#: a few short rollouts of each kind: seconds, not minutes
SMALL = {"episodes": 3, "noise_episodes": 2, "kick_episodes": 2, "kick_steps": 5, "state_copies": 1, "rounds": 1,
         "refine_episodes": 1, "validation_episodes": 1, "max_steps": 120}
HELD_OUT_SEEDS = range(2_000_000, 2_000_003)


@pytest.fixture(scope="module")
def pendulum():
    spec = get_environment("pendulum")
    return spec.make_env(), spec.load_agent()


def small(**kw) -> LMTExplainer:
    return LMTExplainer(**{"n_samples": 1500, "max_leaves": 10, "use_shipped": False, "random_state": 3, **kw})


def _arrays(est) -> list[np.ndarray]:
    out = []
    for t in est.trees_:
        out += [np.asarray(getattr(t, f)) for f in sorted(vars(t)) if isinstance(getattr(t, f), np.ndarray)]
    return out


def test_same_seed_same_tree_other_seed_other_tree(pendulum):
    env, agent = pendulum
    a = small(on_policy=SMALL).fit(agent, FitData(env))
    b = small(on_policy=SMALL).fit(agent, FitData(env))
    c = small(on_policy=SMALL, random_state=4).fit(agent, FitData(env))
    arr_a, arr_b = _arrays(a.tree_model_), _arrays(b.tree_model_)
    assert len(arr_a) == len(arr_b) > 0
    for x, y in zip(arr_a, arr_b):
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()  # bit-identical
    np.testing.assert_array_equal(a.training_provenance_["row_hash"], b.training_provenance_["row_hash"])
    assert not np.array_equal(a.training_provenance_["row_hash"], c.training_provenance_["row_hash"])


def test_training_states_come_from_rollouts_of_the_agent(pendulum):
    env, agent = pendulum
    spec = OnPolicySpec(**{**SMALL, "state_noise": 0.01})
    data, scale = collect_on_policy(env, agent, spec, 3)
    counts = {k: int(data.of_kind(k).sum()) for k in KINDS}
    assert counts["agent"] > 0 and counts["action_noise"] > 0 and counts["kick"] > 0
    assert counts["state_noise"] == counts["agent"] + counts["action_noise"] + counts["kick"]
    for i in range(spec.episodes):  # every agent row is the agent's own episode from that seed, step by step
        s = episode_seed(3, "agent", i)
        m = data.of_kind("agent") & (data.seed == s)
        ep = run_episode(env, agent, s, spec.max_steps)
        np.testing.assert_array_equal(data.step[m], np.arange(ep.length))
        np.testing.assert_array_equal(data.X[m], ep.states)
    for kind in ("action_noise", "kick"):  # perturbed episodes start where the agent's episode from their seed does
        for s in np.unique(data.seed[data.of_kind(kind)]):
            m = data.of_kind(kind) & (data.seed == s)
            steps = data.step[m]
            np.testing.assert_array_equal(steps, np.arange(steps[0], steps[0] + len(steps)))  # one contiguous run
            if kind == "action_noise":
                assert steps[0] == 0
                np.testing.assert_array_equal(data.X[m][0], run_episode(env, agent, int(s), 1).states[0])
    src = ~data.of_kind("state_noise")
    jit = data.of_kind("state_noise")
    np.testing.assert_array_equal(data.seed[jit], data.seed[src])  # each copy names its source's episode and step
    np.testing.assert_array_equal(data.step[jit], data.step[src])
    dev = np.abs(data.X[jit] - data.X[src])
    assert np.all(dev <= 8 * 0.01 * scale + 1e-12) and dev.max() > 0
    # episode seeds lie above every run, fit (seed + 100000 + i) and held-out (2 000 000 ...) episode seed
    assert data.seed.min() >= SEED_BASE > MAX_SEED + 100_000 + MAX_FIT_EPISODES


def test_hybrid_rows_mix_a_rollout_state_with_a_sampled_one(pendulum):
    # the points lmt_shap's game queries: each hybrid row keeps a coalition (1 .. F-1 features) of the rollout
    # state its provenance names and takes the other features from a sampled state inside the domain
    env, agent = pendulum
    spec = OnPolicySpec(**{**SMALL, "hybrid_rows": 400})
    data, _ = collect_on_policy(env, agent, spec, 3)
    hyb = np.flatnonzero(data.of_kind("hybrid"))
    assert len(hyb) == 400
    roll = np.flatnonzero(np.isin(data.kind, [KINDS.index(k) for k in ("agent", "action_noise", "kick")]))
    where = {(int(data.seed[r]), int(data.step[r]), int(data.kind[r])): r for r in roll}
    F = data.X.shape[1]
    kept_sizes = []
    low, high = np.asarray(env.state_low, float), np.asarray(env.state_high, float)
    for h in hyb:
        sources = [r for (s, t, _), r in where.items() if s == data.seed[h] and t == data.step[h]]
        assert sources, "a hybrid row names a rollout row"
        kept = max(int((data.X[h] == data.X[r]).sum()) for r in sources)
        kept_sizes.append(kept)
        other = data.X[h] != data.X[sources[0]]
        assert np.all((data.X[h][other] >= low[other]) & (data.X[h][other] <= high[other]))
    assert min(kept_sizes) >= 1 and max(kept_sizes) <= F - 1  # a proper coalition: never all, never none
    assert len(set(kept_sizes)) > 1  # coalition sizes vary
    assert not collect_on_policy(env, agent, OnPolicySpec(**SMALL), 3)[0].of_kind("hybrid").any()  # off by default
    # the same seed gives the same hybrids
    np.testing.assert_array_equal(collect_on_policy(env, agent, spec, 3)[0].X[hyb], data.X[hyb])


def test_hybrid_donors_from_the_rollouts_are_rollout_rows(pendulum):
    # a background of trajectory states (docking's, with use_trajectory_states) lies where the agent went, far
    # outside the domain's box: the donors of the features not kept are then rollout rows, whole
    env, agent = pendulum
    spec = OnPolicySpec(**{**SMALL, "hybrid_rows": 300, "hybrid_donors": "rollouts"})
    data, _ = collect_on_policy(env, agent, spec, 3)
    hyb = np.flatnonzero(data.of_kind("hybrid"))
    roll = np.flatnonzero(np.isin(data.kind, [KINDS.index(k) for k in ("agent", "action_noise", "kick")]))
    R = data.X[roll]
    for h in hyb:
        src = [r for r in roll if data.seed[r] == data.seed[h] and data.step[r] == data.step[h]
               and np.any(data.X[h] == data.X[r])]
        assert src
        kept = data.X[h] == data.X[src[0]]
        # some rollout row holds every feature that was not kept (one donor, not a mix of several)
        donor_ok = np.all(R[:, ~kept] == data.X[h][~kept], axis=1)
        assert donor_ok.any()
    sampled = collect_on_policy(env, agent, OnPolicySpec(**{**SMALL, "hybrid_rows": 300}), 3)[0]
    assert not np.array_equal(sampled.X[hyb], data.X[hyb])
    with pytest.raises(ValueError, match="hybrid_donors must be one of"):
        resolve_on_policy({"hybrid_donors": "box"})
    assert parse_on_policy("hybrid_rows=10,hybrid_donors=rollouts") == {"hybrid_rows": 10,
                                                                        "hybrid_donors": "rollouts"}


def test_explainer_records_provenance_and_random_rows(pendulum):
    env, agent = pendulum
    e = small(on_policy=SMALL).fit(agent, FitData(env, env_name="pendulum"))
    prov = e.training_provenance_
    assert len(prov["kind"]) == e.n_train_
    assert int((prov["kind"] == KINDS.index("random")).sum()) == 1500  # n_samples sampled states, kept
    agent_rows = prov["kind"] == KINDS.index("agent")
    s0 = episode_seed(3, "agent", 0)
    ep = run_episode(env, agent, s0, SMALL["max_steps"])
    m = agent_rows & (prov["seed"] == s0)
    np.testing.assert_array_equal(prov["row_hash"][m], row_hashes(ep.states))
    assert e.on_policy_["rows"]["agent"]["episodes"] == SMALL["episodes"]
    assert [h["round"] for h in e.history_] == [0, 1] and e.history_[0]["added"] > 0
    assert e.history_[1]["n_train"] == e.history_[0]["n_train"] + e.history_[0]["added"]


def test_on_policy_beats_uniform_sampling_on_the_agents_trajectories(pendulum):
    env, agent = pendulum
    held = np.concatenate([run_episode(env, agent, s).states for s in HELD_OUT_SEEDS])
    A = agent(held)
    uniform = LMTExplainer(n_samples=3000, max_leaves=10, trajectory_fraction=0.0, use_shipped=False,
                           random_state=3).fit(agent, FitData(env))
    on = small(on_policy={**SMALL, "max_steps": None}).fit(agent, FitData(env))
    g_u = trajectory_gap_pct(uniform.tree_model_, held, A, env.action_low, env.action_high)
    g_o = trajectory_gap_pct(on.tree_model_, held, A, env.action_low, env.action_high)
    assert g_o.mean() < 0.7 * g_u.mean(), (g_o.mean(), g_u.mean())
    assert (g_o > 5).mean() <= (g_u > 5).mean()


@pytest.mark.parametrize("value, match", [({"episodes": 0}, "episodes"), ({"rounds": 1.5}, "rounds"),
                                          ({"action_noise": 2}, "action_noise"), ({"nope": 1}, "unknown"),
                                          ("yes", "must be None, true or a mapping"),
                                          ({"max_steps": 0}, "max_steps")])
def test_bad_on_policy_settings_are_named(value, match):
    with pytest.raises(ValueError, match=match):
        check_on_policy(value)
    with pytest.raises(ValueError, match=match):
        LMTExplainer(on_policy=value).validate_params()


def test_on_policy_needs_an_environment_and_no_iterations(pendulum):
    from xaiframe import BoxDomain

    _, agent = pendulum
    dom = BoxDomain(("x", "y", "theta_dot"), ("torque",), [-1, -1, -8], [1, 1, 8], [-2], [2])
    with pytest.raises(ValueError, match="needs an environment"):
        small(on_policy=SMALL).fit(agent, FitData(dom))
    with pytest.raises(ValueError, match="own refinement rounds"):
        small(on_policy=SMALL, iterations=2).validate_params()


def test_build_tree_on_policy_records_provenance_command_and_reloads(tmp_path, capsys):
    out = tmp_path / "op.json"
    spec = ",".join(f"{k}={v}" for k, v in SMALL.items())
    code = cli_main(["build-tree", "--env", "pendulum", "--leaves", "10", "--samples", "1000", "--episodes", "2",
                     "--seed", "5", "--on-policy", spec, "--out", str(out), "--no-progress"])
    assert code == 0, capsys.readouterr().err
    _, meta = load_tree(out, with_metadata=True)
    # --on-policy settings go over the environment's own (pendulum's hybrid rows stay)
    env_own = get_environment("pendulum").explainer_defaults["lmt"]["on_policy"]
    assert meta["explainer_params"]["on_policy"] == {**env_own, **SMALL}
    assert meta["on_policy"]["rows"]["agent"]["episodes"] == 3
    assert meta["command"].startswith("xaiframe build-tree --env pendulum --leaves 10 --samples 1000")
    assert "--on-policy" in meta["command"] and "--seed 5" in meta["command"]
    assert meta["training_rows"]["n_rows"] == 0  # on-policy rows need no hashes: their seeds are their own
    assert json.loads(json.dumps(meta["on_policy"])) == meta["on_policy"]
    assert cli_main(["build-tree", "--env", "pendulum", "--on-policy", "bogus=3", "--no-progress"]) == 2
    assert "bogus" in capsys.readouterr().err
