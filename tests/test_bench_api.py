"""``cdc bench api`` measures two paths of ``GET /experiments/{id}``: the pure-ASGI fast path and
the FastAPI route (a query string). Both answer the same JSON; the bench reports both."""
from __future__ import annotations

import json
import time

import pytest

from services.control_plane.serverproc import ServerProcess, http_json

from .conftest import run_cdc

pytestmark = pytest.mark.timeout(180)


def test_fast_path_and_route_answer_the_same(tmp_path):
    srv = ServerProcess(tmp_path / "runs").start()
    try:
        st, e = http_json(srv.url, "POST", "/experiments",
                          {"map": "gen:random:12x12:0.1:seed=1", "agents": 4, "steps": 5, "mode": "batch"})
        assert st == 201, e
        deadline = time.monotonic() + 60
        while http_json(srv.url, "GET", f"/experiments/{e['id']}")[1]["status"] in ("queued", "running"):
            assert time.monotonic() < deadline, "experiment did not finish"
            time.sleep(0.2)
        st1, fast = http_json(srv.url, "GET", f"/experiments/{e['id']}")
        st2, route = http_json(srv.url, "GET", f"/experiments/{e['id']}?via=route")
        assert st1 == st2 == 200 and fast == route and fast["status"] == "completed"
        assert http_json(srv.url, "GET", "/experiments/nosuch")[0] == http_json(
            srv.url, "GET", "/experiments/nosuch?via=route")[0] == 404
    finally:
        srv.stop()


def test_bench_api_reports_both_paths(tmp_path):
    r = run_cdc("bench", "api", "--mode", "batch", "--requests", "60", "--concurrency", "5", "--once",
                "--map", "gen:random:16x16:0.1:seed=1", "--agents", "8", "--json", cwd=tmp_path, timeout=150)
    res = json.loads(r.stdout)
    for key, what in (("load", "fast path"), ("load_route", "FastAPI route")):
        assert res[key]["requests"] == 60 and res[key]["ok"] == 60, res[key]
        assert what in res[key]["path"]
    assert res["checks"]["route_no_errors"] and res["checks"]["no_errors"]
