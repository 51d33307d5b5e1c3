"""Runs survive a control-plane crash, with real kills, on SQLite and on PostgreSQL.

* The control plane is SIGKILLed mid-run and restarted: the worker ran on meanwhile, the restarted
  control plane re-adopts it, and the run completes whole: every step's metric row, the recording's
  every state, and the TNCT (per step and final) of an uninterrupted run of the same seed (a
  batch run in this process; lockstep service mode must reproduce it exactly).
* The control plane is killed and never comes back: the worker finishes its run (bounded by its
  step count) and leaves its status, rows and summary in the store.
* The worker is SIGKILLed: the run is ``interrupted`` (never left ``running``), what it recorded up
  to the kill stays (store rows, and the recording up to its last flushed chunk, <= 1 s before the
  kill), nothing of it is left running, and the control plane goes on running new work.

PostgreSQL runs on a throwaway server (see tests/test_api_postgres.py); the PostgreSQL cases skip,
with the reason in the test summary, when its binaries or driver are missing.
"""
from __future__ import annotations

import os
import secrets
import signal
import time
from pathlib import Path

import httpx
import psutil
import pytest

from services.control_plane.serverproc import ServerProcess
from services.control_plane.store import Store
from services.control_plane.worker import ENV_MARKER
from tests.helpers import pids_gone
from tests.test_api_postgres import pg  # noqa: F401  (the throwaway PostgreSQL server fixture)

pytestmark = pytest.mark.timeout(240)

BATCH = {"map": "gen:random:24x24:0.15:seed=3", "agents": 12, "seed": 2}
SERVICE = {"map": "gen:random:16x16:0.1:seed=2", "agents": 8, "seed": 1, "mode": "service", "lockstep": True,
           "edge_processes": 1}


class Backend:
    def __init__(self, name: str, data: Path, db_url: str | None):
        self.name = name
        self.data = data
        self.db_url = db_url or f"sqlite:///{data / 'control_plane.sqlite'}"
        self.env = {"CDC_DB_URL": db_url} if db_url else {}

    def server(self, log: str = "server.log") -> ServerProcess:
        return ServerProcess(self.data, env=self.env, log_path=self.data.parent / log)

    def store(self) -> Store:
        return Store(self.db_url, migrate=False)


@pytest.fixture(params=["sqlite", "postgresql"])
def backend(request, tmp_path) -> Backend:
    if request.param == "sqlite":
        return Backend("sqlite", tmp_path / "runs", None)
    server = request.getfixturevalue("pg")
    name = "cdc_" + secrets.token_hex(4)  # a database of its own per test
    with server.connect() as db:
        db.execute(f"CREATE DATABASE {name}")
    return Backend("postgresql", tmp_path / "runs", server.url.rsplit("/", 1)[0] + "/" + name)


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


def kill_all(pids) -> None:
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def reference(cfg: dict) -> list[int]:
    """TNCT after each step of an uninterrupted batch run of ``cfg`` (lockstep service mode equals it)."""
    from services.runner.batch import BatchRun
    from services.runner.config import RunConfig

    d = {k: v for k, v in cfg.items() if k not in ("mode", "lockstep", "edge_processes")}
    run = BatchRun(RunConfig.from_dict(d).validate())
    while not run.done:
        run.step()
    return [int(r["tnct"]) for r in run.metrics.series]


def submit_and_wait(c: httpx.Client, cfg: dict, min_t: int) -> dict:
    r = c.post("/experiments", json=cfg)
    assert r.status_code == 201, r.text
    eid = r.json()["id"]
    return wait_for(lambda: (lambda e: e if e["status"] == "running" and e["progress"]["t"] >= min_t else None)(
        c.get(f"/experiments/{eid}").json()), 90, "the run to make progress")


def crash(srv: ServerProcess) -> None:
    os.kill(srv.pid, signal.SIGKILL)
    srv.proc.wait(timeout=10)
    srv.stop()  # closes its log


