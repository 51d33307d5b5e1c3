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
