"""The control plane end to end: a real uvicorn server (child process, free loopback port) over a
real SQLite file; the life cycle of an experiment and of a sweep, the live stream, the CLI."""
from __future__ import annotations

import io
import json
import sqlite3
import time
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import httpx
import pytest

from services.control_plane.serverproc import ServerProcess

from tests.helpers import MAPS_DIR as MAPS

SMALL = {"map": "gen:random:16x16:0.1:seed=2", "agents": 8, "steps": 40, "seed": 1}
TERMINAL = {"completed", "failed", "stopped", "interrupted"}


def wait_for(client: httpx.Client, path: str, pred, timeout: float = 60.0, what: str = "condition"):
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        r = client.get(path)
        if r.status_code == 200:
            last = r.json()
            if pred(last):
                return last
        time.sleep(0.1)
    raise AssertionError(f"{what} not reached within {timeout}s; last: {json.dumps(last)[:500]}")


def wait_gone(pid: int, timeout: float) -> bool:
    import psutil

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if psutil.Process(pid).status() == psutil.STATUS_ZOMBIE:
                return True
        except psutil.NoSuchProcess:
            return True
        time.sleep(0.1)
    return False


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("cp")
    srv = ServerProcess(d / "runs", maps_dir=str(MAPS) if MAPS.is_dir() else None, max_parallel=1).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.url, timeout=30) as c:
        yield c


def test_experiment_life_cycle(server, client):
    r = client.post("/experiments", json=SMALL)
    assert r.status_code == 201, r.text
    e = r.json()
    eid = e["id"]
    assert r.headers["location"] == f"/experiments/{eid}"
    assert e["status"] in ("queued", "running")
    assert e["config"]["agents"] == 8 and e["config"]["map"] == SMALL["map"]
    assert "maps_dir" not in e["config"] and "record" not in e["config"]

    done = wait_for(client, f"/experiments/{eid}", lambda e: e["status"] in TERMINAL, what="completion")
    assert done["status"] == "completed", done
    assert done["progress"] == {"t": 40, "steps": 40, "fraction": 1.0}
    assert done["started_at"] >= done["created_at"] and done["finished_at"] >= done["started_at"]

    m = client.get(f"/experiments/{eid}/metrics").json()
    for k in ("tnct", "throughput", "events", "packets", "steps", "agents", "map", "controller", "mode"):
        assert k in m, k
    assert m["final"] is True and m["status"] == "completed"
    assert m["tnct"] == done["tnct"] and m["steps"] == 40
    assert [r["t"] for r in m["series"]] == list(range(40))
    assert m["series"][-1]["tnct"] == m["tnct"]
    assert m["throughput"] == pytest.approx(m["tnct"] / 40)

    # the summary equals what the batch runner prints for the same config (cdc run --json)
    from services.runner.batch import run_batch
    from services.runner.config import RunConfig

    ref = run_batch(RunConfig(**SMALL))
    assert (m["tnct"], m["events"], m["packets"]) == (ref["tnct"], ref["events"], ref["packets"])

    # the recording is a readable MCAP file with one /world/state per step (+ the initial one)
    rec = client.get(f"/experiments/{eid}/recording")
    assert rec.status_code == 200 and rec.headers["content-type"] == "application/octet-stream"
    p = Path(server.data_dir) / "rec.mcap"
    p.write_bytes(rec.content)
    from services.recorder.mcap_writer import read_json

    states = read_json(p, "/world/state")
    assert len(states) == 41 and states[-1]["completed"] == m["tnct"]

    png = client.get(f"/experiments/{eid}/plot.png")
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"

    st = client.get(f"/experiments/{eid}/state").json()
    assert st["frame"]["t"] == 40 and len(st["frame"]["positions"]) == 8 and len(st["frame"]["goals"]) == 8
    mp = client.get(f"/experiments/{eid}/map").json()
    assert (mp["height"], mp["width"]) == (16, 16) and len(mp["rows"]) == 16

    # state changes were recorded as they happened
    con = sqlite3.connect(Path(server.data_dir) / "control_plane.sqlite")
    seq = [s for (s,) in con.execute("SELECT status FROM transitions WHERE experiment_id=? ORDER BY n", (eid,))]
    assert seq == ["queued", "running", "completed"]
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    con.close()

    # stopping a finished run is a conflict; deleting it removes it and its files
    r = client.post(f"/experiments/{eid}/stop")
    assert r.status_code == 409 and "already finished" in r.json()["detail"]
    assert (Path(server.data_dir) / eid / "recording.mcap").is_file()
    assert client.delete(f"/experiments/{eid}").status_code == 204
    assert client.get(f"/experiments/{eid}").status_code == 404
    assert not (Path(server.data_dir) / eid).exists()


