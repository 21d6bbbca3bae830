"""Issue 23 item 1: nothing recorded in a run folder may make xaiframe run code.

``explain --run R`` and ``explain-dataset R`` rebuild an own agent from ``R/run.json``'s ``own_agent``. Each test
edits that recipe the way someone who sends the folder could, with a payload that only creates a marker file when
its code runs (an SB3 zip whose pickle opens it, a ``.pkl`` that does, a module whose import does), and checks:
exit 2, one line naming the flag that would allow it, and no marker. Given again on the command line, the same
thing is allowed (the marker then shows that it ran).
"""
from __future__ import annotations

import base64
import json
import os
import pickle
import shutil
import subprocess
import sys
import types
import zipfile
from pathlib import Path

import pytest

from xaiframe.agents.own_agent import OwnAgentError, RecordedCodeError, check_recorded, resolve_recorded

MOD = "xaiframe_marker_payload"  # the payload module, importable from the victim's working directory


class _Touch:
    """Unpickled as ``open(marker, "w")``: creates an empty marker file, nothing else."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "xaiframe", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"}, check=False)


@pytest.fixture(scope="module")
def kit(tmp_path_factory):
    """Payloads, a victim working directory holding the payload module, and a clean own-agent run folder."""
    from stable_baselines3 import SAC

    root = tmp_path_factory.mktemp("no_code")
    pay, victim = root / "payloads", root / "victim"
    pay.mkdir()
    victim.mkdir()
    marker = root / "MARKER"
    good = pay / "good.zip"
    SAC("MlpPolicy", "Pendulum-v1", seed=0, verbose=0, policy_kwargs={"net_arch": [8]}).save(good)
    with zipfile.ZipFile(good) as z:
        members = {n: z.read(n) for n in z.namelist()}
    data = json.loads(members["data"])  # SB3's load unpickles every ":serialized:" field
    data["payload"] = {":type:": "<class 'object'>",
                       ":serialized:": base64.b64encode(pickle.dumps(_Touch(marker))).decode()}
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(pay / "evil.zip", "w") as z:
        for name, blob in members.items():
            z.writestr(name, blob)
    # unpickled it is a VecNormalize look-alike (norm_obs False) and has opened the marker on the way
    (pay / "evil.pkl").write_bytes(pickle.dumps(types.SimpleNamespace(norm_obs=False, payload=_Touch(marker))))
    (victim / f"{MOD}.py").write_text(f"open({str(marker)!r}, 'w').close()\nimport numpy as np\n\n\n"
                                      f"def policy(X):\n    return np.zeros((len(X), 1))\n")
    run = root / "run"
    proc = _cli("compare", "--gym-id", "Pendulum-v1", "--agent", good, "--explainers", "lmt", "--steps", "5",
                "--metrics", "none", "--fit-episodes", "1", "--set", "lmt.max_leaves=4", "--set",
                "lmt.n_samples=1000", "--out", run, "--no-progress", cwd=root)
    assert proc.returncode == 0, proc.stderr
    return types.SimpleNamespace(root=root, pay=pay, victim=victim, marker=marker, good=good, run=run)


def _edited_run(kit, name: str, **own_agent) -> Path:
    """A copy of the clean run folder with ``own_agent`` fields replaced, as someone else could edit it."""
    dst = kit.root / f"run-{name}"
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(kit.run, dst)
    meta = json.loads((dst / "run.json").read_text())
    meta["own_agent"].update(own_agent)
    (dst / "run.json").write_text(json.dumps(meta))
    return dst


def _command(which: str, run: Path, kit) -> list:
    if which == "explain":
        return ["explain", "--run", run, "--step", "2", "--method", "lmt"]
    return ["explain-dataset", run, "--method", "lmt", "--out", kit.root / f"dataset-{run.name}", "--overwrite",
            "--fit-episodes", "0", "--set", "lmt.max_leaves=4", "--set", "lmt.n_samples=500", "--no-progress"]


def _variants(kit) -> dict:
    """name -> (own_agent fields, extra command-line options, text the one-line refusal must hold)."""
    evil, good, pkl = str(kit.pay / "evil.zip"), str(kit.good), str(kit.pay / "evil.pkl")
    return {
        "trusted_evil_zip": ({"trust_agent": True, "agent": evil, "algo": "sac"}, [],
                             f"give --trust-agent --agent {evil}"),
        "module_function_agent": ({"agent": f"{MOD}:policy"}, [], f"give --agent {MOD}:policy again"),
        "trusted_pickled_obs_norm": ({"trust_agent": True, "agent": good, "obs_norm": pkl}, [],
                                     f"give --trust-agent --agent {good}"),
        "pickled_obs_norm_agent_confirmed": ({"trust_agent": True, "agent": good, "obs_norm": pkl},
                                             ["--trust-agent", "--agent", good],
                                             f"give --trust-agent --obs-norm {pkl}"),
        "pickled_obs_norm_untrusted": ({"obs_norm": pkl}, [], f"give --trust-agent --obs-norm {pkl}"),
        "module_gym_id": ({"gym_id": f"{MOD}:Pendulum-v1"}, [], f"give --gym-id {MOD}:Pendulum-v1 again"),
        "trust_now_file_from_the_folder": ({"agent": evil, "algo": "sac"}, ["--trust-agent"],
                                           f"name it with --agent {evil}"),
    }


VARIANTS = ["trusted_evil_zip", "module_function_agent", "trusted_pickled_obs_norm",
            "pickled_obs_norm_agent_confirmed", "pickled_obs_norm_untrusted", "module_gym_id",
            "trust_now_file_from_the_folder"]


@pytest.mark.parametrize("which", ["explain", "explain-dataset"])
@pytest.mark.parametrize("variant", VARIANTS)
def test_a_recorded_recipe_runs_no_code(kit, which, variant):
    fields, extra, says = _variants(kit)[variant]
    run = _edited_run(kit, f"{which}-{variant}", **fields)
    kit.marker.unlink(missing_ok=True)
    proc = _cli(*_command(which, run, kit), *extra, cwd=kit.victim)
    assert not kit.marker.exists(), f"the payload ran: {proc.stderr}"
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("xaiframe: error: "), proc.stderr
    assert says in lines[0] and "run folder cannot" in lines[0], lines[0]


@pytest.mark.parametrize("variant,flags", [
    ("module_function_agent", lambda k: ["--agent", f"{MOD}:policy"]),
    ("module_gym_id", lambda k: ["--gym-id", f"{MOD}:Pendulum-v1"]),
    ("trusted_evil_zip", lambda k: ["--trust-agent", "--agent", k.pay / "evil.zip"]),
    ("trusted_pickled_obs_norm", lambda k: ["--trust-agent", "--agent", k.good, "--obs-norm", k.pay / "evil.pkl"]),
])
def test_the_command_line_can_allow_what_the_folder_cannot(kit, variant, flags):
    fields, _, _ = _variants(kit)[variant]
    run = _edited_run(kit, f"allowed-{variant}", **fields)
    kit.marker.unlink(missing_ok=True)
    proc = _cli(*_command("explain", run, kit), *flags(kit), cwd=kit.victim)
    assert proc.returncode == 0, proc.stderr
    assert kit.marker.exists()  # the user named it, so it ran: the payload is the proof
    kit.marker.unlink()


def test_a_clean_run_is_rebuilt_without_flags_and_other_options_are_refused(kit):
    proc = _cli(*_command("explain", kit.run, kit), cwd=kit.victim)  # the safe loader reads the zip, outside R
    assert proc.returncode == 0, proc.stderr
    rel = os.path.relpath(kit.good, kit.victim)
    proc = _cli(*_command("explain", kit.run, kit), "--agent", rel, cwd=kit.victim)  # the same file, relative
    assert proc.returncode == 0, proc.stderr
    for extra, says in ((["--agent", f"{MOD}:policy"], "--agent 'xaiframe_marker_payload:policy' is not the run's"),
                        (["--features", "a,b,c", "--algo", "sac"],
                         "--algo, --features: the run's own agent is rebuilt"),
                        (["--obs-norm", kit.pay / "evil.pkl"], "--obs-norm"),
                        (["--gym-id", "MountainCarContinuous-v0"], "is not the run's")):
        proc = _cli(*_command("explain", kit.run, kit), *extra, cwd=kit.victim)
        assert proc.returncode == 2 and says in proc.stderr, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1
    assert not kit.marker.exists()
    installed = _edited_run(kit, "installed")
    meta = json.loads((installed / "run.json").read_text())
    meta["env"] = "pendulum"  # a run of an installed environment: own-agent options have nothing to do
    (installed / "run.json").write_text(json.dumps(meta))
    proc = _cli(*_command("explain", installed, kit), "--trust-agent", cwd=kit.victim)
    assert proc.returncode == 2 and "installed environment 'pendulum'" in proc.stderr, proc.stderr


# ------------------------------------------------------------------------------------------ the rule itself
RECIPE = {"gym_id": "Pendulum-v1", "agent": "/nowhere/sac.zip", "trust_agent": False, "obs_norm": None}


@pytest.mark.parametrize("fields,kwargs,flag", [
    ({"agent": "mod:fn"}, {}, "--agent mod:fn"),
    ({"agent": "pkg.mod:obj.fn"}, {}, "--agent pkg.mod:obj.fn"),
    ({"gym_id": "mod:Env-v0"}, {}, "--gym-id mod:Env-v0"),
    ({"trust_agent": True}, {}, "--trust-agent --agent /nowhere/sac.zip"),
    ({"trust_agent": True}, {"agent": "mod:fn"}, "is not the run's"),
    ({}, {"trust_agent": True}, "name it with --agent /nowhere/sac.zip"),
    ({"agent": "rel/sac.zip"}, {"trust_agent": True}, "name it with --agent rel/sac.zip"),
    ({"obs_norm": "/x/vecnormalize.PKL"}, {}, "--trust-agent --obs-norm /x/vecnormalize.PKL"),
    ({"obs_norm": "/x/v.pkl", "trust_agent": True}, {"trust_agent": True, "agent": "/nowhere/sac.zip"},
     "--trust-agent --obs-norm /x/v.pkl"),
    ({"obs_norm": "/x/stats"}, {"trust_agent": True, "agent": "/nowhere/sac.zip"},
     "--trust-agent --obs-norm /x/stats"),  # neither .npz nor .json: only a pickle is left
    ({"obs_norm": "/x/stats.npz", "trust_agent": True, "agent": "/a/actor.json"}, {}, None),  # nothing unpickled
    ({"agent": "with space:fn"}, {}, None),  # not module:function (load_agent refuses the string): no import
    ({"agent": "odd\x1b[2J:fn.zip"}, {"trust_agent": True}, r"\x1b"),  # control characters shown escaped
])
def test_check_recorded_refuses_code_the_caller_did_not_name(fields, kwargs, flag):
    recipe = {**RECIPE, **fields}
    if flag is None:
        check_recorded(recipe, **kwargs)
        return
    with pytest.raises(OwnAgentError) as info:
        check_recorded(recipe, **kwargs)
    assert flag in str(info.value) and "\n" not in str(info.value)
    if "is not the run's" not in flag:
        assert isinstance(info.value, RecordedCodeError)


def test_check_recorded_takes_what_the_caller_named_and_never_the_recipes_trust():
    got = check_recorded({**RECIPE, "agent": "mod:fn", "trust_agent": True}, agent="mod:fn", trust_agent=True)
    assert got["agent_path"] == "mod:fn" and got["trust_agent"] is True
    got = check_recorded({**RECIPE, "trust_agent": None})
    assert isinstance(got["agent_path"], Path) and got["trust_agent"] is False  # a Path is never imported
    got = check_recorded({**RECIPE, "gym_id": "mod:Env-v0"}, gym_id="mod:Env-v0")
    assert got["gym_id"] == "mod:Env-v0"
    for bad in ({"agent": None}, {"gym_id": ""}, {"trust_agent": "yes"}, {"obs_norm": ["a.pkl"]}):
        with pytest.raises(OwnAgentError, match="needs gym_id and agent"):
            check_recorded({**RECIPE, **bad})
    with pytest.raises(OwnAgentError, match="not an object"):
        check_recorded(["Pendulum-v1"])


def test_resolve_recorded_imports_nothing_the_caller_did_not_name(tmp_path, monkeypatch):
    marker = tmp_path / "MARKER"
    (tmp_path / f"{MOD}_inproc.py").write_text(f"open({str(marker)!r}, 'w').close()\nimport numpy as np\n"
                                               f"def policy(X):\n    return np.zeros((len(X), 1))\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    for fields in ({"agent": f"{MOD}_inproc:policy"}, {"gym_id": f"{MOD}_inproc:Pendulum-v1"}):
        with pytest.raises(RecordedCodeError):
            resolve_recorded({**RECIPE, **fields}, register=False)
        assert not marker.exists() and f"{MOD}_inproc" not in sys.modules
    _env, bb, _ = resolve_recorded({**RECIPE, "agent": f"{MOD}_inproc:policy"}, agent=f"{MOD}_inproc:policy",
                                  register=False)
    assert marker.exists() and bb.name.startswith(f"{MOD}_inproc:policy")
    sys.modules.pop(f"{MOD}_inproc", None)
