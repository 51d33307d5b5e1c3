"""Service mode: real OS processes over a real Zenoh router on loopback.

Bounded: small fleets, tens of steps, every run with a wall-clock timeout.
"""
from __future__ import annotations

import os
import time

import numpy as np
import psutil
import pytest

from services.recorder.mcap_writer import read_json
from services.runner.batch import run_batch
from services.runner.config import RunConfig
from services.runner.controllers import CONTROLLERS
from services.runner.service import run_service
from tests.helpers import pids_gone

pytestmark = pytest.mark.timeout(240)




def test_lockstep_reproduces_batch_local(tmp_path):
    cfg = dict(agents=24, steps=25, seed=3, edge_processes=3)
    b = run_batch(RunConfig(**cfg))
    s = run_service(RunConfig(mode="service", lockstep=True, **cfg), run_dir=tmp_path / "svc")
    assert s["tnct"] == b["tnct"] > 0
    assert s["events"] == b["events"]
    assert s["steps"] == b["steps"] == 25
    # Completions recorded on /world/state match the summary.
    states = read_json(s["recording"], "/world/state")
    assert states[-1]["completed"] == s["tnct"]
    assert len(read_json(s["recording"], "/world/map")) == 1


# Every cloud controller of the registry. ODrM*'s wall-clock budget (the only clock a cloud
# controller reads) is set far above what this instance needs, so it is deterministic too.
CLOUD_CONTROLLERS = sorted(c for c, spec in CONTROLLERS.items() if spec.cloud is not None)


def test_every_cloud_controller_is_checked():
    assert {"odrm-astar", "pibt", "reserve-astar"} <= set(CLOUD_CONTROLLERS)


@pytest.mark.parametrize("controller", CLOUD_CONTROLLERS)
def test_lockstep_reproduces_batch_with_cloud(tmp_path, controller):
    cfg = dict(agents=24, steps=20, seed=5, edge_processes=2, controller=controller, rch=0.5, tau_ms=2000.0)
    b = run_batch(RunConfig(**cfg))
    assert b.get("cloud", {}).get("odrm", {}).get("timeouts", 0) == 0  # the budget never cut a plan short
    s = run_service(RunConfig(mode="service", lockstep=True, **cfg), run_dir=tmp_path / "svc")
    assert s["tnct"] == b["tnct"]
    assert s["events"] == b["events"]
    for k in ("attempted", "delivered", "lost_fbl"):
        assert s["packets"][k] == b["packets"][k], k
    assert s["packets"]["attempted"] > 0
    assert s["packets"]["lost_deadline"] == 0
    grants = read_json(s["recording"], "/mac/grants")
    assert len(grants) == 20


def test_clean_shutdown_and_edge_fault(tmp_path):
    seen = {}

    def faults(launch, t):
        seen.setdefault("pids", launch.pids())
        if t == 4 and "killed" not in seen:
            seen["killed"] = launch.procs["edge/1"].pid
            launch.kill("edge/1")
        if t == 12 and "restarted" not in seen:
            seen["restarted"] = True
            launch.start_edge(1)
            seen["pids2"] = launch.pids()

    cfg = RunConfig(mode="service", agents=16, steps=40, seed=1, edge_processes=2, tpkt=0.06)
    s = run_service(cfg, run_dir=tmp_path / "svc", faults=faults)
    assert s["steps"] == 40
    assert s["tnct"] > 0
    events = [(f["process"], f["event"]) for f in s["faults"]]
    assert ("edge/1", "leave") in events
    assert ("edge/1", "join") in events
    recorded = [(f["process"], f["event"]) for f in read_json(s["recording"], "/faults")]
    assert ("edge/1", "leave") in recorded and ("edge/1", "join") in recorded
    # The frozen agents' intents were missing while edge/1 was down, and only then.
    missing = s["deadline_breakdown"]["missing_intents"]
    assert 8 * 5 <= missing < 8 * 40
    assert s["deadline_misses"] >= 5
    # Every child process is gone (reaped by PID).
    time.sleep(0.2)
    assert pids_gone(seen["pids"]) and pids_gone(seen["pids2"])
    # Agents of edge/1 (ids 8..15) stood still while it was down.
    states = read_json(s["recording"], "/world/state")
    by_t = {st["t"]: st for st in states}
    frozen = [by_t[t]["positions"][8:16] for t in range(8, 12) if t in by_t]
    assert len(frozen) >= 2 and all(f == frozen[0] for f in frozen)


