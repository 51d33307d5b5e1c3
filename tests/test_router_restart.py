"""Router restart: a standalone ``cdc router`` is SIGKILLed mid-run and started again on the same
endpoint; every process (zenoh clients) reconnects by itself and the run completes. The outage
shows in the world's ``faults`` (every process leaves and rejoins), in the missing intents, and
as a ``/faults`` note in the recording."""
from __future__ import annotations

import time

import psutil
import pytest

from deploy.router_proc import RouterProcess, router_restart
from deploy.security import plain_client_profile
from services.bus.session import free_port
from services.recorder.mcap_writer import read_json
from services.runner.config import RunConfig
from services.runner.service import run_service
from tests.helpers import pids_gone

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]




def test_router_restart_mid_run_processes_reconnect(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = RouterProcess(endpoint, log=tmp_path / "router.log")
    router.start()
    seen = {}
    hook = router_restart(router, at_step=6, down_s=0.5)

    def faults(launch, t):
        seen.setdefault("pids", launch.pids())
        hook(launch, t)

    cfg = RunConfig(mode="service", agents=16, steps=50, seed=1, edge_processes=2, tpkt=0.1)
    try:
        s = run_service(cfg, run_dir=tmp_path / "svc", endpoint=endpoint,
                        bus_config=str(plain_client_profile(tmp_path)), faults=faults)
    finally:
        router.stop()
    assert s["steps"] == 50 and s["tnct"] > 0
    (note,) = hook.notes
    assert note["event"] == "restart" and note["old_pid"] != note["new_pid"]
    assert note["launcher_reconnect_s"] is not None  # the launcher's own session came back
    assert router.starts == 2
    # The world saw every other process leave and come back (its own session reconnected too).
    events = {(f["process"], f["event"]) for f in s["faults"]}
    for name in ("edge/0", "edge/1", "channel"):
        assert (name, "leave") in events and (name, "join") in events, (name, s["faults"])
    leave_t = min(f["t"] for f in s["faults"] if f["event"] == "leave")
    join_t = max(f["t"] for f in s["faults"] if f["event"] == "join")
    assert 6 <= leave_t <= join_t < 50
    # Intents were missing during the outage, and the agents moved again after it.
    assert s["deadline_breakdown"]["missing_intents"] > 0
    assert sum(r["moved"] for r in s["series"] if r["t"] > join_t + 2) > 0
    # The recording carries the fault note and world states from after the restart.
    recorded = read_json(s["recording"], "/faults")
    assert any(r.get("process") == "router" and r.get("event") == "restart" for r in recorded)
    states = read_json(s["recording"], "/world/state")
    assert max(st["t"] for st in states) == 50
    time.sleep(0.2)
    assert pids_gone(seen["pids"]) and pids_gone(router.pids)
