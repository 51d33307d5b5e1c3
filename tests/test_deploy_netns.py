"""Across hosts, emulated: the router, world and channel in a hub network namespace, edge
processes in two edge namespaces joined to the hub by veth pairs with link delay (netem, or the
user-space delay relay where the kernel has no sch_netem), TLS + access control on the bus.
Needs root and ``ip netns``; skipped with the reason otherwise. Every namespace and veth made
here is removed, also when a test fails."""
from __future__ import annotations

import subprocess
import sys
import textwrap
import time
from pathlib import Path

import psutil
import pytest

from deploy.netns import netns_support, run_across_namespaces
from services.runner.batch import run_batch
from services.runner.config import RunConfig
from tests.helpers import pids_gone

_WHY = netns_support()
pytestmark = [pytest.mark.timeout(180), pytest.mark.slow, pytest.mark.skipif(_WHY is not None, reason=f"needs network namespaces: {_WHY}")]




def _namespaces() -> str:
    return subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout


_OUTSIDER = textwrap.dedent("""
    import sys, zenoh
    from deploy.security import outsider_config
    try:
        zenoh.open(outsider_config(sys.argv[1], ca=sys.argv[2] if len(sys.argv) > 2 else None)).close()
        print("connected")
    except BaseException as e:
        print("refused", type(e).__name__)
""")


def test_run_across_namespaces_with_delay_tls_acl(tmp_path):
    seen = {}

    def on_topology(topo):
        seen["topo"] = topo
        seen["ns"] = list(topo.namespaces)

    def faults(launch, t):
        seen.setdefault("pids", launch.pids())
        if t == 3 and "outsider" not in seen:
            # A stranger on an edge host, without the run's client certificate, dials the router.
            topo = seen["topo"]
            ca = str(Path(launch.bus_config).parent / "certs" / "ca.pem")
            p = subprocess.run([*topo.prefix(topo.links[0].ns), sys.executable, "-c", _OUTSIDER,
                                launch.endpoint, ca], capture_output=True, text=True, timeout=30)
            seen["outsider"] = p.stdout.strip()
            seen["ns_pids"] = topo.pids()

    cfg = RunConfig(mode="service", agents=16, steps=20, seed=0, edge_processes=2, tpkt=0.1, lockstep=False)
    s = run_across_namespaces(cfg, delay_ms=10, jitter_ms=2, tls=True, edge_namespaces=2,
                              run_dir=tmp_path / "run", faults=faults, on_topology=on_topology)
    assert s["steps"] == 20 and s["tnct"] > 0
    d = s["deploy"]
    assert d["tls"] and d["endpoint"].startswith("tls/10.231.")
    assert d["topology"]["delay_method"] in ("netem", "relay") and len(d["topology"]["edges"]) == 2
    # The edge round trip crosses the delayed link twice (obs out, intent back): >= 2 x 10 ms - jitter.
    assert s["latency"]["step"]["p50"] >= 16.0
    assert seen["outsider"].startswith("refused"), seen["outsider"]
    # Processes ran in the namespaces (not the root one), and are all gone now, namespaces too.
    assert len(seen["ns_pids"]) >= 5  # router, world, channel, 2 edges (+ relays)
    time.sleep(0.2)
    assert pids_gone(seen["pids"]) and pids_gone(d["router_pids"]) and pids_gone(d["relay_pids"]) and pids_gone(seen["ns_pids"])
    left = _namespaces()
    assert not any(ns in left for ns in seen["ns"]), left


def test_lockstep_across_namespaces_reproduces_batch(tmp_path):
    cfg = dict(agents=16, steps=15, seed=3, edge_processes=3)
    b = run_batch(RunConfig(**cfg))
    s = run_across_namespaces(RunConfig(mode="service", lockstep=True, **cfg), delay_ms=5, tls=True,
                              edge_namespaces=2, run_dir=tmp_path / "run")
    assert s["steps"] == 15 and s["tnct"] == b["tnct"] and s["events"] == b["events"]


def test_router_restart_across_namespaces(tmp_path):
    cfg = RunConfig(mode="service", agents=16, steps=50, seed=1, edge_processes=2, tpkt=0.1)
    s = run_across_namespaces(cfg, delay_ms=5, tls=True, edge_namespaces=2, run_dir=tmp_path / "run",
                              router_restart_at=6, restart_down_s=0.5)
    assert s["steps"] == 50 and s["tnct"] > 0
    (note,) = s["deploy"]["router_restarts"]
    assert note["event"] == "restart"
    events = {(f["process"], f["event"]) for f in s["faults"]}
    assert {("edge/0", "leave"), ("edge/0", "join"), ("edge/1", "leave"), ("edge/1", "join")} <= events
    assert any("router restarted" in n for n in s["notes"])


def test_topology_is_torn_down_on_failure():
    from deploy.netns import Topology

    names = []
    with pytest.raises(RuntimeError, match="boom"):
        with Topology(edges=2, delay_ms=5) as topo:
            names = list(topo.namespaces)
            assert all(ns in _namespaces() for ns in names)
            raise RuntimeError("boom")
    assert names and not any(ns in _namespaces() for ns in names)
    out = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
    assert f"c{topo.tag}r" not in out
