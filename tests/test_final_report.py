"""A process's final report is sent until the launcher acknowledges it (``Node.publish_final``):
a put made just before the session closes can be lost, and only that report holds the process's
counts. On a real router: no receipt -> sent again every FINAL_RESEND_S, for at most its wait;
a receipt -> it stops, and the launcher's side (``services.runner.service._drain``) sends one."""
from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import pytest

from services.bus.keys import Keys
from services.bus.node import FINAL_RESEND_S, Node
from services.bus.session import client, open_router

pytestmark = pytest.mark.timeout(120)


def _wait_for(cond, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline
        time.sleep(0.02)


def test_a_final_report_is_sent_again_until_its_receipt_comes():
    from services.runner.service import _drain

    router, endpoint = open_router()
    keys = Keys("finals")
    sessions = [client(endpoint), client(endpoint)]
    launcher, edge = Node(sessions[0], keys, "launcher"), Node(sessions[1], keys, "edge")
    try:
        launcher.subscribe(keys.metrics)
        launcher.declare(keys.final_ack("edge/3"))
        time.sleep(0.5)  # the subscriptions reach the router

        # Nobody acknowledges: the report goes out once per FINAL_RESEND_S until the wait ends.
        t0 = time.monotonic()
        assert edge.publish_final("edge/3", wait_s=3 * FINAL_RESEND_S, stats={"steps": 7}) is False
        assert time.monotonic() - t0 >= 2.5 * FINAL_RESEND_S
        _wait_for(lambda: launcher.inbox.qsize() >= 3)
        got = [launcher.get(1.0) for _ in range(launcher.inbox.qsize())]
        assert len(got) == 3 and all(m["final"] and m["source"] == "edge/3" and m["stats"] == {"steps": 7}
                                     for _, m, _, _ in got)

        # The launcher's drain acknowledges what it receives: the edge stops at the first receipt.
        finals: dict = {}
        launch = SimpleNamespace(node=launcher, keys=keys, metrics=None)
        stop = time.monotonic() + 10

        def launcher_loop():
            while "edge/3" not in finals and time.monotonic() < stop:
                _drain(launch, finals, None, None, None, 0.05)

        th = threading.Thread(target=launcher_loop)
        th.start()
        t0 = time.monotonic()
        assert edge.publish_final("edge/3", wait_s=10.0, stats={"steps": 8}) is True
        took = time.monotonic() - t0
        th.join(10)
        assert finals["edge/3"]["stats"] == {"steps": 8}
        assert took < 5.0  # the receipt, not the 10 s wait, ended it
    finally:
        edge.close()
        launcher.close()
        for s in sessions:
            s.close()
        router.close()