def test_malformed_messages_are_counted_not_fatal(tmp_path):
    from services.bus.session import client

    def faults(launch, t):
        if t == 3:
            s = client(launch.endpoint)
            for key in (launch.keys.intent(0), launch.keys.obs(0), launch.keys.control):
                s.put(key, b"\x00garbage\xff")
            s.put(launch.keys.intent(0), b"\x82\xa1v\x63\xa1k\xa6intent")  # wrong version
            big = b"\x00" * (17 * 2**20)
            s.put(launch.keys.intent(0), big)  # oversized
            s.close()

    cfg = RunConfig(mode="service", agents=8, steps=15, seed=2, edge_processes=1, lockstep=True)
    out = run_service(cfg, run_dir=tmp_path / "svc", faults=faults)
    assert out["steps"] == 15
    assert out["bad_messages"]["world"] >= 3
    b = run_batch(RunConfig(agents=8, steps=15, seed=2))
    assert out["tnct"] == b["tnct"]  # garbage changed nothing


@pytest.mark.skipif("reserve-astar" not in CONTROLLERS, reason="needs a cloud controller")
def test_cloud_fault_falls_back_to_local_and_resumes(tmp_path):
    seen = {}

    def faults(launch, t):
        if t == 5 and "killed" not in seen:
            seen["killed"] = True
            launch.kill("cloud")
        if t == 14 and "restarted" not in seen:
            seen["restarted"] = True
            launch.start_cloud()

    # 66 steps after the restart (5.3 s at T_pkt 80 ms): a cold cloud start (numba's cached kernels,
    # the bus session) takes about 1 s on an idle 2-core machine and several on a loaded one.
    cfg = RunConfig(mode="service", agents=16, steps=80, seed=4, edge_processes=2, tpkt=0.08,
                    controller="reserve-astar", rch=1.0, channel="ideal")
    s = run_service(cfg, run_dir=tmp_path / "svc", faults=faults)
    assert s["steps"] == 80
    events = [(f["process"], f["event"]) for f in s["faults"]]
    assert ("cloud", "leave") in events and ("cloud", "join") in events
    conn = {r["t"]: r["connected"] for r in s["series"]}
    assert all(conn[t] == 0 for t in range(8, 13))  # cloud down: local control only
    assert any(conn[t] > 0 for t in range(25, 80))  # DL resumed after the restart
    moved_while_down = sum(r["moved"] for r in s["series"] if 8 <= r["t"] < 13)
    assert moved_while_down > 0
    assert s["packets"]["lost_deadline"] > 0


@pytest.mark.slow
def test_short_soak_64_edge_processes(tmp_path):
    """The bounded soak of the suite: 64 edge processes x 100 steps at T_pkt = 100 ms. The long
    soak (N=256, 1,000 steps) is `cdc bench service`."""
    pids = {}

    def grab(launch, t):
        pids.setdefault("all", launch.pids())

    # At K = 1 the scale model predicts this fan-out overloads a 2-core host (57 ms against a 30 ms UL
    # window): the misses would measure the host. Auto dilation stretches the windows to fit it.
    cfg = RunConfig(mode="service", map="gen:random:64x64:0.2:seed=1", agents=128, steps=100, seed=0,
                    edge_processes=64, tpkt=0.1, time_dilation="auto")
    s = run_service(cfg, run_dir=tmp_path / "soak", faults=grab)
    assert s["steps"] == 100 and s["tnct"] > 0
    assert s["timing"]["dilation"] > 1, s["timing"]
    assert sum(s["bad_messages"].values()) == 0
    assert s["messages"]["unaccounted"] == 0, s["messages"]  # late, maybe; lost, never
    # A functional bound for a shared CI box (5 of 100 steps); `cdc bench service` measures the 99 % target.
    assert s["deadline_misses"] <= 5, (s["deadline_breakdown"], s["timing"])
    time.sleep(0.3)
    assert len(pids["all"]) == 66 and pids_gone(pids["all"])
