"""Bad input over REST: every invalid config is a 422 whose message names the field; unknown ids
are 404; conflicts are 409; with a token, every endpoint but /health needs it. Real server, real SQLite."""
from __future__ import annotations


import httpx
import pytest

from services.control_plane.serverproc import ServerProcess

from tests.helpers import MAPS_DIR as MAPS
OK = {"map": "gen:random:16x16:0.1:seed=2", "agents": 4, "steps": 5}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("cpv")
    # K = 0: accepted experiments are queued but never run (this file checks the edge only)
    srv = ServerProcess(d / "runs", maps_dir=str(MAPS) if MAPS.is_dir() else None, max_parallel=0).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.url, timeout=30) as c:
        yield c


BAD_CONFIGS = [
    ({"map": "no-such-map"}, "map", "not found"),
    ({"map": "../../etc/passwd"}, "map", "not a path"),
    ({"map": "/etc/passwd"}, "map", "not a path"),
    ({"map": "maps/random-32-32-20.map"}, "map", "not a path"),
    ({"map": ""}, "map", None),
    ({"map": "a" * 129}, "map", "at most 128"),
    ({"map": "a" * 128}, "map", "not found"),  # the longest name is looked up (and not found), not a 500
    ({"map": ".hidden"}, "map", "not a path"),
    ({"map": "x\u00e9"}, "map", "not a path"),
    ({"scen": "s" * 256}, "scen", "at most 128"),  # what schemathesis found: a 500 (ENAMETOOLONG)
    ({"scen": "s" * 128}, "scen", "not found"),
    ({"scen": "../../etc/passwd"}, "scen", "not a path"),
    ({"scen": ".."}, "scen", "not a path"),
    ({"scen": ""}, "scen", None),
    ({"controller": "../x"}, "controller", None),
    ({"scheduler": "x" * 65}, "scheduler", None),
    ({"radio": {"k" * 100: 1}}, "radio", "at most 64"),
    ({"radio": {"f0_ghz": [[[1]]]}}, "radio.f0_ghz", None),
    ({"radio": {"f0_ghz": "x" * 100}}, "radio.f0_ghz", None),
    ({"map": "gen:random:100000x100000:0.2"}, "map", None),
    ({"map": "gen:random:1024x1024:0.2"}, "map", "limit"),
    ({"map": "gen:random:64x64:1.5"}, "map", "density"),
    ({"map": "gen:nope:8x8"}, "map", "unknown generator"),
    ({"agents": 0}, "agents", None),
    ({"agents": -3}, "agents", None),
    ({"agents": 1.5}, "agents", None),
    ({"agents": "many"}, "agents", None),
    ({"agents": 5000, "map": "gen:random:16x16:0.1"}, "agents", "do not fit"),
    ({"agents": 241, "map": "gen:empty:16x15"}, "agents", "do not fit"),
    ({"rch": 1.5}, "rch", None),
    ({"rch": -0.1}, "rch", None),
    ({"rch": "half"}, "rch", None),
    ({"steps": -1}, "steps", None),
    ({"steps": 10**12}, "steps", None),
    ({"seed": -1}, "seed", None),
    ({"mode": "turbo"}, "mode", None),
    ({"controller": "nope"}, "controller", "unknown"),
    ({"channel": "wifi"}, "channel", None),
    ({"tpkt": 0}, "tpkt", None),
    ({"fov": 4}, "fov", "odd"),
    ({"eps_stay": 2}, "eps_stay", None),
    ({"eps_stay": 0.6, "eps_side": 0.6}, "eps", "<= 1"),
    ({"edge_processes": 0}, "edge_processes", None),
    ({"edge_processes": 9, "agents": 4}, "edge_processes", None),
    ({"radio": {"no_such_param": 1}}, "radio.no_such_param", "unknown"),
    ({"ul_content": "hidden"}, "ul_content", None),
    ({"adaptive_dilation": "yes"}, "adaptive_dilation", None),
    ({"adaptive_dilation": True, "mode": "service"}, "adaptive_dilation", "needs time_dilation"),
    ({"odrm_budget": "cpu"}, "odrm_budget", None),
    ({"odrm_expansions": 0}, "odrm_expansions", None),
    ({"odrm_expansions": -5}, "odrm_expansions", None),
    ({"odrm_expansions": 2.5}, "odrm_expansions", None),
    ({"radio": {"c_dl": -1}}, "radio.c_dl", None),
    ({"radio": {"c_dl": 100}, "agents": 8, "rch": 0.5}, "radio.c_dl", "exceeds the RB budget"),
    ({"radio": {"dl_budget": "huge"}}, "radio.dl_budget", None),
    ({"radio": {"f0_ghz": -1}}, "radio.f0_ghz", None),
    ({"radio": "loud"}, "radio", None),
    ({"scen": "../x.scen"}, "scen", None),
    ({"scen": "missing-file"}, "scen", "not found"),
    ({"record": "/tmp/x.mcap"}, "record", "unknown field"),
    ({"maps_dir": "/etc"}, "maps_dir", "unknown field"),
    ({"bogus": 1}, "bogus", "unknown field"),
]


