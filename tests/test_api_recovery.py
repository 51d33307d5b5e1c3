"""Crash recovery: kill the control plane by PID in the middle of a run, restart it on the same
data directory; the run is ``interrupted`` (never left ``running``), what was recorded before the
kill is intact, and none of its processes is left behind."""
from __future__ import annotations

import os
import time
from pathlib import Path

import httpx
import psutil
import pytest

from services.control_plane.serverproc import ServerProcess
from services.control_plane.worker import ENV_MARKER, ENV_NO_WATCHDOG

LONG = {"map": "gen:random:24x24:0.15:seed=3", "agents": 12, "steps": 1_000_000, "seed": 2}


def wait_for(fn, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = fn()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"{what} not reached within {timeout}s")


def run_processes(eid: str) -> list[int]:
    """Live processes that belong to experiment ``eid`` (its worker and whatever the worker started)."""
    out = []
    for p in psutil.process_iter(["pid", "cmdline"]):
        try:
            if p.status() == psutil.STATUS_ZOMBIE:
                continue
            cmd = " ".join(p.info["cmdline"] or [])
            if eid in cmd or p.environ().get(ENV_MARKER, "").endswith(":" + eid):
                out.append(p.pid)
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue
    return out


def start_and_crash(tmp: Path, cfg: dict, env: dict, min_t: int):
    """Start a control plane, run ``cfg`` until ``min_t`` steps are recorded, SIGKILL the server.
    Returns (data_dir, experiment id, metrics read just before the kill, worker pid)."""
    data = tmp / "runs"
    srv = ServerProcess(data, env=env).start()
    try:
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            r = c.post("/experiments", json=cfg)
            assert r.status_code == 201, r.text
            eid = r.json()["id"]
            e = wait_for(lambda: (lambda e: e if e["status"] == "running" and e["progress"]["t"] >= min_t else None)(
                c.get(f"/experiments/{eid}").json()), 90, "the run to make progress")
            before = c.get(f"/experiments/{eid}/metrics").json()
        pid = e["pid"]
        assert pid and psutil.pid_exists(pid)
        os.kill(srv.pid, 9)  # the crash
        srv.proc.wait(timeout=10)
    finally:
        srv.stop()
    return data, eid, before, pid


def check_after_restart(data: Path, eid: str, before: dict):
    with ServerProcess(data, log_path=data.parent / "restart.log").start() as srv, \
            httpx.Client(base_url=srv.url, timeout=30) as c:
        e = c.get(f"/experiments/{eid}").json()
        assert e["status"] == "interrupted", e
        assert e["error"]
        m = c.get(f"/experiments/{eid}/metrics").json()
        n = len(before["series"])
        assert n > 0 and m["series"][:n] == before["series"], "per-step rows recorded before the kill changed"
        assert m["steps"] >= before["steps"] and m["tnct"] >= before["tnct"]
        assert c.get("/experiments", params={"status": "running"}).json()["total"] == 0
        rec = c.get(f"/experiments/{eid}/recording")
        assert rec.status_code == 200 and len(rec.content) > 0
        # the control plane still works after recovery
        r = c.post("/experiments", json=dict(LONG, steps=5))
        assert r.status_code == 201
        new = r.json()["id"]
        wait_for(lambda: c.get(f"/experiments/{new}").json()["status"] == "completed", 60, "a new run to complete")
        return c.get(f"/experiments/{eid}").json()


def test_crash_worker_notices_and_stops(tmp_path):
    """The worker watches its parent: when the control plane dies, it records ``interrupted`` and exits."""
    data, eid, before, pid = start_and_crash(tmp_path, LONG, {}, min_t=50)
    wait_for(lambda: not run_processes(eid), 15, "the worker to exit after the crash")
    check_after_restart(data, eid, before)


@pytest.mark.parametrize("mode", ["batch", "service"])
def test_crash_leftover_worker_is_reaped_on_restart(tmp_path, mode):
    """A worker that outlives the control plane (watchdog off) is killed by PID on restart, with
    everything it started (service mode: world, channel, edge processes)."""
    cfg = dict(LONG)
    if mode == "service":
        from services.control_plane.configs import service_mode_available

        if not service_mode_available():
            pytest.skip("service mode (services/runner/service.py) is not installed")
        cfg.update(mode="service", steps=3000, tpkt=0.05)
    data, eid, before, pid = start_and_crash(tmp_path, cfg, {ENV_NO_WATCHDOG: "1"}, min_t=5)
    time.sleep(0.5)
    left = run_processes(eid)
    assert pid in left, "the worker should have survived the crash (watchdog off)"
    if mode == "service":
        assert len(left) >= 3, left  # worker + world + channel + edge
    check_after_restart(data, eid, before)
    wait_for(lambda: not run_processes(eid), 15, "leftover processes to be killed")
    import sqlite3

    con = sqlite3.connect(data / "control_plane.sqlite")
    notes = [n for (n,) in con.execute("SELECT note FROM transitions WHERE experiment_id=? ORDER BY n", (eid,))]
    con.close()
    assert notes[-1] == "recovered on restart", notes
