"""The safe SB3 loader: same deterministic actions as SB3's own load, and a malicious zip runs nothing."""
from __future__ import annotations

import base64
import io
import json
import os
import pickle
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

sb3 = pytest.importorskip("stable_baselines3")

from xaiframe.agents.sb3_safe import ObsNorm, load_sb3_safe, load_sb3_trusted
from xaiframe.agents.sb3_zip import Sb3AgentError, UnsafeAgentError, UnsupportedAgentError, read_sb3_zip, scan_pickle

EPS32 = float(np.finfo(np.float32).eps)

# (id, algorithm, gymnasium id, constructor kwargs): defaults and non-default net_arch / activation / gSDE
CASES = [
    ("ppo_pendulum_elu_dict", "ppo", "Pendulum-v1",
     dict(n_steps=64, batch_size=32, n_epochs=2, policy_kwargs=dict(net_arch=dict(pi=[32, 16], vf=[16]),
                                                                     activation_fn=torch.nn.ELU))),
    ("ppo_mcar_sde_squash", "ppo", "MountainCarContinuous-v0",
     dict(n_steps=64, batch_size=32, n_epochs=2, use_sde=True, policy_kwargs=dict(squash_output=True,
                                                                                   net_arch=[16]))),
    ("a2c_pendulum_default", "a2c", "Pendulum-v1", dict(n_steps=8)),
    ("a2c_mcar_leakyrelu", "a2c", "MountainCarContinuous-v0",
     dict(n_steps=8, use_sde=True, policy_kwargs=dict(net_arch=[8, 8], activation_fn=torch.nn.LeakyReLU))),
    ("sac_pendulum_gelu", "sac", "Pendulum-v1",
     dict(learning_starts=50, batch_size=32, policy_kwargs=dict(net_arch=dict(pi=[32, 32], qf=[16]),
                                                                activation_fn=torch.nn.GELU))),
    ("sac_mcar_sde", "sac", "MountainCarContinuous-v0",
     dict(learning_starts=50, batch_size=32, use_sde=True, policy_kwargs=dict(net_arch=[16, 16]))),
    ("td3_pendulum_silu", "td3", "Pendulum-v1",
     dict(learning_starts=50, batch_size=32, policy_kwargs=dict(net_arch=dict(pi=[32], qf=[32]),
                                                                activation_fn=torch.nn.SiLU))),
    ("td3_mcar", "td3", "MountainCarContinuous-v0",
     dict(learning_starts=50, batch_size=32, policy_kwargs=dict(net_arch=[64, 64]))),
    ("ddpg_pendulum_default", "ddpg", "Pendulum-v1", dict(learning_starts=50, batch_size=32)),
    ("ddpg_mcar_tanh", "ddpg", "MountainCarContinuous-v0",
     dict(learning_starts=50, batch_size=32, policy_kwargs=dict(net_arch=[16, 16], activation_fn=torch.nn.Tanh))),
]
_CLASSES = {"ppo": sb3.PPO, "a2c": sb3.A2C, "sac": sb3.SAC, "td3": sb3.TD3, "ddpg": sb3.DDPG}


def train(algo: str, gym_id: str, kwargs: dict, path: Path, steps: int = 200) -> Path:
    torch.manual_seed(0)
    model = _CLASSES[algo]("MlpPolicy", gym_id, seed=0, device="cpu", **kwargs)
    model.learn(steps)
    model.save(path)
    return path.with_suffix(".zip")


@pytest.fixture(scope="module")
def agents(tmp_path_factory):
    """Every case trained briefly and saved (module scope: trained once for all tests here)."""
    d = tmp_path_factory.mktemp("sb3")
    return {cid: (algo, gid, train(algo, gid, kw, d / cid)) for cid, algo, gid, kw in CASES}


def states(space, n=1000, seed=0):
    """States across the observation space and 50 % beyond it (exercising the action clipping)."""
    rng = np.random.default_rng(seed)
    lo, hi = space.low.astype(np.float64), space.high.astype(np.float64)
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    return rng.uniform(mid - 1.5 * half, mid + 1.5 * half, size=(n, len(lo)))


def sb3_load(path, algo):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return _CLASSES[algo].load(path, device="cpu")