def states(data: Path, eid: str) -> list[int]:
    """The ``t`` of every /world/state message in the run's recording (readable while unfinished)."""
    from services.recorder.mcap_writer import read_json

    return [m["t"] for m in read_json(data / eid / "recording.mcap", "/world/state")]


def notes(store: Store, eid: str) -> list[tuple[str, str | None]]:
    return [(t["status"], t["note"]) for t in store.transitions_of(eid)]


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["batch", "service"])
def test_server_killed_and_restarted_run_is_readopted(backend, mode):
    if mode == "service":
        cfg = dict(SERVICE, steps=2000)
    else:
        cfg = dict(BATCH, steps=3000)
    ref = reference(cfg)
    srv = backend.server().start()
    try:
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            e = submit_and_wait(c, cfg, min_t=30)
        eid, pid = e["id"], e["pid"]
        crash(srv)
    finally:
        srv.stop()
    # the worker runs on without its control plane, and keeps recording to the store
    store = backend.store()
    try:
        t0 = store.get_experiment(eid, config=False)["progress_t"]
        assert psutil.pid_exists(pid)
        wait_for(lambda: store.get_experiment(eid, config=False)["progress_t"] > t0 + 5, 30,
                 "progress without the control plane")
        srv = backend.server("restart.log").start()
        try:
            with httpx.Client(base_url=srv.url, timeout=30) as c:
                e = c.get(f"/experiments/{eid}").json()
                assert e["status"] == "running" and e["pid"] == pid, e  # re-adopted, not interrupted
                assert c.get("/health").json()["running"] == [eid]
                e = wait_for(lambda: (lambda x: x if x["status"] != "running" else None)(
                    c.get(f"/experiments/{eid}").json()), 180, "the re-adopted run to finish")
                assert e["status"] == "completed", e
                assert e["progress"] == {"t": cfg["steps"], "steps": cfg["steps"], "fraction": 1.0}
                m = c.get(f"/experiments/{eid}/metrics").json()
                # the whole run: a row for every step, the TNCT of the uninterrupted run step by step
                assert [r["t"] for r in m["series"]] == list(range(cfg["steps"]))
                assert [r["tnct"] for r in m["series"]] == ref
                assert e["tnct"] == m["tnct"] == ref[-1] > 0
                wait_for(lambda: c.get("/health").json()["running"] == [], 10, "the launcher to let it go")
                # and the restarted control plane runs new work
                new = c.post("/experiments", json=dict(BATCH, steps=5)).json()["id"]
                wait_for(lambda: c.get(f"/experiments/{new}").json()["status"] == "completed", 60, "a new run")
        finally:
            srv.stop()
        # the recording is whole: the state after every step, t = 0 .. steps
        assert states(backend.data, eid) == list(range(cfg["steps"] + 1))
        trail = notes(store, eid)
        assert ("running", "control plane gone; the worker runs on") in trail, trail
        assert any(n and n.startswith(f"re-adopted by the restarted control plane (worker pid {pid})")
                   for _, n in trail), trail
        assert [s for s, _ in trail if s != "running"] == ["queued", "completed"], trail
    finally:
        store.close()
    wait_for(lambda: not run_processes(eid), 15, "the run's processes to end")


def test_worker_finishes_when_its_server_never_returns(backend):
    cfg = dict(BATCH, steps=800)
    ref = reference(cfg)
    srv = backend.server().start()
    try:
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            e = submit_and_wait(c, cfg, min_t=10)
        crash(srv)
    finally:
        srv.stop()
    eid, pid = e["id"], e["pid"]
    store = backend.store()
    try:
        done = wait_for(lambda: (lambda x: x if x["status"] != "running" else None)(
            store.get_experiment(eid, config=False)), 120, "the orphaned run to finish")
        assert done["status"] == "completed" and done["progress_t"] == cfg["steps"], done
        assert [int(r["tnct"]) for r in store.series(eid)] == ref
        summary = store.summary(eid)
        assert summary["tnct"] == ref[-1] == done["tnct"] and summary["steps"] == cfg["steps"]
        assert ("completed", "finished without its control plane") in notes(store, eid)
        wait_for(lambda: pids_gone([pid]), 15, "the worker to exit")
        assert states(backend.data, eid) == list(range(cfg["steps"] + 1))
    finally:
        store.close()


