"""The world's intent accounting, on its real step loop with the bus replaced by a fake node:
every intent an edge sends is counted on time or late, the final step's included."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from services.bus import schemas
from services.bus.keys import Keys
from services.bus.timing import StepTiming
from services.runner.config import RunConfig

pytestmark = pytest.mark.timeout(120)


class FakeWorldNode:
    """One fake edge process (edge 0) that answers each step's observations after
    ``delay_s(t)`` seconds, on a timer thread (as zenoh's callback thread would)."""

    def __init__(self, delay_s):
        self.keys = Keys("unit")
        self.delay_s = delay_s
        self.handler = None
        self.sent_intents = 0
        self.bad_messages = self.handler_errors = 0
        self.last_error = None
        self.timers: list[threading.Timer] = []

    def subscribe_callback(self, key, handler):
        self.handler = handler

    def subscribe(self, key):
        pass

    def watch_alive(self):
        pass

    def declare(self, *keys):
        pass

    def announce(self, name=None):
        pass

    def alive(self):
        return {"edge/0", "world"}

    def alive_events(self):
        return []

    def get(self, timeout):
        return None

    def publish(self, key, kind, **fields):
        pass

    def publish_raw(self, key, data):
        if key != self.keys.obs(0):
            return
        obs = schemas.decode(data, schemas.Kind.OBS)["obs"]
        intent = {"k": schemas.Kind.INTENT, "t": obs.t, "edge": 0, "ids": np.asarray(obs.agent_ids, np.int64),
                  "actions": np.zeros(obs.n, np.int64), "dl_ok": np.zeros(0, np.int64), "compute_s": 0.0}
        self.sent_intents += 1
        timer = threading.Timer(self.delay_s(obs.t), lambda: self.handler(schemas.Kind.INTENT, intent, time.time_ns()))
        timer.start()
        self.timers.append(timer)


def _world(node, steps, tpkt):
    from services.world.process import WorldLoop

    cfg = RunConfig(mode="service", map="gen:random:16x16:0.1:seed=2", agents=4, steps=steps, seed=1,
                    edge_processes=1, tpkt=tpkt).validate()
    return WorldLoop(node, cfg, StepTiming(tpkt=tpkt))


def test_a_late_intent_of_the_final_step_is_counted_late_not_lost():
    tpkt, steps = 0.05, 3
    # On time (5 ms) in every step but the last, whose intent comes 1.5 T_pkt after its start.
    node = FakeWorldNode(lambda t: 1.5 * tpkt if t == steps - 1 else 0.005)
    loop = _world(node, steps, tpkt)
    summary = loop.run(time.time_ns() + int(0.05e9))
    w = summary["world"]
    assert node.sent_intents == steps
    assert w["intents_on_time"] == steps - 1 and w["late_intents"] == 1  # every intent sent is accounted for
    assert w["missing_intents"] == 4  # the final step still ran without it: its 4 agents stayed


def test_a_final_step_on_time_adds_no_wait():
    tpkt, steps = 0.05, 3
    node = FakeWorldNode(lambda t: 0.005)
    loop = _world(node, steps, tpkt)
    start = time.time_ns() + int(0.05e9)
    summary = loop.run(start)
    took = (time.time_ns() - start) / 1e9
    w = summary["world"]
    assert w["intents_on_time"] == steps and w["late_intents"] == 0 and w["missing_intents"] == 0
    assert took < steps * tpkt + 0.5  # (generous for a loaded box: no 1 s straggler wait)


def test_step_0_goals_go_out_before_the_clock_starts_and_later_goals_at_their_step():
    """The task manager's first assignment reaches the cloud before step 0 begins (its 256 fresh
    distance fields are then not filled against step 0's cloud deadline); every later step's goals
    go out once, at its start, after its observations."""
    tpkt, steps = 0.05, 3
    node = FakeWorldNode(lambda t: 0.005)
    sent: list[tuple[str, int, int]] = []  # (key, step, wall ns)
    answer = node.publish_raw

    def publish_raw(key, data):
        if key in (node.keys.goals, node.keys.obs(0)):
            msg = schemas.decode(data)
            sent.append((key, int(msg["obs"].t if key == node.keys.obs(0) else msg["t"]), time.time_ns()))
        answer(key, data)

    node.publish_raw = publish_raw
    loop = _world(node, steps, tpkt)
    start = time.time_ns() + int(0.2e9)
    loop.run(start)
    goals = [(t, ns) for k, t, ns in sent if k == node.keys.goals]
    assert [t for t, _ in goals] == list(range(steps))  # one goals message per step
    assert goals[0][1] < start  # step 0's before the clock started
    obs_ns = {t: ns for k, t, ns in sent if k == node.keys.obs(0)}
    assert all(obs_ns[t] <= ns for t, ns in goals[1:])  # the others at their step, after its observations