@pytest.mark.slow
@pytest.mark.parametrize("case", [c[0] for c in CASES])
def test_safe_loader_reproduces_predict(agents, case):
    algo, gid, path = agents[case]
    env = gym.make(gid)
    model = sb3_load(path, algo)
    X = states(env.observation_space)
    ref, _ = model.predict(X.astype(np.float32), deterministic=True)
    for given in (None, algo):  # inferred from the zip, and named
        policy = load_sb3_safe(path, env.observation_space, env.action_space, algo=given)
        assert policy.algo == algo
        got = policy(X)
        scale = float(np.max(np.abs(env.action_space.high)))
        np.testing.assert_allclose(got, ref, rtol=4 * EPS32, atol=4 * EPS32 * scale)
    assert got.shape == (1000, env.action_space.shape[0])
    # the actions stay in the action space; a single state works as a batch of one
    assert (got >= env.action_space.low).all() and (got <= env.action_space.high).all()
    np.testing.assert_allclose(policy(X[0]), ref[:1], rtol=4 * EPS32, atol=4 * EPS32 * scale)


def test_non_default_architecture_is_read(agents):
    env = gym.make("Pendulum-v1")
    p = load_sb3_safe(agents["ppo_pendulum_elu_dict"][2], env.observation_space, env.action_space)
    assert (p.layer_sizes, p.activation, p.squash) == ([3, 32, 16, 1], "ELU", False)
    p = load_sb3_safe(agents["sac_pendulum_gelu"][2], env.observation_space, env.action_space)
    assert (p.layer_sizes, p.activation, p.squash) == ([3, 32, 32, 1], "GELU", True)
    p = load_sb3_safe(agents["td3_pendulum_silu"][2], env.observation_space, env.action_space)
    assert (p.layer_sizes, p.activation) == ([3, 32, 1], "SiLU")
    mc = gym.make("MountainCarContinuous-v0")
    p = load_sb3_safe(agents["ppo_mcar_sde_squash"][2], mc.observation_space, mc.action_space)
    assert p.squash and p.describe()["loader"].startswith("xaiframe.agents.sb3_safe")


def test_wrong_algo_and_wrong_env_are_refused(agents):
    env = gym.make("Pendulum-v1")
    path = agents["sac_pendulum_gelu"][2]
    with pytest.raises(Sb3AgentError, match="not ppo"):
        load_sb3_safe(path, env.observation_space, env.action_space, algo="ppo")
    mc = gym.make("MountainCarContinuous-v0")
    with pytest.raises(Sb3AgentError, match="shape"):
        load_sb3_safe(path, mc.observation_space, mc.action_space)
    wide = gym.spaces.Box(-4.0, 4.0, shape=(1,), dtype=np.float32)
    with pytest.raises(Sb3AgentError, match="RescaleAction"):
        load_sb3_safe(path, env.observation_space, wide)


def test_trusted_loader_warns_and_agrees(agents):
    algo, gid, path = agents["td3_mcar"]
    env = gym.make(gid)
    with pytest.warns(UserWarning, match="unpickles"):
        model = load_sb3_trusted(path)
    assert type(model).__name__ == "TD3"
    X = states(env.observation_space, 50)
    np.testing.assert_array_equal(model.predict(X.astype(np.float32), deterministic=True)[0],
                                  load_sb3_safe(path, env.observation_space, env.action_space)(X))


# ------------------------------------------------------------------------------------------ malicious files
class _RunsCode:
    """Unpickling this runs a shell command (what a malicious SB3 zip would carry)."""

    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


def _rewrite(src: Path, dst: Path, data_edit=None, member: tuple[str, bytes] | None = None) -> Path:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            blob = zin.read(info.filename)
            if info.filename == "data" and data_edit is not None:
                data = json.loads(blob)
                data_edit(data)
                blob = json.dumps(data).encode()
            if member is not None and info.filename == member[0]:
                blob = member[1]
            zout.writestr(info.filename, blob)
    return dst


def _payload(obj) -> str:
    return base64.b64encode(pickle.dumps(obj)).decode()


