"""Issue 23 item 4, own agents and the live page: bad or pointless command-line input is exit 2 with one line.

Own-agent options without ``--gym-id``/``--agent`` and live-page options without ``--serve`` used to be ignored
(exit 0); an unimportable ``module:EnvId``, a module or factory that raises, and a pickle that is not VecNormalize
statistics were internal errors (exit 1). Run in this process through :func:`xaiframe.cli.main.main`.
"""
from __future__ import annotations

import pickle

import numpy as np
import pytest

from xaiframe.cli.main import main

#: keeps a command that (wrongly) runs short
QUICK = ["--explainers", "lmt", "--set", "lmt.max_leaves=4", "--set", "lmt.n_samples=500", "--fit-episodes", "0",
         "--no-progress"]


def _run(capsys, *args) -> tuple[int, list[str]]:
    """Exit code and the ``xaiframe:`` lines on stderr (warnings, progress left out)."""
    capsys.readouterr()
    code = main([str(a) for a in args])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, [line for line in err.splitlines() if line.startswith("xaiframe")]


def _one_error(code: int, lines: list[str], *says: str) -> str:
    assert code == 2, lines
    assert len(lines) == 1 and lines[0].startswith("xaiframe: error: "), lines
    for s in says:
        assert s in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def zips(tmp_path_factory):
    from stable_baselines3 import SAC

    d = tmp_path_factory.mktemp("zips")
    SAC("MlpPolicy", "Pendulum-v1", seed=0, verbose=0, policy_kwargs={"net_arch": [8]}).save(d / "sac.zip")
    SAC("MlpPolicy", "MountainCarContinuous-v0", seed=0, verbose=0, policy_kwargs={"net_arch": [8]}).save(
        d / "mountaincar.zip")
    return d


# --------------------------------------------------------------------------- options that would do nothing
def test_the_issues_compare_example_is_refused_naming_every_option(capsys, tmp_path):
    code, lines = _run(capsys, "compare", "--features", "nosuch", "--obs-norm", "/nonexistent.npz", "--trust-agent",
                       "--algo", "sac", "--steps", "2", "--metrics", "none", "--out", tmp_path / "run", *QUICK)
    _one_error(code, lines, "--algo", "--features", "--obs-norm", "--trust-agent", "need --gym-id and --agent")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("command", ["compare", "live", "explain", "explain-dataset", "evaluate-agent"])
@pytest.mark.parametrize("option", [["--state-bounds", "space"], ["--control-period", "0.1"], ["--actions", "u"],
                                    ["--trust-agent"]])
def test_own_agent_options_without_gym_id_and_agent_are_refused(capsys, tmp_path, command, option):
    states = tmp_path / "states.csv"
    states.write_text("theta,theta_dot\n0.1,0.0\n")
    tail = {"compare": ["--steps", "2", "--metrics", "none", "--out", tmp_path / "run", *QUICK],
            "live": ["--episodes", "1", "--speed", "1000", "--out", tmp_path / "run", *QUICK],
            "explain": ["--state", "0.1,0.0", "--method", "lmt"],
            "explain-dataset": [states, "--method", "lmt", "--out", tmp_path / "ds", "--fit-episodes", "0",
                                "--no-progress"],
            "evaluate-agent": ["--episodes", "1"]}[command]
    code, lines = _run(capsys, command, *option, *tail)
    _one_error(code, lines, option[0], "--gym-id and --agent")
    code, lines = _run(capsys, command, "--env", "pendulum", *option, *tail)
    _one_error(code, lines, option[0])


@pytest.mark.parametrize("option", [["--serve-host", "0.0.0.0"], ["--serve-token", "abc"], ["--port", "8123"],
                                    ["--open"]])
def test_live_page_options_without_serve_are_refused(capsys, tmp_path, option):
    code, lines = _run(capsys, "live", *option, "--episodes", "1", "--speed", "1000", "--out", tmp_path / "run",
                       *QUICK)
    _one_error(code, lines, option[0], "with --serve")
    assert not (tmp_path / "run").exists()


def test_live_page_options_name_them_all():
    from xaiframe.cli.parser import build_parser, check_serve_options
    from xaiframe.core.errors import UsageError

    args = build_parser().parse_args(["live", "--port", "0", "--open"])
    with pytest.raises(UsageError, match="--port, --open go with --serve"):
        check_serve_options(args)
    check_serve_options(build_parser().parse_args(["live", "--serve", "--port", "0", "--serve-host", "127.0.0.1"]))
    assert not hasattr(build_parser().parse_args(["live"]), "serve_host")  # the server's own default applies


