"""The Python API (services/api.py): the examples of docs/python_api.md run as they are, and the
functions agree with the CLI built on them and with the runner underneath."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from services import api
from services.control_plane.sweep_run import SweepRunError

DOC = Path(__file__).resolve().parents[1] / "docs" / "python_api.md"
MAP = "gen:random:16x16:0.1:seed=2"


def _no_wall(d: dict) -> dict:
    return {k: v for k, v in d.items() if k != "wall_s"}


def test_doc_examples_run():
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    assert len(blocks) >= 4
    ns: dict = {}
    for i, code in enumerate(blocks):  # one namespace: later examples use earlier results, as in a notebook
        exec(compile(code, f"{DOC.name}[python block {i}]", "exec"), ns)


def test_run_equals_cdc_run_json(capsys):
    from services.cli import main

    argv = ["run", "--mode", "batch", "--agents", "8", "--steps", "16", "--seed", "5", "--map", MAP,
            "--controller", "reserve-astar", "--rch", "0.5", "--json"]
    assert main(argv) == 0
    cli = json.loads(capsys.readouterr().out)
    got = api.run(agents=8, steps=16, seed=5, map=MAP, controller="reserve-astar", rch=0.5)
    assert _no_wall(got.raw) == _no_wall(cli)
    assert got.tnct == cli["tnct"] and got.packets == cli["packets"] and got.events == cli["events"]
    assert got.config == api.RunConfig.from_dict(cli["config"])
    assert got.recording is None


def test_recording_arrays_match_the_run(tmp_path):
    from services.runner.batch import BatchRun

    path = tmp_path / "r.mcap"
    cfg = api.RunConfig(agents=8, steps=20, seed=2, map=MAP, controller="reserve-astar", rch=0.5)
    res = api.run(cfg, record=str(path))
    assert res.recording == str(path)
    rec = api.load_recording(path)
    assert rec.positions.shape == (21, 8, 2) and rec.goals.shape == (21, 8, 2)
    assert rec.steps == 20 and rec.agents == 8 and rec.tnct == res.tnct
    assert int(rec.finished.sum()) == res.tnct
    # the same run, driven here: its final positions and goals are the recording's last row
    run = BatchRun(api.as_config(cfg))
    again = run.run()  # unrecorded: the same summary but for the config's record field
    assert _no_wall(again) == _no_wall({**res.raw, "config": {**res.raw["config"], "record": None}})
    np.testing.assert_array_equal(rec.positions[-1], run.grid.rc(np.asarray(run.env.pos)))
    np.testing.assert_array_equal(rec.goals[-1], run.grid.rc(np.asarray(run.env.goals)))
    # per-step events and packets add up to the summary's counts
    for name in ("wall", "vertex", "edge", "blocked"):
        assert int(rec.events[name].sum()) == res.events[name], name
    counts = rec.packet_counts()
    p = res.packets
    for link in ("ul", "dl"):
        q = p[link]
        assert int(counts[f"{link}_delivered"].sum()) == q["delivered"], link
        assert int(counts[f"{link}_lost_fbl"].sum()) == q["lost_fbl"], link
        assert int(counts[f"{link}_lost_deadline"].sum()) == q["lost_deadline"], link
    assert p["ul"]["attempted"] > 0
    assert rec.map["height"] == 16 and rec.map["width"] == 16


def test_sweep_rows_equal_single_runs(tmp_path):
    rows = api.sweep({"seed": [0, 1]}, base={"agents": 6, "steps": 10, "map": MAP}, workers=2,
                     data_dir=tmp_path, name="api-test")
    assert isinstance(rows, api.Rows) and len(rows) == 2
    assert [r["seed"] for r in rows] == [0, 1] and all(r["status"] == "completed" for r in rows)
    for r in rows:
        single = api.run(agents=6, steps=10, map=MAP, seed=r["seed"])
        assert r["tnct"] == single.tnct and r["throughput"] == single.throughput
        assert r["summary"]["events"] == single.events
    assert rows.column("seed") == [0, 1]


@pytest.mark.parametrize("call, exc, field", [
    (lambda: api.run(agents=0), api.ConfigError, "agents:"),
    (lambda: api.run(colour="red"), api.ConfigError, "colour:"),
    (lambda: api.run({"controller": "nope"}), api.ConfigError, "controller:"),
    (lambda: api.run(["agents"]), api.ConfigError, "config:"),
    (lambda: api.sweep({}), SweepRunError, "grid:"),
    (lambda: api.sweep({"seed": [0]}, workers=0), SweepRunError, "--workers:"),
    (lambda: api.load_recording("/nonexistent/x.mcap"), api.RecordingError, "/nonexistent/x.mcap"),
])
def test_bad_input_is_one_line_naming_the_field(call, exc, field):
    with pytest.raises(exc) as e:
        call()
    assert isinstance(e.value, ValueError)
    msg = str(e.value)
    assert msg.startswith(field) and "\n" not in msg


def test_rows_to_pandas_only_with_pandas():
    rows = api.Rows([{"seed": 0, "tnct": 3}, {"seed": 1, "tnct": 5}])
    assert rows.column("tnct") == [3, 5]
    try:
        import pandas  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="^to_pandas: pandas is not installed"):
            rows.to_pandas()
    else:
        df = rows.to_pandas()
        assert list(df.columns) == ["seed", "tnct"] and df["tnct"].tolist() == [3, 5]


def test_service_mode_lockstep_equals_batch(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the service run's directory, runs/<id>/
    cfg = {"agents": 6, "steps": 10, "seed": 1, "map": MAP, "edge_processes": 2}
    svc = api.run(cfg, mode="service", lockstep=True)
    batch = api.run(cfg, record=str(tmp_path / "batch.mcap"))
    assert svc.mode == "service" and svc.tnct == batch.tnct and svc.events == batch.events
    assert svc.recording and Path(svc.recording).is_file()
    s, b = api.load_recording(svc.recording), api.load_recording(batch.recording)
    np.testing.assert_array_equal(s.positions, b.positions)
    np.testing.assert_array_equal(s.completed, b.completed)