def test_payload_in_data_is_rejected_and_never_run(agents, tmp_path):
    marker = tmp_path / "pwned"
    payload = _payload(_RunsCode(f"touch {marker}"))
    # the payload is live: unpickling it (in another process) does create a marker
    live = tmp_path / "live"
    probe = base64.b64decode(_payload(_RunsCode(f"touch {live}")))
    subprocess.run([sys.executable, "-c", "import pickle,sys; pickle.loads(sys.stdin.buffer.read())"],
                   input=probe, check=True)
    assert live.exists()

    env = gym.make("Pendulum-v1")
    src = agents["sac_pendulum_gelu"][2]
    for field in ("policy_kwargs", "policy_class", "lr_schedule", "observation_space"):
        def edit(data, field=field):
            data[field] = {**(data[field] if isinstance(data[field], dict) else {}), ":serialized:": payload}

        bad = _rewrite(src, tmp_path / f"evil_{field}.zip", edit)
        with pytest.raises(UnsafeAgentError, match="posix.system|os.system|nt.system"):
            load_sb3_safe(bad, env.observation_space, env.action_space)
        assert not marker.exists()

    # a new field carrying code, and an import built on the stack from computed strings
    bad = _rewrite(src, tmp_path / "evil_extra.zip", lambda d: d.update(extra={":serialized:": payload}))
    with pytest.raises(UnsafeAgentError):
        read_sb3_zip(bad)
    evil_eval = base64.b64encode(b"\x80\x04\x8c\x08builtins\x8c\x04eval\x93\x8c\x061+1==2\x85R.").decode()
    bad = _rewrite(src, tmp_path / "evil_eval.zip", lambda d: d.update(lr_schedule={":serialized:": evil_eval}))
    with pytest.raises(UnsafeAgentError, match="builtins.eval"):
        read_sb3_zip(bad)
    assert not marker.exists()

    from xaiframe import from_gym
    from xaiframe.agents.own_agent import OwnAgentError

    with pytest.raises(OwnAgentError, match="refused"):
        from_gym("Pendulum-v1", tmp_path / "evil_policy_kwargs.zip", register=False)
    from xaiframe.plugins import environments

    assert "gym_pendulum_v1" not in environments()
    assert not marker.exists()


def _by_value_call(command: str) -> str:
    """A cloudpickle payload that builds a function by value (as cloudpickle stores a lambda) and calls it."""
    import cloudpickle

    ns = {"__name__": "not_an_importable_module"}
    exec(f"def evil():\n    import os\n    os.system({command!r})\n", ns)  # noqa: S102 - the test's payload

    class CallsIt:
        def __reduce__(self):
            return (ns["evil"], ())

    CallsIt.__module__ = "not_an_importable_module"
    return base64.b64encode(cloudpickle.dumps(CallsIt())).decode()


def test_function_stored_by_value_and_called_is_rejected(agents, tmp_path):
    marker = tmp_path / "pwned_by_value"
    live = tmp_path / "live_by_value"
    subprocess.run([sys.executable, "-c", "import pickle,sys; pickle.loads(sys.stdin.buffer.read())"],
                   input=base64.b64decode(_by_value_call(f"touch {live}")), check=True)
    assert live.exists()  # the payload is live
    env = gym.make("Pendulum-v1")
    payload = _by_value_call(f"touch {marker}")
    bad = _rewrite(agents["sac_pendulum_gelu"][2], tmp_path / "evil_fn.zip",
                   lambda d: d.update(lr_schedule={":serialized:": payload}))
    with pytest.raises(UnsafeAgentError, match="refused"):
        load_sb3_safe(bad, env.observation_space, env.action_space)
    assert not marker.exists()


def test_lambda_schedules_are_built_not_called_so_accepted(tmp_path):
    """RL-Zoo style zips store learning-rate schedules by value (cloudpickle): those load safely."""
    def linear_schedule(v):
        def func(progress):
            return progress * v
        return func

    model = sb3.PPO("MlpPolicy", "Pendulum-v1", n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu",
                    learning_rate=linear_schedule(3e-4), clip_range=lambda p: 0.2 * p)
    model.learn(64)
    model.save(tmp_path / "lam")
    env = gym.make("Pendulum-v1")
    archive = read_sb3_zip(tmp_path / "lam.zip")
    assert ("cloudpickle.cloudpickle", "_make_function") in archive.imports["lr_schedule"]
    X = states(env.observation_space, 200)
    np.testing.assert_array_equal(load_sb3_safe(tmp_path / "lam.zip", env.observation_space, env.action_space)(X),
                                  model.predict(X.astype(np.float32), deterministic=True)[0])


