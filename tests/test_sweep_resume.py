"""Resuming a sweep: ``POST /sweeps/ID/resume`` on a real control plane (pool backend) and the
``cdc sweep run`` errors (a resume with a grid, an unknown sweep, a bad worker count)."""
from __future__ import annotations

import time

import pytest

from services.control_plane.serverproc import ServerProcess

from tests.conftest import assert_usage_error, start_cdc

TERMINAL = {"completed", "failed", "stopped", "interrupted"}


def _wait(srv, path, pred, timeout=90.0):
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        code, last = srv.request("GET", path)
        if code == 200 and pred(last):
            return last
        time.sleep(0.1)
    raise AssertionError(f"{path}: not reached in {timeout} s; last {last}")


@pytest.mark.slow
def test_resume_requeues_only_cells_that_did_not_complete(tmp_path):
    base = {"map": "gen:random:16x16:0.1:seed=2", "agents": 8, "seed": 1}
    with ServerProcess(tmp_path / "runs", max_parallel=1) as srv:
        code, s = srv.request("POST", "/sweeps", {"grid": {"steps": [20, 100000]}, "base": base})
        assert code == 201, s
        sid = s["id"]
        short, long_ = s["cells"][0]["experiments"][0], s["cells"][1]["experiments"][0]
        _wait(srv, f"/experiments/{long_}", lambda e: e["status"] == "running" and e["progress"]["t"] > 0)
        assert srv.request("POST", f"/experiments/{long_}/stop")[0] == 202
        _wait(srv, f"/sweeps/{sid}", lambda x: x["status"] not in ("queued", "running"))
        done_short = srv.request("GET", f"/experiments/{short}")[1]
        assert done_short["status"] == "completed"

        code, r = srv.request("POST", f"/sweeps/{sid}/resume")
        assert code == 202 and r["requeued"] == 1 and r["experiments"] == [long_], r
        e = _wait(srv, f"/experiments/{long_}", lambda e: e["status"] == "running" and e["progress"]["t"] > 0)
        assert e["progress"]["t"] < 100000
        # the completed cell was not touched
        again = srv.request("GET", f"/experiments/{short}")[1]
        assert again["status"] == "completed" and again["finished_at"] == done_short["finished_at"]
        assert srv.request("POST", f"/sweeps/{sid}/resume")[0] == 409  # nothing to resume while it runs
        assert srv.request("POST", f"/experiments/{long_}/stop")[0] == 202
        _wait(srv, f"/experiments/{long_}", lambda e: e["status"] in TERMINAL)
        assert srv.request("POST", "/sweeps/s000000000000/resume")[0] == 404


def test_sweep_run_bad_input_is_one_line(tmp_path):
    cases = {  # started together (they overlap on the cores), each on its own data dir (a run may lock it)
        "both": (["--resume", "s123", "--grid", "rch=0,1"], "--resume"),
        "no-such-sweep": (["--resume", "s123"], "--resume"),
        "workers": (["--grid", "rch=0,1", "--workers", "0"], "--workers"),
        "bad-axis": (["--grid", "bogus=1,2"], "grid.bogus"),
        "no-grid": ([], "--grid"),
    }
    procs = {k: start_cdc("sweep", "run", *argv, "--data-dir", tmp_path / k) for k, (argv, _) in cases.items()}
    for k, p in procs.items():
        _, err = p.communicate(timeout=120)
        assert_usage_error(p.returncode, err, cases[k][1])
        if k == "no-such-sweep":
            assert "no sweep s123" in err
