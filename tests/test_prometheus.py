"""Prometheus metrics: a real Prometheus server (Debian's ``prometheus``) scrapes a live service run
and its counters equal the run summary's counts exactly; the control plane's ``/metrics``."""
from __future__ import annotations

import json
import shutil
import socket
import subprocess
import time
import urllib.parse
import urllib.request

import pytest

from services.runner.config import RunConfig
from services.runner.service import run_service
from tests.helpers import pids_gone

PROMETHEUS = shutil.which("prometheus")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _query(base: str, expr: str) -> dict[tuple, float]:
    """An instant query; a bare selector reads the last scraped value (the endpoint has gone by now,
    and Prometheus marks a vanished target's series stale: an instant selector would find nothing)."""
    if expr.startswith("cdc_"):
        expr = f"last_over_time({expr}[1h])"
    url = f"{base}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    with urllib.request.urlopen(url, timeout=10) as r:
        body = json.load(r)
    assert body["status"] == "success", body
    return {tuple(sorted((k, v) for k, v in row["metric"].items() if k not in ("instance", "job", "__name__"))):
            float(row["value"][1]) for row in body["data"]["result"]}


def _one(base: str, expr: str) -> float:
    rows = _query(base, expr)
    assert len(rows) == 1, (expr, rows)
    return next(iter(rows.values()))