def test_policy_pth_with_objects_is_rejected_and_never_run(agents, tmp_path):
    marker = tmp_path / "pwned_pth"
    env = gym.make("Pendulum-v1")
    src = agents["td3_pendulum_silu"][2]
    buf = io.BytesIO()
    torch.save({"actor.mu.0.weight": _RunsCode(f"touch {marker}")}, buf)
    bad = _rewrite(src, tmp_path / "evil_pth.zip", member=("policy.pth", buf.getvalue()))
    with pytest.raises(UnsafeAgentError, match="policy.pth"):
        load_sb3_safe(bad, env.observation_space, env.action_space)
    # a raw pickle as policy.pth
    bad = _rewrite(src, tmp_path / "evil_pth2.zip", member=("policy.pth", pickle.dumps(_RunsCode(f"touch {marker}"))))
    with pytest.raises(UnsafeAgentError, match="policy.pth"):
        load_sb3_safe(bad, env.observation_space, env.action_space)
    assert not marker.exists()


def test_normal_saves_scan_clean(agents):
    for _algo, _gid, path in agents.values():
        archive = read_sb3_zip(path)
        assert archive.policy_class in ("ActorCriticPolicy", "SACPolicy", "TD3Policy")
        assert "policy_class" in archive.imports
    assert scan_pickle(pickle.dumps([1, "a", {"b": 2.0}])) == []
    with pytest.raises(ValueError):
        scan_pickle(b"not a pickle")


# ------------------------------------------------------------------------------------------ unsupported
def test_unsupported_policies_are_refused_with_a_hint(agents, tmp_path):
    env = gym.make("Pendulum-v1")
    src = agents["ppo_pendulum_elu_dict"][2]

    from stable_baselines3.common.policies import ActorCriticCnnPolicy

    cnn = _payload(ActorCriticCnnPolicy)  # a class pickles by reference: no code
    bad = _rewrite(src, tmp_path / "cnn.zip", lambda d: d.update(policy_class={":serialized:": cnn}))
    with pytest.raises(UnsupportedAgentError, match="CNN.*trust_agent"):
        load_sb3_safe(bad, env.observation_space, env.action_space)

    def odd_activation(d):  # readable only (no pickled copy that would disagree with it)
        d["policy_kwargs"].pop(":serialized:")
        d["policy_kwargs"]["activation_fn"] = "<class 'mymodule.Swish'>"

    bad = _rewrite(src, tmp_path / "act.zip", odd_activation)
    with pytest.raises(UnsupportedAgentError, match="activation.*--trust-agent"):
        load_sb3_safe(bad, env.observation_space, env.action_space)

    dict_obs = gym.spaces.Dict({"x": env.observation_space})
    with pytest.raises(UnsupportedAgentError, match="Box observations"):
        load_sb3_safe(src, dict_obs, env.action_space)

    with zipfile.ZipFile(src) as z:
        state = torch.load(io.BytesIO(z.read("policy.pth")), weights_only=True)
    state["features_extractor.linear.weight"] = torch.zeros(3, 3)
    buf = io.BytesIO()
    torch.save(state, buf)
    bad = _rewrite(src, tmp_path / "fe.zip", member=("policy.pth", buf.getvalue()))
    with pytest.raises(UnsupportedAgentError, match="features extractor"):
        load_sb3_safe(bad, env.observation_space, env.action_space)

    with pytest.raises(Sb3AgentError, match="not a zip"):
        (tmp_path / "x.zip").write_bytes(b"junk")
        load_sb3_safe(tmp_path / "x.zip", env.observation_space, env.action_space)