@pytest.mark.parametrize("patch,field,words", BAD_CONFIGS, ids=[f"{i}-{b[1]}" for i, b in enumerate(BAD_CONFIGS)])
def test_invalid_config_is_422_naming_the_field(client, patch, field, words):
    r = client.post("/experiments", json=dict(OK, **patch))
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["field"] == field, body
    assert body["detail"].startswith(field), body
    if words:
        assert words in body["detail"], body


def test_malformed_json_and_wrong_body(client):
    r = client.post("/experiments", content=b'{"agents": 3,', headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["field"] == "body" and "JSON" in r.json()["detail"]
    r = client.post("/experiments", content=b"[1, 2]", headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["field"] == "body"
    r = client.post("/experiments", content=b"", headers={"content-type": "application/json"})
    assert r.status_code == 422


def test_valid_config_is_accepted_and_queued(client):
    r = client.post("/experiments", json=OK)
    assert r.status_code == 201
    e = r.json()
    assert e["status"] == "queued"
    assert client.get(f"/experiments/{e['id']}").json()["status"] == "queued"
    # a queued experiment may be stopped, then deleted
    assert client.post(f"/experiments/{e['id']}/stop").json()["status"] == "stopped"
    assert client.post(f"/experiments/{e['id']}/stop").status_code == 409
    assert client.delete(f"/experiments/{e['id']}").status_code == 204


def test_named_map_from_maps_dir(client):
    if not MAPS.is_dir():
        pytest.skip("no shared maps directory")
    r = client.post("/experiments", json=dict(OK, map="random-32-32-20"))
    assert r.status_code == 201, r.text
    client.post(f"/experiments/{r.json()['id']}/stop")


@pytest.mark.parametrize("method,path", [
    ("GET", "/experiments/e000000000000"), ("GET", "/experiments/nope/metrics"),
    ("GET", "/experiments/nope/recording"), ("GET", "/experiments/nope/plot.png"),
    ("GET", "/experiments/nope/stream"), ("GET", "/experiments/nope/state"), ("GET", "/experiments/nope/map"),
    ("POST", "/experiments/nope/stop"), ("DELETE", "/experiments/nope"),
    ("GET", "/experiments/..%2F..%2Fetc%2Fpasswd"), ("GET", "/experiments/%00"),
    ("GET", "/sweeps/nope"), ("GET", "/sweeps/nope/plot.png"), ("POST", "/sweeps/nope/stop"),
    ("DELETE", "/sweeps/nope"),
])
def test_unknown_ids_are_404(client, method, path):
    r = client.request(method, path)
    assert r.status_code == 404, (path, r.status_code, r.text)


def test_list_bad_query(client):
    assert client.get("/experiments", params={"status": "sleeping"}).json()["field"] == "status"
    assert client.get("/experiments", params={"limit": 0}).status_code == 422
    assert client.get("/experiments", params={"offset": -1}).status_code == 422


BAD_SWEEPS = [
    ({"grid": {}}, "grid"),
    ({"grid": {"nope": [1]}}, "grid.nope"),
    ({"grid": {"agents": []}}, "grid.agents"),
    ({"grid": {"agents": list(range(1, 41)), "seed": list(range(26))}}, "grid"),  # 1040 cells > 1000
    ({"grid": {"rch": [0.5, 2.0]}}, "grid.rch"),
    ({"grid": {"map": ["gen:random:16x16:0.1", "../secret"]}}, "grid.map"),
    ({"grid": {"seed": [0]}, "base": {"agents": 0}}, "base.agents"),
    ({"grid": {"seed": [0]}, "base": {"bogus": 1}}, "base.bogus"),
    ({"grid": {"seed": [0]}, "base": {"seed": 3}}, "grid.seed"),
    ({"grid": {"agents": [4, 100000]}, "base": {"map": "gen:empty:8x8"}}, "grid.agents"),
    ({"grid": {"seed": [0]}, "extra": 1}, "extra"),
]


@pytest.mark.parametrize("spec,field", BAD_SWEEPS, ids=[b[1] for b in BAD_SWEEPS])
def test_invalid_sweep_is_422(client, spec, field):
    r = client.post("/sweeps", json=spec)
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field and r.json()["detail"].startswith(field), r.json()


def test_sweep_cell_limit_message(client):
    r = client.post("/sweeps", json={"grid": {"agents": list(range(1, 41)), "seed": list(range(26))}})
    assert r.json()["detail"] == "grid: 1040 cells exceed the limit of 1000"


def test_token_required_everywhere(tmp_path):
    with ServerProcess(tmp_path / "runs", max_parallel=0, token="s3cret") as srv, \
            httpx.Client(base_url=srv.url, timeout=30) as c:
        assert c.post("/experiments", json=OK).status_code == 401
        assert c.post("/experiments", json=OK, headers={"Authorization": "Bearer wrong"}).status_code == 401
        r = c.post("/experiments", json=OK, headers={"Authorization": "Bearer s3cret"})
        assert r.status_code == 201
        eid = r.json()["id"]
        # reads need it too (the fast read path included), and so does the live stream
        assert c.get(f"/experiments/{eid}").status_code == 401
        assert c.get(f"/experiments/{eid}", headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert c.get(f"/experiments/{eid}", headers={"Authorization": "Bearer s3cret"}).status_code == 200
        assert c.get("/experiments").status_code == 401
        assert c.get(f"/experiments/{eid}/metrics").status_code == 401
        assert c.get(f"/experiments/{eid}/stream").status_code == 401
        assert c.get("/health").json() == {"ok": True, "schema_version": 1, "auth": True}
        assert c.post(f"/experiments/{eid}/stop").status_code == 401
        assert c.delete(f"/experiments/{eid}").status_code == 401
        assert c.post("/sweeps", json={"grid": {"seed": [0]}}).status_code == 401
        assert c.post(f"/experiments/{eid}/stop", headers={"Authorization": "Bearer s3cret"}).status_code == 200
        assert c.delete(f"/experiments/{eid}", headers={"Authorization": "Bearer s3cret"}).status_code == 204


def test_non_loopback_bind_requires_token():
    from services.control_plane.settings import Settings

    with pytest.raises(ValueError, match="requires an API token"):
        Settings(host="0.0.0.0", token=None).check()
    Settings(host="0.0.0.0", token="x").check()
    Settings(host="127.0.0.1").check()
    Settings(host="::1").check()


def test_second_control_plane_on_same_data_dir_is_refused(server):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "services.control_plane", "--port", "1", "--data-dir",
                        str(server.data_dir)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "another control plane" in r.stderr
