"""Wire schemas (packed observations) and the edge's step state machine, without a bus."""
from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest

from services.bus import schemas
from services.bus.keys import Keys, edge_partition
from services.bus.timing import StepTiming
from services.runner.batch import build_world
from services.runner.config import RunConfig


@pytest.fixture(scope="module")
def world():
    cfg = RunConfig(map="gen:random:24x24:0.2:seed=3", agents=40, steps=5, seed=1).validate()
    return build_world(cfg)


def test_packed_observations_round_trip_exactly(world):
    grid, env = world
    obs = env.observe()
    parts = edge_partition(40, 6)
    msgs = schemas.encode_obs_batch(3, 12345, obs, parts)
    assert len(msgs) == 6
    for r, data in zip(parts, msgs):
        msg = schemas.decode(data, "obs")
        got, want = msg["obs"], obs.slice(r.start, r.stop)
        assert msg["t"] == 3 and msg["t0"] == 12345 and got.t == 3
        for name in ("agent_ids", "positions", "goals", "fov", "goal_vec", "coords", "mask", "peer_ptr", "peers",
                     "peer_pos"):
            assert np.array_equal(getattr(got, name), getattr(want, name)), name
        assert got.fov.dtype == np.float32 and got.mask.dtype == bool


def _obs_msg(**over):
    msg = {"v": schemas.VERSION, "k": "obs", "t": 0, "t0": 0, "fov_shape": [3, 7, 7], "rows": b"", "peers": b""}
    msg.update(over)
    return msgpack.packb(msg, use_bin_type=True)


@pytest.mark.parametrize("bad", [
    {"rows": b"\x00" * 10},  # not a whole number of rows
    {"peers": b"\x00" * 24},  # not a whole number of (id, cell) pairs
    {"fov_shape": [3, 7]},
    {"fov_shape": "x"},
    {"rows": 5},
    {"peers": b"\x00" * 16},  # one peer listed, none counted
])
def test_malformed_observations_are_wire_errors(bad):
    with pytest.raises(schemas.WireError, match="obs message"):
        schemas.decode(_obs_msg(**bad))


def test_negative_peer_count_is_a_wire_error(world):
    grid, env = world
    data = schemas.encode_obs_batch(0, 0, env.observe(), [range(0, 2)])[0]
    msg = msgpack.unpackb(data, raw=False)
    rows = np.frombuffer(msg["rows"], schemas.obs_row_dtype(msg["fov_shape"])).copy()
    rows["npeers"][0] = -1
    rows["npeers"][1] += 1
    msg["rows"] = rows.tobytes()
    with pytest.raises(schemas.WireError):
        schemas.decode(msgpack.packb(msg, use_bin_type=True))


def test_empty_observation_block_decodes(world):
    grid, env = world
    data = schemas.encode_obs_batch(0, 0, env.observe(), [range(5, 5)])[0]
    assert schemas.decode(data)["obs"].n == 0


# ------------------------------------------------------------------ the edge state machine
class FakeNode:
    def __init__(self):
        self.keys = Keys("unit")
        self.sent: list[tuple[str, dict]] = []
        self.bad_messages = self.handler_errors = 0
        self.last_error = None

    def publish(self, key, kind, **fields):
        self.sent.append((kind, fields))


class GoStay:
    """Prefers action 0 everywhere (stay is always legal)."""
    sample = False
    hidden = None

    def act(self, obs):
        out = np.full((obs.n, 5), -1.0, np.float32)
        out[:, 0] = 1.0
        return out


def _edge(world, has_cloud, tpkt=0.1, lockstep=False):
    from edge_agent.process import EdgeLoop

    grid, env = world
    node = FakeNode()
    loop = EdgeLoop(node, 0, range(0, 4), GoStay(), grid, 1, StepTiming(tpkt=tpkt, lockstep=lockstep), has_cloud,
                    "override")
    return node, loop


def _obs(world, t, t0):
    grid, env = world
    return schemas.decode(schemas.encode_obs_batch(t, t0, env.observe(), [range(0, 4)])[0])


def test_local_edge_answers_every_observation_at_once(world):
    node, loop = _edge(world, has_cloud=False)
    for t in range(3):
        loop.on_message("obs", _obs(world, t, time.time_ns()), time.time_ns())
    assert [f["t"] for k, f in node.sent] == [0, 1, 2]
    assert all(k == "intent" and list(f["ids"]) == [0, 1, 2, 3] for k, f in node.sent)
    # A repeated or older observation is late: dropped, counted.
    loop.on_message("obs", _obs(world, 1, time.time_ns()), time.time_ns())
    assert len(node.sent) == 3 and loop.stats["late_messages"] == 1


def test_cloud_edge_sends_ul_then_applies_the_dl(world):
    from services.bus.packets import encode_dl

    node, loop = _edge(world, has_cloud=True, lockstep=True)
    # Grants may arrive before the observation: they wait for it.
    loop.on_message("grants", {"k": "grants", "t": 0, "ul_ids": np.array([1, 2]), "ul_rbs": np.array([1, 1])},
                    time.time_ns())
    loop.on_message("obs", _obs(world, 0, time.time_ns()), time.time_ns())
    assert [k for k, f in node.sent] == ["ulb"] and sorted(node.sent[0][1]["packets"]) == [1, 2]
    dl = {1: encode_dl(0, 1, np.array([1]), actions=np.array([0]))}
    loop.on_message("dl", {"k": "dl", "t": 0, "packets": dl}, time.time_ns())
    kind, intent = node.sent[-1]
    assert kind == "intent" and list(intent["dl_ok"]) == [1] and intent["dl_late"] == 0