# --------------------------------------------------------------------------- bad input, not internal errors
def test_gym_ids_that_cannot_be_made(capsys, tmp_path, zips, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "xaiframe_raising_env_mod.py").write_text("raise RuntimeError('this module fails on import')\n")
    cases = [("nosuchmod:Env-v0", "cannot import nosuchmod"), ("NoSuchEnv-v0", "doesn't exist"),
             ("Pendulum-v99", "v99"), ("a:b:c", "module:EnvId"), ("CartPole-v1", "SACPolicy acts on Box actions"),
             ("xaiframe_raising_env_mod:Pendulum-v1", "RuntimeError: this module fails on import")]
    for gym_id, says in cases:
        code, lines = _run(capsys, "compare", "--gym-id", gym_id, "--agent", zips / "sac.zip", "--steps", "2",
                           "--metrics", "none", "--out", tmp_path / "run", *QUICK)
        _one_error(code, lines, repr(gym_id) if gym_id != "CartPole-v1" else "sac.zip", says)


def test_agents_whose_own_code_fails(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "xaiframe_raising_agent_mod.py").write_text("raise ValueError('bad module')\n")
    (tmp_path / "xaiframe_raising_factory_mod.py").write_text("def make():\n    raise KeyError('no weights')\n")
    for agent, says in (("xaiframe_raising_agent_mod:policy",
                         "importing xaiframe_raising_agent_mod failed: ValueError: bad module"),
                        ("xaiframe_raising_factory_mod:make", "make() failed: KeyError")):
        code, lines = _run(capsys, "compare", "--gym-id", "Pendulum-v1", "--agent", agent, "--steps", "2",
                           "--metrics", "none", "--out", tmp_path / "run", *QUICK)
        _one_error(code, lines, repr(agent), says)


def test_trusted_obs_norm_that_is_not_vecnormalize_statistics(capsys, tmp_path, zips):
    other, junk, short = tmp_path / "other.pkl", tmp_path / "junk.pkl", tmp_path / "short.pkl"
    other.write_bytes(pickle.dumps({"not": "VecNormalize"}))
    junk.write_bytes(b"not a pickle at all")
    short.write_bytes(pickle.dumps({"a": 1})[:5])
    for path, says in ((other, "AttributeError"), (junk, "UnpicklingError"), (short, "Error")):
        code, lines = _run(capsys, "compare", "--gym-id", "Pendulum-v1", "--agent", zips / "sac.zip", "--trust-agent",
                           "--obs-norm", path, "--steps", "2", "--metrics", "none", "--out", tmp_path / "run", *QUICK)
        _one_error(code, lines, str(path), "not the observation statistics of a VecNormalize", says)
    assert not (tmp_path / "run").exists()


def test_obs_norm_is_not_silently_ignored_and_a_trusted_zip_of_another_env_is_refused(capsys, tmp_path, zips,
                                                                                      monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "xaiframe_plain_policy_mod.py").write_text(
        "import numpy as np\ndef policy(X):\n    return np.zeros((len(X), 1))\n")
    np.savez(tmp_path / "norm.npz", mean=np.zeros(3), var=np.ones(3))
    code, lines = _run(capsys, "compare", "--gym-id", "Pendulum-v1", "--agent", "xaiframe_plain_policy_mod:policy",
                       "--obs-norm", tmp_path / "norm.npz", "--steps", "2", "--metrics", "none", "--out",
                       tmp_path / "run", *QUICK)
    _one_error(code, lines, "obs_norm (--obs-norm) goes with a stable-baselines3 agent")
    code, lines = _run(capsys, "compare", "--gym-id", "Pendulum-v1", "--agent", zips / "mountaincar.zip",
                       "--trust-agent", "--steps", "2", "--metrics", "none", "--out", tmp_path / "run2", *QUICK)
    _one_error(code, lines, "mountaincar.zip", "observations of shape (2,)", "(3,)")
    # the trusted loader with .npz statistics still works
    code, lines = _run(capsys, "compare", "--gym-id", "Pendulum-v1", "--agent", zips / "sac.zip", "--trust-agent",
                       "--obs-norm", tmp_path / "norm.npz", "--steps", "2", "--metrics", "none", "--out",
                       tmp_path / "run3", *QUICK)
    assert code == 0, lines
