"""The channel's step loop with the bus replaced by a fake node: what it counts for UL batches
that come after its UL window closed."""
from __future__ import annotations

import time

import numpy as np
import pytest

from services.bus.keys import Keys
from services.bus.schemas import Kind
from services.bus.timing import StepTiming
from services.runner.batch import build_world
from services.runner.config import RunConfig

pytestmark = pytest.mark.timeout(120)


class FakeChannelNode:
    def __init__(self, alive):
        self.keys = Keys("unit")
        self._alive = set(alive)
        self.sent: list[tuple[str, dict]] = []
        self.bad_messages = 0

    def subscribe(self, key):
        pass

    def watch_alive(self):
        pass

    def declare(self, *keys):
        pass

    def announce(self, name=None):
        pass

    def alive(self):
        return set(self._alive)

    def get(self, timeout):
        return None

    def publish(self, key, kind, **fields):
        self.sent.append((kind, fields))


def test_a_ul_batch_after_the_ul_window_counts_as_attempts_lost_to_the_deadline():
    from channel_emulator.process import ChannelLoop

    cfg = RunConfig(mode="service", map="gen:random:16x16:0.1:seed=2", agents=8, steps=1, seed=1, edge_processes=2,
                    controller="pibt", rch=1.0, channel="ideal").validate()
    grid, env = build_world(cfg)
    node = FakeChannelNode({"edge/0", "edge/1"})  # no cloud: the DL stage is skipped
    loop = ChannelLoop(node, cfg, grid, StepTiming(tpkt=0.1))
    now = time.time_ns()
    t0 = now - int(0.05e9)  # 50 ms into the step: the UL window (30 ms) has closed
    loop.inbox.put(Kind.STATE, 0, ({"t": 0, "t0": t0, "pos": env.pos.copy()}, now))
    t, t0, want = loop._state()
    grants = [f for k, f in node.sent if k == Kind.GRANTS][0]
    ul_ids = [int(a) for a in grants["ul_ids"]]
    assert want == {0, 1} and len(ul_ids) == 8
    delivered, answer = loop._uplink(t, t0, want)  # nothing came in the window
    assert delivered == {}
    # Edge 1's batch comes while the channel waits on the cloud: after its window.
    late_ids = [a for a in ul_ids if a >= 4]
    batch = {"k": Kind.ULB, "t": 0, "edge": 1, "packets": {a: bytes(40) for a in late_ids}, "sent_ns": now}
    loop.inbox.put(Kind.ULB, 0, (batch, time.time_ns()))
    dl, scores = loop._cloud(t, t0, delivered, answer)
    loop._downlink(t, want, dl, scores)
    counts = [f for k, f in node.sent if k == Kind.METRICS][-1]["counts"]
    assert counts["attempted"] == counts["lost_deadline"] == len(late_ids) == 4
    assert counts["delivered"] == counts["lost_fbl"] == 0
    ul = loop.core.link_totals()["ul"]
    assert ul["attempted"] == ul["lost_deadline"] == 4 and ul["bits"] == 4 * 8 * 40
    assert loop.stats["ul_late_steps"] == 1 and set(loop.stats["late_steps"]) == {0}
    _, outcomes = loop.core.step_record()
    assert outcomes["ul_lost_deadline"] == late_ids


def test_late_counts_travel_per_step_and_stand_without_the_final_report():
    """The channel's late counters go out with every step's metrics; a launcher that never gets
    the channel's final report (sent once, at quit) rebuilds the same counters and late steps
    from them (services.runner.service.channel_stats_from_steps)."""
    from collections import deque
    from types import SimpleNamespace

    from channel_emulator.process import LATE_COUNTERS, ChannelLoop
    from services.runner.service import _drain, channel_stats_from_steps

    cfg = RunConfig(mode="service", map="gen:random:16x16:0.1:seed=2", agents=8, steps=2, seed=1, edge_processes=2,
                    controller="pibt", rch=1.0, channel="ideal").validate()
    grid, env = build_world(cfg)
    node = FakeChannelNode({"edge/0", "edge/1"})
    loop = ChannelLoop(node, cfg, grid, StepTiming(tpkt=0.1))
    for step, into_step_s in ((0, 0.05), (1, 0.0)):  # step 0: state after the UL deadline; step 1: on time
        now = time.time_ns()
        loop.inbox.put(Kind.STATE, step, ({"t": step, "t0": now - int(into_step_s * 1e9), "pos": env.pos.copy()},
                                          now))
        t, t0, want = loop._state()
        if step == 1:  # both edges send in time
            for e in (0, 1):
                loop.inbox.put(Kind.ULB, 1, ({"k": Kind.ULB, "t": 1, "edge": e, "packets": {}, "sent_ns": now},
                                             time.time_ns()))
        delivered, answer = loop._uplink(t, t0, want)
        dl, scores = loop._cloud(t, t0, delivered, answer)
        loop._downlink(t, want, dl, scores)
        if step == 0:  # edge 0's UL batch of step 0 after its DLs went out: 2 attempts lost to the deadline
            loop._ul_after_step(0, {"edge": 0, "packets": {0: b"\x01", 1: b"\x02"}, "sent_ns": now}, time.time_ns())
    assert loop.stats["ul_after_step"] == 2 and loop.stats["exchanges"]["lost_deadline"] >= 2
    steps = [f for k, f in node.sent if k == Kind.METRICS]
    assert [m["late"]["late_step"] for m in steps] == [True, False]
    assert steps[0]["late"]["grants_late_steps"] == 1 and steps[1]["late"]["grants_late_steps"] == 0
    assert [m["late"]["ul_after_step"] for m in steps] == [0, 2]  # with the next step's metrics
    for k in LATE_COUNTERS:
        assert sum(m["late"][k] for m in steps) == loop.stats[k], k
    # The launcher's side: the per-step messages drained, no final report among them
    items = deque(("metrics", {"source": "channel", **m}, 0, "m") for m in steps)
    fed: dict = {}  # what the Prometheus counters were fed (services.runner.prometheus.RunMetrics)
    metrics = SimpleNamespace(on_channel_counts=lambda c: [fed.__setitem__(k, fed.get(k, 0) + v) for k, v in c.items()],
                              on_world_step=lambda msg: None, queues=lambda inbox, pending: None)
    launch = SimpleNamespace(metrics=metrics, node=SimpleNamespace(get=lambda timeout: items.popleft() if items else None,
                                                                   inbox=SimpleNamespace(qsize=lambda: 0)))
    finals: dict = {}
    _drain(launch, finals, None, None, None, 0.0)
    got = channel_stats_from_steps(finals)
    assert "channel" not in finals
    assert {k: got[k] for k in LATE_COUNTERS} == {k: loop.stats[k] for k in LATE_COUNTERS}
    assert got["late_steps"] == sorted(set(loop.stats["late_steps"])) == [0]
    assert {k: got["exchanges"][k] for k in loop.stats["exchanges"]} == loop.stats["exchanges"]  # the packet counts
    assert {k: fed[k] for k in loop.stats["exchanges"]} == loop.stats["exchanges"]  # and the live counters


