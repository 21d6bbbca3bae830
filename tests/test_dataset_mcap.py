"""explain-dataset ... --mcap and ``xaiframe export DATASET --mcap`` (issue 24 part 2): a robot log's explanations
as MCAP, read back with mcap's own reader.

Every state is present once on each topic, with the shard's numbers to the last bit, stamped with the state's
own time (the bag's record time of its time-base message, so Foxglove lines the file up with the bag); states
without a time are laid at row x control period; every schema is valid JSON Schema its messages satisfy; the
shards are streamed (chunks out of time order are refused, not reordered silently).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import jsonschema
import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("mcap")
from mcap.reader import make_reader  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))

import robot_bags as rb  # noqa: E402

from xaiframe.cli.main import main  # noqa: E402
from xaiframe.core.explainer import FitData  # noqa: E402
from xaiframe.core.rollout import rollout_states  # noqa: E402
from xaiframe.dataset import TIME_COLUMN, explain_dataset, iter_results, read_manifest, read_results  # noqa: E402
from xaiframe.export import ExportError  # noqa: E402
from xaiframe.export.dataset_mcap import export_dataset  # noqa: E402
from xaiframe.export.mcap import StreamSource, write_mcap  # noqa: E402
from xaiframe.export.topics import Field, Topic  # noqa: E402
from xaiframe.plugins import get_environment  # noqa: E402


def _read(path: Path) -> tuple[dict, dict]:
    """``({topic: [(log_ns, publish_ns, message)]}, {topic: schema})`` of an MCAP file."""
    msgs: dict[str, list] = {}
    schemas: dict[str, dict] = {}
    with open(path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(log_time_order=True):
            msgs.setdefault(channel.topic, []).append((message.log_time, message.publish_time,
                                                       json.loads(message.data)))
            schemas[channel.topic] = json.loads(schema.data)
    return msgs, schemas


@pytest.fixture(scope="module")
def pendulum_log(tmp_path_factory):
    """A pendulum episode as an MCAP log (with the logged torque), and an lmt explained on its states."""
    tmp = tmp_path_factory.mktemp("log")
    spec = get_environment("pendulum")
    env, agent = spec.make_env(), spec.load_agent()
    from xaiframe.cli.common import make_explainer

    lmt = make_explainer(spec, "lmt", {}, seed=0, domain=env)
    lmt.fit(agent, FitData(domain=env, trajectory_states=rollout_states(env, agent, 2, seed=100_000),
                           env_name=spec.name))
    X = rollout_states(env, agent, 1, seed=3, max_steps=45)
    A = np.asarray(agent(X), dtype=np.float64)
    bag = rb.write_bag(tmp / "log-mcap", "mcap", rb.pendulum_messages(X, A))
    m = tmp / "map.yaml"
    m.write_text(rb.PENDULUM_MAP)
    return env, agent, lmt, X, bag, m


def _check_schemas(msgs: dict, schemas: dict) -> None:
    for topic, rows in msgs.items():
        jsonschema.Draft202012Validator.check_schema(schemas[topic])
        validator = jsonschema.Draft202012Validator(schemas[topic])
        for _, _, msg in rows:
            validator.validate(msg)


def test_the_cli_writes_every_state_once_stamped_with_its_bag_time(pendulum_log, tmp_path, capsys):
    env, agent, lmt, X, bag, m = pendulum_log
    out, mc = tmp_path / "o", tmp_path / "expl.mcap"
    assert main(["explain-dataset", str(bag), "--map", str(m), "--method", "lmt", "--out", str(out), "--chunk", "8",
                 "--mcap", str(mc), "--no-progress"]) == 0
    assert f"wrote {mc}" in capsys.readouterr().err
    df = read_results(out)
    msgs, schemas = _read(mc)
    _check_schemas(msgs, schemas)
    n = len(X)
    assert {t: len(v) for t, v in msgs.items()} == {"/xaiframe/dataset": 1, "/xaiframe/state": n,
                                                    "/xaiframe/action": n, "/xaiframe/lmt/attributions": n}
    times = df[TIME_COLUMN].to_numpy(dtype=np.int64)
    for topic in ("/xaiframe/state", "/xaiframe/action", "/xaiframe/lmt/attributions"):
        rows = msgs[topic]
        assert [r[0] for r in rows] == times.tolist()  # log time = the state's own (bag) time
        assert [r[2]["row"] for r in rows] == list(range(n))
        assert [r[2][TIME_COLUMN] for r in rows] == times.tolist()
    for j, f in enumerate(env.feature_names):
        assert [r[2]["state"][f] for r in msgs["/xaiframe/state"]] == df[f"state.{f}"].tolist()
    for o in env.action_names:
        assert [r[2]["action"][o] for r in msgs["/xaiframe/action"]] == df[f"pred.{o}"].tolist()
        assert [r[2]["logged"][o] for r in msgs["/xaiframe/action"]] == df[f"logged.{o}"].tolist()
        for f in env.feature_names:
            got = [r[2]["attributions"][o][f] for r in msgs["/xaiframe/lmt/attributions"]]
            assert got == df[f"attr.{o}.{f}"].tolist()  # bit for bit (JSON keeps a float's shortest repr)
    assert msgs["/xaiframe/dataset"][0][2]["n_rows"] == n
    assert msgs["/xaiframe/dataset"][0][0] == int(times.min())

    # the folder exported again by 'xaiframe export' gives the same messages; an existing file needs --overwrite
    capsys.readouterr()
    assert main(["export", str(out), "--mcap", str(mc)]) == 2
    assert "exists; choose another file, or replace it with --overwrite" in capsys.readouterr().err
    mc2 = tmp_path / "again.mcap"
    assert main(["export", str(out), "--mcap", str(mc2)]) == 0
    assert _read(mc2)[0] == msgs


def test_states_without_a_time_are_laid_at_row_times_the_control_period(pendulum_log, tmp_path):
    env, agent, lmt, X, bag, m = pendulum_log
    out = tmp_path / "o"
    explain_dataset(X[:20], lmt, out, chunk=6, progress=False)
    manifest = read_manifest(out)
    with pytest.raises(ExportError, match="carry no time"):
        export_dataset(manifest, iter_results(out), tmp_path / "x.mcap")
    s = export_dataset(manifest, iter_results(out), tmp_path / "x.mcap", control_period_s=0.05)
    assert s["time_base"] == "rows" and s["topics"]["/xaiframe/state"] == 20
    msgs, schemas = _read(tmp_path / "x.mcap")
    _check_schemas(msgs, schemas)
    assert [r[0] for r in msgs["/xaiframe/state"]] == [i * 50_000_000 for i in range(20)]
    assert "action" in msgs["/xaiframe/action"][0][2] and "logged" not in msgs["/xaiframe/action"][0][2]


def test_a_stream_out_of_time_order_is_refused_and_leaves_no_file(tmp_path):
    topic = Topic("/t", "T", (Field("v", "number", ("v",)),))

    def chunks(order):
        for t in order:
            yield {"v": np.array([float(t)])}, np.array([t]), np.array([t])

    s = write_mcap(tmp_path / "ok.mcap", [StreamSource(chunks([1, 2, 2, 5]), [topic])])
    assert s["messages"] == 4 and s["start_ns"] == 1 and s["end_ns"] == 5
    assert [r[0] for r in _read(tmp_path / "ok.mcap")[0]["/t"]] == [1, 2, 2, 5]
    with pytest.raises(ExportError, match="before the previous chunk"):
        write_mcap(tmp_path / "bad.mcap", [StreamSource(chunks([1, 3, 2]), [topic])])
    assert not list(tmp_path.glob("*bad*"))