def test_stop_running_and_queue_bound(server, client):
    long = dict(SMALL, steps=1_000_000)
    a = client.post("/experiments", json=long).json()["id"]
    b = client.post("/experiments", json=long).json()["id"]
    wait_for(client, f"/experiments/{a}", lambda e: e["status"] == "running" and e["progress"]["t"] > 5,
             what="a running")
    # K = 1: the second waits in the queue while the first runs
    assert client.get(f"/experiments/{b}").json()["status"] == "queued"
    running = client.get("/experiments", params={"status": "running"}).json()
    assert [e["id"] for e in running["items"]] == [a]
    # a running experiment cannot be deleted
    r = client.delete(f"/experiments/{a}")
    assert r.status_code == 409
    # stopping a queued one is immediate
    r = client.post(f"/experiments/{b}/stop")
    assert r.status_code == 200 and r.json()["status"] == "stopped"
    # stopping a running one asks the worker, which writes its summary and ends 'stopped'
    r = client.post(f"/experiments/{a}/stop")
    assert r.status_code == 202
    e = wait_for(client, f"/experiments/{a}", lambda e: e["status"] in TERMINAL, timeout=30, what="a stopped")
    assert e["status"] == "stopped" and 0 < e["progress"]["t"] < 1_000_000
    m = client.get(f"/experiments/{a}/metrics").json()
    assert m["final"] is False and m["steps"] == e["progress"]["t"] and len(m["series"]) == e["progress"]["t"]
    assert client.get(f"/experiments/{b}").json()["status"] == "stopped"
    assert client.post(f"/experiments/{a}/stop").status_code == 409
    # the worker process is gone
    import psutil

    pid = e["pid"]
    assert pid
    assert wait_gone(pid, 15), f"worker {pid} still alive"
    for x in (a, b):
        assert client.delete(f"/experiments/{x}").status_code == 204


def test_list_filter_and_paging(server, client):
    ids = [client.post("/experiments", json=dict(SMALL, steps=3, seed=s)).json()["id"] for s in range(3)]
    for eid in ids:
        wait_for(client, f"/experiments/{eid}", lambda e: e["status"] in TERMINAL, what="completion")
    page1 = client.get("/experiments", params={"limit": 2, "offset": 0}).json()
    page2 = client.get("/experiments", params={"limit": 2, "offset": 2}).json()
    assert page1["total"] >= 3 and len(page1["items"]) == 2
    seen = [e["id"] for e in page1["items"] + page2["items"]]
    assert set(ids) <= set(seen) and len(seen) == len(set(seen))
    assert seen[:3] == ids[::-1]  # newest first
    done = client.get("/experiments", params={"status": "completed", "limit": 1000}).json()
    assert set(ids) <= {e["id"] for e in done["items"]}
    assert all(e["status"] == "completed" for e in done["items"])
    assert client.get("/experiments", params={"status": "queued"}).json()["items"] == []


def test_live_stream(server, client):
    eid = client.post("/experiments", json=dict(SMALL, steps=3000, agents=16)).json()["id"]
    events = []
    with client.stream("GET", f"/experiments/{eid}/stream", timeout=60) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        ev = None
        for line in r.iter_lines():
            if line.startswith("event:"):
                ev = line[6:].strip()
            elif line.startswith("data:"):
                events.append((ev, json.loads(line[5:])))
                frames = {d["frame"]["t"] for k, d in events if k == "state" and d["frame"]}
                if len(frames) >= 3 or ev == "end":
                    break
    kinds = [k for k, _ in events]
    assert kinds[0] == "init"
    init = events[0][1]
    assert init["map"]["height"] == 16 and len(init["map"]["rows"]) == 16 and init["config"]["agents"] == 16
    states = [d for k, d in events if k == "state"]
    ts = [d["frame"]["t"] for d in states if d["frame"]]
    assert ts == sorted(ts) and ts[-1] > ts[0], ts
    f = states[-1]["frame"]
    assert len(f["positions"]) == 16 and all(len(p) == 2 for p in f["positions"]) and len(f["goals"]) == 16
    rows = [r for d in states for r in d["series"]]
    assert [r["t"] for r in rows] == list(range(len(rows)))
    client.post(f"/experiments/{eid}/stop")
    wait_for(client, f"/experiments/{eid}", lambda e: e["status"] in TERMINAL, what="stop")
    # the stream of a finished run replays its last state and ends
    with client.stream("GET", f"/experiments/{eid}/stream", timeout=30) as r:
        kinds = [ln[6:].strip() for ln in r.iter_lines() if ln.startswith("event:")]
    assert kinds[0] == "init" and kinds[-1] == "end" and "state" in kinds