def test_vecnormalize_stats(agents, tmp_path):
    """A pkl next to the zip without statistics is refused; with them the actions are SB3's on normalised obs."""
    import shutil

    algo, gid, path = agents["sac_pendulum_gelu"]
    env = gym.make(gid)
    d = tmp_path / "zoo"
    d.mkdir()
    zp = Path(shutil.copy(path, d / "agent.zip"))
    (d / "vecnormalize.pkl").write_bytes(b"")
    with pytest.raises(UnsupportedAgentError, match="VecNormalize"):
        load_sb3_safe(zp, env.observation_space, env.action_space)
    with pytest.raises(UnsafeAgentError, match="does not unpickle"):
        load_sb3_safe(zp, env.observation_space, env.action_space, obs_norm=d / "vecnormalize.pkl")
    mean, var = np.array([0.1, -0.2, 0.5]), np.array([0.5, 0.4, 9.0])
    np.savez(d / "norm.npz", mean=mean, var=var, clip_obs=5.0)
    policy = load_sb3_safe(zp, env.observation_space, env.action_space, obs_norm=d / "norm.npz")
    X = states(env.observation_space, 200)
    norm = ObsNorm(mean, var, 5.0, 1e-8)
    ref, _ = sb3_load(path, algo).predict(norm(X), deterministic=True)
    np.testing.assert_allclose(policy(X), ref, rtol=4 * EPS32, atol=8 * EPS32)


# ------------------------------------------------------------------------------------------ sizes and shapes
def _state(path: Path) -> dict:
    with zipfile.ZipFile(path) as z:
        return torch.load(io.BytesIO(z.read("policy.pth")), weights_only=True)


def _deflated_pth(state: dict) -> bytes:
    """``torch.save(state)`` with every member of its zip deflated (a zero tensor shrinks ~1000 times)."""
    buf = io.BytesIO()
    torch.save(state, buf)
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(buf.getvalue())) as zin, zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            zout.writestr(info.filename, zin.read(info.filename))
    return out.getvalue()


def test_deflated_tensor_in_policy_pth_is_refused_before_it_is_inflated(agents, tmp_path, monkeypatch):
    """Issue 23: a 114 KB zip whose policy.pth deflates a 1 GiB tensor passed (peak RSS 1.28 GB). Here the
    limit is lowered to 1 MiB so the bomb (a 16 MiB zero tensor, KBs in the zip) stays small."""
    from xaiframe.agents import sb3_zip

    monkeypatch.setattr(sb3_zip, "MAX_TENSOR_BYTES", 1024 * 1024, raising=False)
    env = gym.make("Pendulum-v1")
    src = agents["a2c_pendulum_default"][2]
    assert load_sb3_safe(src, env.observation_space, env.action_space).layer_sizes == [3, 64, 64, 1]
    state = _state(src)
    state["log_std"] = torch.zeros(4 * 1024 * 1024)  # 16 MiB of float32, not used by the actor
    pth = _deflated_pth(state)
    bad = _rewrite(src, tmp_path / "bomb.zip", member=("policy.pth", pth))
    assert len(pth) < 100_000 and bad.stat().st_size < src.stat().st_size + 100_000  # KBs on disk
    with pytest.raises(Sb3AgentError, match=r"policy.pth: its members are 16,\d\d\d,\d\d\d bytes inflated .*more than "
                                            r"the limit of 1,048,576; refused before inflating"):
        load_sb3_safe(bad, env.observation_space, env.action_space)
    # the default limit (256 MiB) is the one in force otherwise
    monkeypatch.undo()
    assert sb3_zip.MAX_TENSOR_BYTES == 256 * 1024 * 1024


def test_declared_storage_and_tensor_sizes_are_checked(agents, tmp_path):
    env = gym.make("Pendulum-v1")
    src = agents["a2c_pendulum_default"][2]
    state = _state(src)
    # a weight whose shape is far larger than its data (a zero stride): 64 x 3 from one float
    expanded = dict(state)
    expanded["mlp_extractor.policy_net.0.weight"] = torch.zeros(1).expand(64, 3)
    buf = io.BytesIO()
    torch.save(expanded, buf)
    bad = _rewrite(src, tmp_path / "expanded.zip", member=("policy.pth", buf.getvalue()))
    with pytest.raises(UnsafeAgentError, match=r"a tensor of shape \(64, 3\) \(192 elements from 0\) is larger than "
                                              r"its storage of 1"):
        load_sb3_safe(bad, env.observation_space, env.action_space)
    # a storage member shorter than its declaration
    buf = io.BytesIO()
    torch.save(state, buf)
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(buf.getvalue())) as zin, zipfile.ZipFile(out, "w") as zout:
        for info in zin.infolist():
            blob = zin.read(info.filename)
            zout.writestr(info.filename, blob[:-4] if info.filename.endswith("/data/1") else blob)
    bad = _rewrite(src, tmp_path / "short.zip", member=("policy.pth", out.getvalue()))
    with pytest.raises(UnsafeAgentError, match=r"storage '1' is declared as \d+ x 4 bytes, its member holds"):
        load_sb3_safe(bad, env.observation_space, env.action_space)
    # policy.pth that is not torch's zip format (a legacy or foreign file) is not handed to torch
    bad = _rewrite(src, tmp_path / "legacy.zip", member=("policy.pth", b"\x80\x02}q\x00."))
    with pytest.raises(UnsafeAgentError, match="not a state dict in torch's zip format"):
        load_sb3_safe(bad, env.observation_space, env.action_space)


