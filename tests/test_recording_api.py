"""The dashboard's animation of a finished experiment: ``GET /experiments/{id}/animation.gif``
(rendered once from the run's recording by the same code as ``cdc recording render``), behind
the token like every other read, and a link to it in the dashboard."""
from __future__ import annotations

import io
import time

import httpx
import pytest
from PIL import Image

from services.control_plane.serverproc import ServerProcess

pytestmark = pytest.mark.timeout(180)

TOKEN = "s3cret-recording-test"
SMALL = {"map": "gen:random:16x16:0.1:seed=2", "agents": 8, "steps": 20, "seed": 1, "controller": "pibt",
         "rch": 0.5}


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    d = tmp_path_factory.mktemp("cp")
    srv = ServerProcess(d / "runs", max_parallel=1, token=TOKEN).start()
    try:
        with httpx.Client(base_url=srv.url, timeout=60, headers={"Authorization": f"Bearer {TOKEN}"}) as c:
            yield c
    finally:
        srv.stop()


def _wait(client, eid: str, pred, timeout: float = 90.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        e = client.get(f"/experiments/{eid}").json()
        if pred(e):
            return e
        time.sleep(0.1)
    raise AssertionError(f"experiment {eid} did not get there: {e}")


def test_animation_of_a_finished_experiment(client):
    eid = client.post("/experiments", json=SMALL).json()["id"]
    done = _wait(client, eid, lambda e: e["status"] in ("completed", "failed", "stopped", "interrupted"))
    assert done["status"] == "completed"
    r = client.get(f"/experiments/{eid}/animation.gif")
    assert r.status_code == 200 and r.headers["content-type"] == "image/gif"
    with Image.open(io.BytesIO(r.content)) as im:
        assert im.format == "GIF" and im.n_frames == SMALL["steps"] + 1  # t = 0 .. 20
    again = client.get(f"/experiments/{eid}/animation.gif")  # rendered once, then served
    assert again.status_code == 200 and again.content == r.content
    # behind the token like every read
    anon = httpx.get(f"{client.base_url}/experiments/{eid}/animation.gif", timeout=30)
    assert anon.status_code == 401
    assert client.get("/experiments/nope/animation.gif").status_code == 404


def test_no_animation_before_the_run_finishes(client):
    eid = client.post("/experiments", json={**SMALL, "steps": 100000}).json()["id"]
    try:
        _wait(client, eid, lambda e: e["status"] == "running")
        r = client.get(f"/experiments/{eid}/animation.gif")
        assert r.status_code == 409 and "once it has finished" in r.json()["detail"]
    finally:
        client.post(f"/experiments/{eid}/stop")


def test_dashboard_links_the_animation(client):
    html = client.get("/").text
    js = client.get("/static/app.js").text
    assert 'id="animation-link"' in html
    assert '["#animation-link", "animation.gif"]' in js