def test_sweep_life_cycle(server, client):
    spec = {"name": "tiny", "grid": {"map": ["random-32-32-20", "maze-32-32-2"] if MAPS.is_dir()
                                     else ["gen:random:16x16:0.1", "gen:maze:16x16"],
                                     "rch": [0.5, 1.0], "seed": [0, 1]},
            "base": {"agents": 6, "steps": 12, "controller": "local-astar"}}
    r = client.post("/sweeps", json=spec)
    assert r.status_code == 201, r.text
    s = r.json()
    sid = s["id"]
    assert s["n_experiments"] == 8 and s["axes"] == ["map", "rch", "seed"] and len(s["cells"]) == 4
    done = wait_for(client, f"/sweeps/{sid}", lambda s: s["status"] not in ("queued", "running"), timeout=90,
                    what="sweep completion")
    assert done["status"] == "completed" and done["counts"] == {"completed": 8}
    exps = client.get("/experiments", params={"sweep_id": sid, "limit": 100}).json()
    assert exps["total"] == 8
    by_id = {e["id"]: e for e in exps["items"]}
    from scipy import stats

    for cell in done["cells"]:
        assert set(cell["key"]) == {"map", "rch"} and cell["n"] == 2 and len(cell["experiments"]) == 2
        tn = [by_id[x]["tnct"] for x in cell["experiments"]]
        assert {by_id[x]["config"]["seed"] for x in cell["experiments"]} == {0, 1}
        mean = sum(tn) / 2
        assert cell["tnct_mean"] == pytest.approx(mean)
        s_ = (sum((v - mean) ** 2 for v in tn)) ** 0.5  # n - 1 = 1
        h = stats.t.ppf(0.975, 1) * s_ / 2 ** 0.5
        assert cell["ci95"] == pytest.approx([mean - h, mean + h])
        assert cell["params"]["controller"] == "local-astar"
    png = client.get(f"/sweeps/{sid}/plot.png")
    assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
    import struct

    width, height = struct.unpack(">II", png.content[16:24])  # the IHDR chunk
    assert width >= 750 and height >= 500  # legible at a column's width, title not cut
    assert any(x["id"] == sid for x in client.get("/sweeps").json()["items"])
    assert client.post(f"/sweeps/{sid}/stop").status_code == 409
    assert client.delete(f"/sweeps/{sid}").status_code == 204
    assert client.get(f"/sweeps/{sid}").status_code == 404
    assert client.get("/experiments", params={"sweep_id": sid}).json()["total"] == 0


def test_sweep_stop(server, client):
    base = {k: v for k, v in SMALL.items() if k != "seed"}
    spec = {"grid": {"seed": [0, 1, 2]}, "base": dict(base, steps=1_000_000)}
    sid = client.post("/sweeps", json=spec).json()["id"]
    wait_for(client, f"/sweeps/{sid}", lambda s: s["counts"].get("running") == 1, what="first cell running")
    r = client.post(f"/sweeps/{sid}/stop")
    assert r.status_code == 202 and r.json()["stopping"] == 3
    s = wait_for(client, f"/sweeps/{sid}", lambda s: s["status"] not in ("queued", "running"), timeout=30,
                 what="sweep stopped")
    assert s["status"] == "stopped" and s["counts"] == {"stopped": 3}
    assert client.delete(f"/sweeps/{sid}").status_code == 204


def _cli(argv: list[str]) -> tuple[int, str]:
    rc, out, _ = _cdc(argv)
    return rc, out


def _cdc(argv: list[str]) -> tuple[int, str, str]:
    from services.cli import main

    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


