"""The Ray backend against a real one-node Ray cluster on loopback (``ray start --head`` in a temp
dir, no dashboard, token auth; stopped by PID): pool ≡ Ray cell by cell, a dying task retried once
then failed with Ray's reason, a killed sweep resumed without re-running its finished cells, the
control plane serving over Ray, and the set-up errors (unreachable head, a worker that cannot
import the project) as one line before any cell starts."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
from sqlalchemy.exc import OperationalError

from services.control_plane.executors.ray import LocalRayHead
from services.control_plane.store import Store

from tests.conftest import assert_usage_error, cdc_command, run_cdc
from tests.helpers import pids_gone

pytestmark = pytest.mark.slow
TERMINAL = {"completed", "failed", "stopped", "interrupted"}
MAPS = "gen:random:20x20:0.15:seed=4,gen:maze:24x24:2:seed=2"


@pytest.fixture(scope="module")
def head():
    with LocalRayHead(num_cpus=2) as h:
        pids = h.pids()
        yield h
    assert pids_gone(pids), "the Ray head left processes behind"


def _store(data_dir: Path) -> Store:
    return Store(f"sqlite:///{data_dir / 'control_plane.sqlite'}", migrate=False)


def _migrated_store(data_dir: Path) -> Store | None:
    """The sweep's store once its tables exist: the file appears a moment before the migration
    creates them, so an existing file alone is not a usable store."""
    if not (data_dir / "control_plane.sqlite").exists():
        return None
    store = _store(data_dir)
    try:
        store.list_experiments(limit=1)
    except OperationalError:  # no such table yet: the migration has not run; poll again
        store.engine.dispose()
        return None
    return store


def _series(store: Store, eid: str) -> list[dict]:
    return [{k: v for k, v in row.items() if k != "step_ms"} for row in store.series(eid)]


def _wait(pred, timeout: float, what: str, poll: float = 0.1):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(poll)
    raise AssertionError(f"{what} not reached within {timeout} s")


def _start_sweep(*args: str) -> subprocess.Popen:
    return subprocess.Popen([*cdc_command(), "sweep", "run", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=dict(os.environ), start_new_session=True)


def test_pool_and_ray_give_identical_cells(head, tmp_path):
    grid = ["--grid", f"map={MAPS}", "--grid", "rch=0.25,1", "--agents", "24", "--steps", "40", "--seed", "3",
            "--workers", "2", "--json"]
    # both at once (two data dirs; batch cells are logical time, so sharing the cores changes no result)
    pool = _start_sweep(*grid, "--data-dir", str(tmp_path / "pool"))
    ray = _start_sweep(*grid, "--data-dir", str(tmp_path / "ray"), "--backend", "ray", "--ray-address", head.address)
    try:
        (pool_out, pool_err), (ray_out, ray_err) = pool.communicate(timeout=180), ray.communicate(timeout=180)
    finally:
        for p in (pool, ray):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
    assert pool.returncode == 0, pool_err
    assert ray.returncode == 0, ray_err
    a, b = json.loads(pool_out), json.loads(ray_out)
    assert a["backend"]["backend"] == "pool" and b["backend"]["backend"] == "ray"
    assert b["backend"]["ray_address"] == head.address
    assert a["counts"] == b["counts"] == {"completed": 4}
    cells_a = {json.dumps(c["key"], sort_keys=True): c for c in a["cells"]}
    cells_b = {json.dumps(c["key"], sort_keys=True): c for c in b["cells"]}
    assert cells_a.keys() == cells_b.keys() and len(cells_a) == 4
    sa, sb = _store(tmp_path / "pool"), _store(tmp_path / "ray")
    try:
        for k in cells_a:
            assert cells_a[k]["tnct_mean"] == cells_b[k]["tnct_mean"], k
            ea, eb = cells_a[k]["experiments"][0], cells_b[k]["experiments"][0]
            ra, rb = _series(sa, ea), _series(sb, eb)
            assert len(ra) == 40 and ra == rb, k  # every step's metric row, not only the final TNCT
            assert sa.summary(ea)["tnct"] == sb.summary(eb)["tnct"]
        assert any(c["tnct_mean"] > 0 for c in cells_a.values())
        # the Ray cell wrote its worker log like a pool worker
        eb = next(iter(cells_b.values()))["experiments"][0]
        assert "ray task on node" in (tmp_path / "ray" / eb / "worker.log").read_text()
    finally:
        sa.close()
        sb.close()


def test_a_dying_task_is_retried_once_then_failed(head, tmp_path):
    data = tmp_path / "runs"
    proc = _start_sweep("--grid", "steps=30,100000", "--agents", "32", "--map", "gen:random:24x24:0.15:seed=1",
                        "--data-dir", str(data), "--backend", "ray", "--ray-address", head.address)
    try:
        store = _wait(lambda: _migrated_store(data), 60, "the store")
        long_id = lambda: next((r["id"] for r in store.list_experiments(limit=10)[0]  # noqa: E731
                                if r["config"]["steps"] == 100000), None)
        eid = _wait(long_id, 60, "the long cell")
        pids = []
        for attempt in (1, 2):
            def running_pid():
                e = store.get_experiment(eid, config=False)
                return e["pid"] if e["status"] == "running" and e["pid"] and e["pid"] not in pids \
                    and e["progress_t"] >= 3 else None
            pid = _wait(running_pid, 90, f"attempt {attempt} running")
            pids.append(pid)
            os.kill(pid, signal.SIGKILL)  # the Ray worker process running the task
        e = _wait(lambda: (x := store.get_experiment(eid, config=False))["status"] in TERMINAL and x, 60,
                  "the long cell's end")
        assert e["status"] == "failed", e
        assert "ray task died twice" in e["error"], e["error"]
        assert "Worker" in e["error"] or "died" in e["error"]
        notes = [t["note"] or "" for t in store.transitions_of(eid)]
        assert sum("retried once" in n for n in notes) == 1, notes
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 1, err  # not every cell completed
        short = [r for r in store.list_experiments(limit=10)[0] if r["config"]["steps"] == 30]
        assert [r["status"] for r in short] == ["completed"]
        assert store.get_experiment(short[0]["id"], config=False)["progress_t"] == 30
        store.close()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def test_a_killed_sweep_resumes_without_rerunning_finished_cells(head, tmp_path):
    data = tmp_path / "runs"
    args = ["--agents", "16", "--map", "gen:random:20x20:0.15:seed=5", "--data-dir", str(data), "--backend", "ray",
            "--ray-address", head.address, "--workers", "1"]
    proc = _start_sweep("--grid", "steps=20,20,100000,20", *args)
    res = None
    try:
        store = _wait(lambda: _migrated_store(data), 60, "the store")
        cells = lambda: store.list_experiments(limit=10)[0]  # noqa: E731
        _wait(lambda: len(cells()) == 4 and sum(r["status"] == "completed" for r in cells()) == 2 and
              any(r["status"] == "running" and r["progress_t"] > 2 for r in cells()), 120, "two cells done")
        os.killpg(proc.pid, signal.SIGKILL)  # the sweep's driver dies; its Ray tasks die with it
        proc.wait()
        before = {r["id"]: (r["status"], r["finished_at"], len(store.transitions_of(r["id"]))) for r in cells()}
        sid = cells()[0]["sweep_id"]
        store.close()
        # the long cell cannot finish in a test: resume with it shortened is not allowed (configs are
        # fixed), so stop it through the store once resumed and check what ran
        res = _start_sweep("--resume", sid, "--data-dir", str(data), "--backend", "ray", "--ray-address",
                           head.address, "--workers", "1", "--json")
        store = _store(data)
        long_id = next(i for i, r in ((r["id"], r) for r in cells()) if r["config"]["steps"] == 100000)
        resumed = lambda: any(t["note"] == "sweep resumed" for t in store.transitions_of(long_id))  # noqa: E731
        _wait(lambda: resumed() and store.get_experiment(long_id, config=False)["status"] == "running"
              and store.get_experiment(long_id, config=False)["progress_t"] > 0, 90, "the resumed long cell")
        store.request_stop(long_id)
        out, err = res.communicate(timeout=120)
        agg = json.loads(out)
        after = {r["id"]: (r["status"], r["finished_at"], len(store.transitions_of(r["id"]))) for r in cells()}
        for eid, (st, fin, n) in before.items():
            if st == "completed":
                assert after[eid] == (st, fin, n), "a completed cell ran again"
        assert agg["resumed"] == 1, agg  # the killed long cell; the cell never started was still queued
        # the killed long cell reads running, or failed where its Ray worker recorded its own death before
        # the snapshot (a race with the kill); either way the resume ran it again (resumed == 1)
        killed = sorted(st for st, _, _ in before.values())
        assert killed in (["completed", "completed", "queued", "running"], ["completed", "completed", "failed", "queued"])
        notes = [t["note"] for t in store.transitions_of(long_id)]
        assert "sweep resumed" in notes
        assert sorted(s for s, _, _ in after.values()) == ["completed", "completed", "completed", "stopped"]
        assert res.returncode == 1  # one cell was stopped
        store.close()
    finally:
        for p in (proc, res):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def test_control_plane_serves_over_ray(head, tmp_path):
    from services.control_plane.serverproc import ServerProcess
    from services.runner.batch import BatchRun
    from services.runner.config import RunConfig

    cfg = {"map": "gen:random:16x16:0.1:seed=2", "agents": 8, "steps": 30, "seed": 1}
    with ServerProcess(tmp_path / "runs", max_parallel=None,
                       extra_args=["--backend", "ray", "--ray-address", head.address]).start(timeout=90) as srv:
        code, e = srv.request("POST", "/experiments", cfg)
        assert code == 201, e
        deadline = time.monotonic() + 90
        while e["status"] not in TERMINAL and time.monotonic() < deadline:
            time.sleep(0.2)
            e = srv.request("GET", f"/experiments/{e['id']}")[1]
        assert e["status"] == "completed", e
        assert "backend ray" in srv.log_tail() and "K=2" in srv.log_tail()
    run = BatchRun(RunConfig.from_dict(cfg).validate())
    while not run.done:
        run.step()
    assert e["tnct"] == run.summary()["tnct"]


def test_unreachable_ray_address_is_one_line_before_any_cell(tmp_path):
    from services.control_plane.serverproc import free_port as _free_port

    port = _free_port()
    r = run_cdc("sweep", "run", "--grid", "rch=0,1", "--agents", "8", "--steps", "5", "--data-dir", tmp_path,
                "--backend", "ray", "--ray-address", f"127.0.0.1:{port}", timeout=60)
    assert_usage_error(r.returncode, r.stderr, "--ray-address")
    assert "cannot reach" in r.stderr
    s = _store(tmp_path)
    try:
        assert s.list_sweeps()[1] == 0 and s.list_experiments()[1] == 0  # nothing was written, nothing ran
    finally:
        s.close()
    r = run_cdc("serve", "--backend", "ray", "--ray-address", f"127.0.0.1:{port}", "--data-dir", tmp_path / "s",
                "--port", str(_free_port()), timeout=60)
    assert_usage_error(r.returncode, r.stderr, "--ray-address")
    r = run_cdc("sweep", "run", "--grid", "rch=0,1", "--ray-address", "127.0.0.1:1", "--data-dir", tmp_path)
    assert_usage_error(r.returncode, r.stderr, "--ray-address")  # (without --backend ray)


def test_a_worker_that_cannot_import_the_project_is_reported(tmp_path):
    """A head whose Python sees Ray and the dependencies but not the project (a venv whose only
    site-packages entry is ours, read without its .pth files: the editable install is not among them)."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=60)
    import sysconfig

    site = next(Path(venv).glob("lib/python*/site-packages"))
    (site / "cdc_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    py = str(venv / "bin" / "python")
    assert subprocess.run([py, "-c", "import ray"], capture_output=True, cwd=tmp_path).returncode == 0
    assert subprocess.run([py, "-c", "import services"], capture_output=True, cwd=tmp_path).returncode != 0
    with LocalRayHead(num_cpus=1, python=py) as h:
        t0 = time.monotonic()
        r = run_cdc("sweep", "run", "--grid", "rch=0,1", "--agents", "8", "--steps", "5", "--data-dir",
                    tmp_path / "runs", "--backend", "ray", "--ray-address", h.address, timeout=150,
                    cwd=tmp_path)  # (Ray puts the driver's working directory on its workers' sys.path)
        assert time.monotonic() - t0 < 120  # reported, not a hang
    assert_usage_error(r.returncode, r.stderr, "--backend ray")
    assert "No module named 'services'" in r.stderr, r.stderr