class TimedNode(FakeChannelNode):
    """A fake node whose queue releases each item at a given wall time."""

    def __init__(self, alive, timed):
        super().__init__(alive)
        self.timed = sorted(timed, key=lambda x: x[0])

    def get(self, timeout):
        if self.timed and time.time_ns() >= self.timed[0][0]:
            at, item = self.timed.pop(0)
            return item
        time.sleep(timeout)
        return None


@pytest.mark.parametrize("share", [0.5, 0.0])
def test_under_dilation_a_ul_batch_in_the_grace_is_judged_on_the_emulated_clock(share, monkeypatch):
    """K = 20, T_pkt 0.1 s: the UL's wall deadline is 600 ms after t0, the cloud's 1.2 s. Edge 1's
    batch (on time on the emulated clock: sent at emulated 20 ms) is received 700 ms after t0,
    its edge descheduled on a shared host. The channel gives a missing batch half the cloud's
    wall window (UL_GRACE_SHARE): the batch counts as on time (ul_in_grace), as on a host with a
    core per process. Without the grace (share 0) it is lost and a dilation miss."""
    from channel_emulator import process as channel_process
    from channel_emulator.process import ChannelLoop

    monkeypatch.setattr(channel_process, "UL_GRACE_SHARE", share)
    cfg = RunConfig(mode="service", map="gen:random:16x16:0.1:seed=2", agents=8, steps=1, seed=1, edge_processes=2,
                    controller="pibt", rch=1.0, channel="ideal").validate()
    grid, env = build_world(cfg)
    now = time.time_ns()
    t0 = now - int(0.62e9)
    node = TimedNode({"edge/0", "edge/1", "cloud"}, [])  # a cloud that never answers: the channel waits
    loop = ChannelLoop(node, cfg, grid, StepTiming(tpkt=0.1, dilation=20.0))
    loop.inbox.put(Kind.STATE, 0, ({"t": 0, "t0": t0, "pos": env.pos.copy()}, t0))
    t, t0, want = loop._state()
    ul_ids = [int(a) for a in [f for k, f in node.sent if k == Kind.GRANTS][0]["ul_ids"]]
    assert want == {0, 1}

    def batch(edge, sent_ns):
        ids = [a for a in ul_ids if (a >= 4) == (edge == 1)]
        return {"k": Kind.ULB, "t": 0, "edge": edge, "packets": {a: bytes(40) for a in ids}, "emu_s": 0.02,
                "sent_ns": sent_ns}

    loop.inbox.put(Kind.ULB, 0, (batch(0, t0 + int(0.4e9)), t0 + int(0.4e9)))  # in its wall window
    at = t0 + int(0.70e9)
    node.timed = [(at, (Kind.ULB, batch(1, at), at, "ulb"))]
    delivered, answer = loop._uplink(t, t0, want)
    dl, scores = loop._cloud(t, t0, delivered, answer)
    loop._downlink(t, want, dl, scores)
    _, outcomes = loop.core.step_record()
    late_ids = [a for a in ul_ids if a >= 4]
    assert loop.stats["ul_in_grace"] == (1 if share else 0)
    if share:
        assert sorted(delivered) == ul_ids and outcomes["ul_lost_deadline"] == []
        assert loop.stats["dilation_misses"] == 0 and loop.stats["ul_late_steps"] == 0
    else:  # it came while the channel waited on the cloud: lost to the deadline, and K was too small
        assert sorted(delivered) == [a for a in ul_ids if a < 4]
        assert outcomes["ul_lost_deadline"] == late_ids
        assert loop.stats["dilation_misses"] == 1 and loop.stats["ul_late_steps"] == 1
