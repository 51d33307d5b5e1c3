"""Who knows what (DESIGN.md): the cloud knows every agent's goal (it is the task manager) but
positions only from delivered UL packets. By construction: the cloud process subscribes to the
task manager's ``goals`` topic, never to the world's ground-truth ``state``; checked here by
listening on exactly the cloud's subscriptions during a real service-mode run."""
from __future__ import annotations

from collections import Counter

import pytest

from cloud_server.process import subscriptions
from services.bus.keys import Keys
from services.bus.node import Node
from services.bus.session import open_router
from services.runner.config import RunConfig
from services.runner.service import run_service

pytestmark = pytest.mark.timeout(180)

POSITION_FIELDS = {"pos", "positions"}


def test_cloud_subscriptions_exclude_ground_truth():
    keys = Keys("r1")
    subs = set(subscriptions(keys))
    assert keys.goals in subs and keys.ulrx in subs
    assert keys.state not in subs and keys.metrics not in subs and keys.everything not in subs


def test_cloud_hears_goals_but_no_positions(tmp_path):
    router, endpoint = open_router()
    keys = Keys("nopos")
    spy = Node(router, keys, "spy")
    try:
        for key in subscriptions(keys):
            spy.subscribe(key)
        state_spy = Node(router, keys, "state-spy")  # the world's state does carry positions
        state_spy.subscribe(keys.state)
        cfg = RunConfig(mode="service", lockstep=True, agents=12, steps=8, seed=2, edge_processes=2,
                        controller="pibt", rch=0.5)
        s = run_service(cfg, run_dir=tmp_path / "svc", endpoint=endpoint, run_id="nopos")
        assert s["steps"] == 8 and s["packets"]["delivered"] > 0
        seen: Counter = Counter()
        item = spy.get(0.5)
        while item is not None:
            kind, msg, _, key = item
            seen[kind] += 1
            assert not POSITION_FIELDS & set(msg), f"the cloud received positions in a {kind!r} message on {key}"
            item = spy.get(0.2)
        assert seen["goals"] == 8 and seen["ulrx"] == 8, seen
        states = []
        item = state_spy.get(0.5)
        while item is not None:
            states.append(item[1])
            item = state_spy.get(0.2)
        assert len(states) == 8 and all("pos" in m for m in states)
        state_spy.close()
    finally:
        spy.close()
        router.close()