@pytest.mark.slow
@pytest.mark.timeout(400)
@pytest.mark.skipif(PROMETHEUS is None, reason="needs Debian's prometheus package (make setup installs it)")
def test_prometheus_scrape_equals_the_run_summary(tmp_path):
    from services.bus.session import client

    metrics_port, prom_port = _free_port(), _free_port()
    (tmp_path / "prometheus.yml").write_text(
        "global:\n  scrape_interval: 1s\n  scrape_timeout: 900ms\n"
        "scrape_configs:\n  - job_name: cdc\n    static_configs:\n"
        f"      - targets: ['127.0.0.1:{metrics_port}']\n")
    prom = subprocess.Popen([PROMETHEUS, f"--config.file={tmp_path / 'prometheus.yml'}",
                             f"--storage.tsdb.path={tmp_path / 'tsdb'}",
                             f"--web.listen-address=127.0.0.1:{prom_port}"],
                            stdout=open(tmp_path / "prometheus.log", "wb"), stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{prom_port}"
    garbage = 3

    held: list[int] = []
    sent: list[int] = []

    def faults(launch, t):  # a few undecodable messages for the world: bad messages counted exactly
        if t >= 5 and not sent:
            sent.append(t)
            s = client(launch.endpoint)
            for _ in range(garbage):
                s.put(launch.keys.intent(0), b"\x00garbage\xff")
            s.close()
        if t >= 100 and not held:  # mid-run, hold the launcher until Prometheus has scraped every process's
            # memory once. The run is timed (T_pkt = 100 ms: the world lives 20 s), not lockstep: a lockstep
            # world ran all its steps within a few scrape intervals and exited while the launcher was still
            # draining step 100, so its memory was never scraped (t may skip 100: the launcher calls this
            # with every step it drained, in order)
            held.append(t)
            sel = f'{{run_id="{launch.run_id}"}}'
            until = time.monotonic() + 45  # a loaded host's scrapes can time out (900 ms) several in a row
            while len(_query(base, f"cdc_process_resident_memory_bytes{sel}")) < 6 and time.monotonic() < until:
                time.sleep(0.2)

    try:
        deadline = time.monotonic() + 60
        while True:  # Prometheus is ready
            try:
                with urllib.request.urlopen(f"{base}/-/ready", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            assert prom.poll() is None and time.monotonic() < deadline, (tmp_path / "prometheus.log").read_text()
            time.sleep(0.2)
        cfg = RunConfig(mode="service", agents=16, steps=200, seed=7, edge_processes=2, controller="pibt",
                        rch=0.5, tpkt=0.1)
        s = run_service(cfg, run_dir=tmp_path / "svc", faults=faults, metrics_port=metrics_port,
                        metrics_linger_s=30.0)
        assert not (tmp_path / "svc" / "metrics.json").exists()  # (it named the endpoint while it served)
        # the launcher served until a scrape of the final values: Prometheus has them
        rid = s["run_id"]
        sel = f'{{run_id="{rid}"}}'
        deadline = time.monotonic() + 10
        while _query(base, f"cdc_run_finished{sel}") != {(("run_id", rid),): 1.0}:
            assert time.monotonic() < deadline, "the final scrape never reached Prometheus"
            time.sleep(0.3)
        assert s["steps"] == 200 and s["packets"]["attempted"] > 0
        assert _one(base, f"cdc_steps_total{sel}") == s["steps"]
        assert _one(base, f"cdc_tasks_completed_total{sel}") == s["tnct"] > 0
        assert _one(base, f"cdc_step_duration_seconds_count{sel}") == s["steps"]
        assert _one(base, f"cdc_packets_attempted_total{sel}") == s["packets"]["attempted"]
        assert _one(base, f"cdc_packets_delivered_total{sel}") == s["packets"]["delivered"]
        lost = _query(base, f"cdc_packets_lost_total{sel}")
        assert lost == {(("cause", "fbl"), ("run_id", rid)): s["packets"]["lost_fbl"],
                        (("cause", "deadline"), ("run_id", rid)): s["packets"]["lost_deadline"]}
        assert _one(base, f"cdc_deadline_misses_total{sel}") == s["deadline_misses"]
        assert _one(base, f"cdc_missing_intents_total{sel}") == s["deadline_breakdown"]["missing_intents"]
        bad = _query(base, f"cdc_bad_messages_total{sel}")
        assert {dict(k)["process"]: v for k, v in bad.items()} == s["bad_messages"]
        assert s["bad_messages"]["world"] == garbage
        # every process's resident memory was scraped while the run went on
        rss = _query(base, f"max_over_time(cdc_process_resident_memory_bytes{sel}[10m])")
        assert {dict(k)["process"] for k in rss} == {"launcher", "world", "channel", "cloud", "edge/0", "edge/1"}
        assert all(v > 10e6 for v in rss.values())
        # the endpoint is gone after the run
        with pytest.raises(OSError):
            urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=2)
    finally:
        prom.terminate()
        try:
            prom.wait(timeout=20)
        except subprocess.TimeoutExpired:
            prom.kill()
            prom.wait(timeout=10)
    assert pids_gone([prom.pid])


def _families(text: str) -> dict:
    from prometheus_client.parser import text_string_to_metric_families

    return {f.name: f for f in text_string_to_metric_families(text)}


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_control_plane_metrics_relay_a_running_service_experiment(tmp_path):
    import httpx

    from services.control_plane.serverproc import ServerProcess

    srv = ServerProcess(tmp_path / "runs", max_parallel=1, token="s3cret").start()
    try:
        with httpx.Client(base_url=srv.url, timeout=30, headers={"Authorization": "Bearer s3cret"}) as c:
            assert httpx.get(f"{srv.url}/metrics").status_code == 401  # behind the token like every read
            fam = _families(c.get("/metrics").text)
            assert fam["cdc_experiments"].samples and fam["process_resident_memory_bytes"].samples[0].value > 10e6
            cfg = {"map": "gen:random:16x16:0.1:seed=2", "agents": 8, "steps": 80, "seed": 1, "mode": "service",
                   "tpkt": 0.1, "controller": "pibt", "edge_processes": 2}
            r = c.post("/experiments", json=cfg)
            assert r.status_code == 201, r.text
            eid = r.json()["id"]
            deadline = time.monotonic() + 120
            seen = None
            while time.monotonic() < deadline:
                fam = _families(c.get("/metrics").text)
                steps = [s for s in fam.get("cdc_steps", Metric0).samples
                         if s.name == "cdc_steps_total" and s.labels.get("experiment") == eid]
                if steps and steps[0].value > 0:
                    seen = fam
                    break
                time.sleep(0.3)
            assert seen is not None, "the running experiment's metrics never appeared in /metrics"
            procs = {s.labels["process"] for s in seen["cdc_process_resident_memory_bytes"].samples
                     if s.labels["experiment"] == eid}
            assert procs >= {"launcher", "world", "channel", "cloud", "edge/0", "edge/1"}
            targets = c.get("/metrics/targets").json()
            assert [t["labels"] for t in targets] == [{"experiment": eid}]
            assert targets[0]["targets"][0].startswith("127.0.0.1:")
            running = {s.labels["status"]: s.value for s in seen["cdc_experiments"].samples}
            assert running["running"] == 1
            deadline = time.monotonic() + 120
            while c.get(f"/experiments/{eid}").json()["status"] not in ("completed", "failed", "stopped"):
                assert time.monotonic() < deadline
                time.sleep(0.3)
            assert c.get(f"/experiments/{eid}").json()["status"] == "completed"
            fam = _families(c.get("/metrics").text)
            status = {s.labels["status"]: s.value for s in fam["cdc_experiments"].samples}
            assert status["completed"] == 1 and status["running"] == 0
            assert "cdc_steps" not in fam and c.get("/metrics/targets").json() == []  # the run's endpoint is gone
    finally:
        srv.stop()


class Metric0:
    samples: list = []


@pytest.mark.parametrize("argv, field", [(["--metrics-port", "9"], "--metrics-port"),
                                         (["--mode", "service", "--metrics-port", "70000"], "--metrics-port"),
                                         (["--mode", "service", "--metrics-port", "0", "--metrics-linger", "-1"],
                                          "--metrics-linger")])
def test_cli_metrics_flags_bad_input(argv, field, capsys):
    from services.cli import main

    assert main(["run", "--agents", "4", "--steps", "2", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"cdc: error: {field}:") and "\n" not in err


def test_metrics_port_in_use_is_a_one_line_error(tmp_path):
    from services.runner.prometheus import RunMetrics

    class Launch:
        run_id, run_dir, procs = "r1", tmp_path, {}

    m = RunMetrics(Launch(), 0)
    try:
        with pytest.raises(ValueError, match=rf"^metrics_port: cannot listen on 127.0.0.1:{m.port} "):
            RunMetrics(Launch(), m.port)
        with pytest.raises(ValueError, match="^metrics_host: 0.0.0.0 is not a loopback address"):
            RunMetrics(Launch(), 0, host="0.0.0.0")
        with urllib.request.urlopen(f"http://{m.address}/metrics", timeout=5) as r:
            text = r.read().decode()
        assert 'cdc_process_up{process="launcher",run_id="r1"} 1.0' in text
        assert 'cdc_packets_lost_total{cause="deadline",run_id="r1"} 0.0' in text
    finally:
        m.close()
    assert not (tmp_path / "metrics.json").exists()


def test_the_final_counters_equal_the_summary_when_ul_packets_came_after_their_step(tmp_path):
    """UL packets that reach the channel after their step's counts went out (the last step's, at
    quit, are in its final report only) are attempts lost to the deadline: the run's finished
    counters equal the summary's packets whatever the per-step counts missed (the CI failure:
    attempted 1,128 scraped against 1,147 in the summary)."""
    from services.runner.prometheus import RunMetrics

    class Launch:
        run_id, run_dir, procs = "r2", tmp_path, {}

    m = RunMetrics(Launch(), 0)
    try:
        m.on_channel_counts({"attempted": 10, "delivered": 7, "lost_fbl": 2, "lost_deadline": 1})
        m.on_summary({"packets": {"attempted": 13, "delivered": 7, "lost_fbl": 2, "lost_deadline": 4},
                      "deadline_misses": 1})
        with urllib.request.urlopen(f"http://{m.address}/metrics", timeout=5) as r:
            text = r.read().decode()
    finally:
        m.close()
    for line in ('cdc_packets_attempted_total{run_id="r2"} 13.0', 'cdc_packets_delivered_total{run_id="r2"} 7.0',
                 'cdc_packets_lost_total{cause="fbl",run_id="r2"} 2.0',
                 'cdc_packets_lost_total{cause="deadline",run_id="r2"} 4.0', 'cdc_run_finished{run_id="r2"} 1.0'):
        assert line in text, line