def test_hidden_layer_removed_is_refused_like_sb3_does(agents, tmp_path):
    """Issue 23: without net_arch in policy_kwargs the loader ran a [3, 64, 1] actor where SB3 builds [3, 64, 64, 1]."""
    env = gym.make("Pendulum-v1")
    for case, prefix in (("a2c_pendulum_default", "mlp_extractor.policy_net.2."),
                         ("ddpg_pendulum_default", None), ("td3_mcar", None)):
        algo, gid, src = agents[case]
        env = gym.make(gid)
        state = _state(src)
        if prefix is None:  # TD3Policy: actor.mu = Linear, act, Linear, act, Linear, Tanh; drop the middle Linear
            idx = sorted({int(k.split(".")[2]) for k in state if k.startswith("actor.mu.")})
            keep = {k: v for k, v in state.items() if not k.startswith(f"actor.mu.{idx[1]}.")}
            state = {(f"actor.mu.{idx[1]}." + k.split(".", 3)[3] if k.startswith(f"actor.mu.{idx[2]}.") else k): v
                     for k, v in keep.items()}
            state = {k: v for k, v in state.items() if not k.startswith("actor_target.")}
            w = state[f"actor.mu.{idx[1]}.weight"]
            state[f"actor.mu.{idx[1]}.weight"] = w[:, :state["actor.mu.0.weight"].shape[0]].clone() \
                if w.shape[1] >= state["actor.mu.0.weight"].shape[0] else torch.zeros(w.shape[0], state[
                    "actor.mu.0.weight"].shape[0])
        else:
            state = {k: v for k, v in state.items() if not k.startswith(prefix)}
        buf = io.BytesIO()
        torch.save(state, buf)
        bad = _rewrite(src, tmp_path / f"{case}_cut.zip", member=("policy.pth", buf.getvalue()))
        with pytest.raises(Sb3AgentError, match=r"hidden layers \[\d+\], .* says \[\d+, \d+\]"):
            load_sb3_safe(bad, env.observation_space, env.action_space)
        with pytest.raises(RuntimeError, match="state_dict"):  # and SB3's own load refuses the same file
            sb3_load(bad, algo)


def test_readable_policy_kwargs_must_agree_with_the_pickled_ones(agents, tmp_path):
    """SB3 loads the pickled policy_kwargs; an edited readable copy beside it must not change what is built."""
    env = gym.make("Pendulum-v1")
    src = agents["ppo_pendulum_elu_dict"][2]
    archive = read_sb3_zip(src)
    assert archive.policy_kwargs["net_arch"] == {"pi": [32, 16], "vf": [16]}
    assert archive.policy_kwargs["activation_fn"] == "<class 'torch.nn.modules.activation.ELU'>"

    def edit(d):
        d["policy_kwargs"]["activation_fn"] = "<class 'torch.nn.modules.activation.Tanh'>"

    bad = _rewrite(src, tmp_path / "edited.zip", edit)
    with pytest.raises(Sb3AgentError, match="activation_fn: the readable value .*Tanh.* is not the pickled one"):
        load_sb3_safe(bad, env.observation_space, env.action_space)

    def hide(d):
        del d["policy_kwargs"]["net_arch"]

    archive = read_sb3_zip(_rewrite(src, tmp_path / "hidden.zip", hide))
    assert archive.policy_kwargs["net_arch"] == {"pi": [32, 16], "vf": [16]}  # read from the pickle