def _cli_error(argv: list[str]) -> str:
    """The one line a failing command prints (exit code 2)."""
    rc, _, err = _cdc(argv)
    assert rc == 2 and err.startswith("cdc: error: ") and err.count("\n") == 1, (rc, err)
    return err


def test_cli_parity(server, client):
    url = ["--url", server.url]
    rc, out = _cli(["exp", "submit", *url, "--map", SMALL["map"], "--agents", "5", "--steps", "10", "--wait",
                    "--json"])
    e = json.loads(out)
    assert rc == 0 and e["status"] == "completed" and e["config"]["agents"] == 5
    rc, out = _cli(["exp", "list", *url, "--status", "completed"])
    assert rc == 0 and e["id"] in out
    rc, out = _cli(["exp", "show", *url, e["id"], "--json"])
    assert json.loads(out)["id"] == e["id"]
    rc, out = _cli(["exp", "metrics", *url, e["id"], "--json"])
    assert json.loads(out)["tnct"] == e["tnct"]
    assert "already finished" in _cli_error(["exp", "stop", *url, e["id"]])
    assert "agents" in _cli_error(["exp", "submit", *url, "--map", SMALL["map"], "--agents", "100000"])
    out_path = Path(server.data_dir).parent / "cli.mcap"
    rc, out = _cli(["exp", "recording", *url, e["id"], "-o", str(out_path)])
    assert rc == 0 and out_path.stat().st_size > 0
    rc, out = _cli(["exp", "delete", *url, e["id"]])
    assert rc == 0
    assert "no experiment" in _cli_error(["exp", "show", *url, e["id"]])
    rc, out = _cli(["sweep", "submit", *url, "--map", SMALL["map"], "--agents", "4", "--steps", "5",
                    "--grid", "seed=0,1", "--grid", "rch=0.5,1", "--wait", "--json"])
    s = json.loads(out)
    assert rc == 0 and s["status"] == "completed" and s["n_experiments"] == 4
    rc, out = _cli(["sweep", "show", *url, s["id"]])
    assert rc == 0 and "TNCT mean" in out
    rc, out = _cli(["sweep", "plot", *url, s["id"], "-o", str(Path(server.data_dir).parent / "s.png")])
    assert rc == 0
    rc, out = _cli(["sweep", "delete", *url, s["id"]])
    assert rc == 0


def test_service_mode_experiment(server, client):
    cfg = dict(SMALL, mode="service", steps=15, tpkt=0.1, controller="reserve-astar")
    r = client.post("/experiments", json=cfg)
    assert r.status_code == 201, r.text
    eid = r.json()["id"]
    e = wait_for(client, f"/experiments/{eid}", lambda e: e["status"] in TERMINAL, timeout=120,
                 what="service-mode completion")
    assert e["status"] == "completed", e
    m = client.get(f"/experiments/{eid}/metrics").json()
    assert m["mode"] == "service" and m["steps"] == 15 and len(m["series"]) == 15
    assert "deadline_misses" in m and "latency" in m
    # the channel's per-step UL-DL exchange counts reach the series rows (as batch rows carry link
    # counts) and, summed, the live frame's packet counters
    keys = ("attempted", "delivered", "lost_fbl", "lost_deadline")
    with_counts = [r for r in m["series"] if "attempted" in r]
    assert len(with_counts) >= len(m["series"]) - 3, m["series"]  # a step may miss them (> 0.5 s late)
    assert sum(r["attempted"] for r in with_counts) > 0, m["series"]
    assert all(r["attempted"] >= r["delivered"] + r["lost_fbl"] + r["lost_deadline"] for r in with_counts)
    assert sum(r["delivered"] for r in with_counts) > 0
    sums = {k: sum(r.get(k, 0) for r in m["series"]) for k in keys}
    assert all(sums[k] <= m["packets"][k] for k in keys), (sums, m["packets"])  # steps without a report add 0
    frame = client.get(f"/experiments/{eid}/state").json()["frame"]
    assert {k: frame["packets"][k] for k in keys} == sums
    assert frame["connected"] is not None and len(frame["positions"]) == cfg["agents"]
    assert client.get(f"/experiments/{eid}/recording").status_code == 200
    # nothing of the run is left behind
    import psutil

    left = [p.pid for p in psutil.process_iter(["cmdline"]) if eid in " ".join(p.info["cmdline"] or [])]
    assert all(wait_gone(pid, 15) for pid in left), left