def test_cloud_edge_closes_the_step_at_the_dl_deadline(world):
    import threading

    node, loop = _edge(world, has_cloud=True, tpkt=0.05)
    t0 = time.time_ns()
    loop.on_message("grants", {"k": "grants", "t": 0, "ul_ids": np.array([0]), "ul_rbs": np.array([1])}, t0)
    loop.on_message("obs", _obs(world, 0, t0), t0)
    assert [k for k, f in node.sent] == ["ulb"]
    keeper = threading.Thread(target=loop.run, kwargs={"steps": 1}, daemon=True)
    keeper.start()
    keeper.join(timeout=5)
    assert not keeper.is_alive()
    kind, intent = node.sent[-1]
    assert kind == "intent" and intent["dl_late"] == 1 and list(intent["dl_ok"]) == []
    assert loop.stats["dl_missing"] == 1
    # The DL that comes after the step closed is late: dropped, counted.
    assert (time.time_ns() - t0) / 1e9 >= 0.8 * 0.05
    loop.on_message("dl", {"k": "dl", "t": 0, "packets": {}}, time.time_ns())
    assert loop.stats["late_messages"] == 1 and len(node.sent) == 2


def test_a_newer_observation_closes_an_open_step(world):
    node, loop = _edge(world, has_cloud=True, lockstep=True)
    loop.on_message("obs", _obs(world, 0, time.time_ns()), time.time_ns())  # waits for grants
    loop.on_message("obs", _obs(world, 1, time.time_ns()), time.time_ns())
    kinds = [(k, f["t"]) for k, f in node.sent]
    assert kinds == [("intent", 0)]  # step 0 closed locally; step 1 waits for its grants


@pytest.mark.timeout(120)
def test_bare_fanout_reference_measures_real_rounds():
    from services.experiments.fanout import bare_round

    ref = bare_round(3, rounds=10, period_s=0.02, payload_bytes=1000)
    assert ref["timed_out_rounds"] == 0 and ref["rounds"] == 10
    assert 0 < ref["p50"] <= ref["p90"] <= ref["p99"] <= ref["max"] < 1000


@pytest.mark.timeout(60)
def test_a_raising_handler_is_counted_and_the_subscriber_lives_on():
    from services.bus.node import Node
    from services.bus.session import client, open_router

    router, endpoint = open_router()
    sub_session, pub_session = client(endpoint), client(endpoint)
    try:
        node = Node(sub_session, Keys("unit"), "world")
        seen = []

        def handler(kind, msg, recv_ns):
            if msg["t"] == 1:
                raise RuntimeError("controller bug")
            seen.append(msg["t"])

        node.subscribe_callback("cdc/unit/intent/*", handler)
        time.sleep(0.5)
        for t in (0, 1, 2):
            pub_session.put("cdc/unit/intent/0", schemas.encode("intent", t=t, edge=0, ids=np.zeros(1, np.int64),
                                                               actions=np.zeros(1, np.int64)))
        pub_session.put("cdc/unit/intent/0", b"\x00garbage")
        deadline = time.monotonic() + 10
        while (len(seen) < 2 or node.bad_messages < 1) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert seen == [0, 2]
        assert node.handler_errors == 1 and "controller bug" in node.last_error
        assert node.bad_messages == 1
    finally:
        sub_session.close()
        pub_session.close()
        router.close()


def test_grants_taken_after_the_ul_deadline_send_no_ul_and_close_the_step_locally(world):
    """A loaded edge that gets to its grants only after the UL deadline (its observations came
    late, the grants waited for them) acts locally at once, as its time keeper would have: a UL
    sent then could never reach the channel in time, and waiting on for its DL would push the
    intent towards the world's deadline."""
    node, loop = _edge(world, has_cloud=True, tpkt=0.05)
    t0 = time.time_ns() - int(0.02e9)  # 20 ms into a 50 ms step: the UL deadline (15 ms) has passed
    loop.on_message("grants", {"k": "grants", "t": 0, "ul_ids": np.array([1]), "ul_rbs": np.array([1])}, t0)
    loop.on_message("obs", _obs(world, 0, t0), time.time_ns())
    assert [k for k, f in node.sent] == ["intent"]
    intent = node.sent[0][1]
    assert intent["t"] == 0 and list(intent["dl_ok"]) == [] and intent["dl_late"] == 0
    assert loop.stats["ul_sent"] == 0 and loop.stats["ul_after_deadline"] == 1 and loop.stats["dl_missing"] == 0
    # The same grants before the deadline go out as a UL.
    t1 = time.time_ns()
    loop.on_message("grants", {"k": "grants", "t": 1, "ul_ids": np.array([1]), "ul_rbs": np.array([1])}, t1)
    loop.on_message("obs", _obs(world, 1, t1), t1)
    assert [k for k, f in node.sent] == ["intent", "ulb"]