@pytest.mark.parametrize("mode", ["batch", "service"])
def test_worker_killed_run_is_interrupted(backend, mode):
    if mode == "service":
        cfg = dict(SERVICE, steps=100_000)
    else:
        cfg = dict(BATCH, steps=1_000_000)
    with backend.server() as srv, httpx.Client(base_url=srv.url, timeout=30) as c:
        e = submit_and_wait(c, cfg, min_t=20)
        eid, pid = e["id"], e["pid"]
        before = c.get(f"/experiments/{eid}/metrics").json()
        procs = run_processes(eid)
        assert pid in procs and (mode == "batch" or len(procs) >= 4), procs  # service: + world, channel, edge
        time.sleep(1.2)  # the recorder closes a chunk at least every second: what `before` saw is on disk
        os.kill(pid, signal.SIGKILL)
        try:
            e = wait_for(lambda: (lambda x: x if x["status"] != "running" else None)(
                c.get(f"/experiments/{eid}").json()), 20, "the killed run to be marked")
            assert e["status"] == "interrupted", e
            assert f"its worker (pid {pid}) killed by SIGKILL" in e["error"], e
            # what was recorded before the kill stays
            m = c.get(f"/experiments/{eid}/metrics").json()
            n = len(before["series"])
            assert n >= 20 and m["series"][:n] == before["series"]
            assert e["progress"]["t"] == len(m["series"]) >= before["progress"]["t"]
            # the recording reads up to the kill: every state from t = 0, at least up to what the store had
            ts = states(srv.data_dir, eid)
            assert ts == list(range(len(ts))) and len(ts) - 1 >= before["progress"]["t"], (len(ts), before["progress"])
            rec = c.get(f"/experiments/{eid}/recording")
            assert rec.status_code == 200 and rec.content[:8] == b"\x89MCAP0\r\n"
            # nothing of the run is left running (service mode: its role processes too)
            wait_for(lambda: pids_gone(procs), 15, "the run's processes to be killed")
            assert c.get("/experiments", params={"status": "running"}).json()["total"] == 0
            # the queue slot is free again
            new = c.post("/experiments", json=dict(BATCH, steps=5)).json()["id"]
            wait_for(lambda: c.get(f"/experiments/{new}").json()["status"] == "completed", 60, "a new run")
        finally:
            kill_all(run_processes(eid))


def test_restart_interrupts_a_run_whose_worker_died_meanwhile(backend):
    """Server and worker both die: the restarted control plane finds no worker and marks the run
    ``interrupted`` (its rows kept); the other processes of the run are killed."""
    cfg = dict(BATCH, steps=1_000_000)
    srv = backend.server().start()
    try:
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            e = submit_and_wait(c, cfg, min_t=20)
        eid, pid = e["id"], e["pid"]
        crash(srv)
    finally:
        srv.stop()
    os.kill(pid, signal.SIGKILL)
    wait_for(lambda: pids_gone([pid]), 10, "the worker to die")
    store = backend.store()
    try:
        t_kill = store.get_experiment(eid, config=False)["progress_t"]
        with backend.server("restart.log") as srv, httpx.Client(base_url=srv.url, timeout=30) as c:
            e = c.get(f"/experiments/{eid}").json()
            assert e["status"] == "interrupted" and "worker died while the control plane was down" in e["error"], e
            m = c.get(f"/experiments/{eid}/metrics").json()
            assert [r["t"] for r in m["series"]] == list(range(t_kill))
            assert c.get("/health").json()["running"] == []
        assert notes(store, eid)[-1] == ("interrupted", "recovered on restart")
    finally:
        store.close()
