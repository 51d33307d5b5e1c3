"""Hidden states everywhere they belong: the UL carries h_t of the sender and of its FOV peers
(heard over d2d), the cloud's belief keeps them, controllers without recurrent state send none,
``--local`` runs any cloud controller over any on-board controller, and lockstep service mode
(real processes, d2d over the bus) reproduces batch mode with ``--controller pibt --local local-gru``.

The CNN-GRU runs with randomly initialised weights (``CDC_LOCAL_GRU_WEIGHTS``, inherited by the
service-mode processes): what is checked here is where the states go, not what they are worth.
"""
from __future__ import annotations

import numpy as np
import pytest

from services.bus import packets, schemas
from services.recorder.mcap_writer import read_messages
from services.runner.batch import BatchRun
from services.runner.config import RunConfig
from services.mapf.grid import ConfigError

pytestmark = pytest.mark.timeout(120)

GEN = "gen:random:16x16:0.1:seed=1"
BASE = dict(map=GEN, agents=24, steps=16, seed=5, controller="pibt", local="local-gru", rch=0.5)
D_H = 128


@pytest.fixture(scope="module")
def gru(tmp_path_factory):
    """Random-init CNN-GRU weights, pointed at by CDC_LOCAL_GRU_WEIGHTS for this module."""
    import torch  # installed by make setup: a missing torch is an error, not a skip
    from services.learn.local_net import LocalNet, export_npz

    torch.set_num_threads(1)
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("gru") / "gru-random.npz"
    export_npz(LocalNet(), str(path))
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CDC_LOCAL_GRU_WEIGHTS", str(path))
        yield path


def _close_to_int8(got: np.ndarray, want: np.ndarray) -> bool:
    """``got`` is ``want`` int8-quantized per row (half a step of max|row| / 127)."""
    step = np.abs(want).max(axis=-1, keepdims=True) / 127.0
    return bool(np.all(np.abs(got - want) <= 0.5 * step + 1e-6))


def _ul_of(obs_rows_hidden, data, row_of):
    msg = packets.decode_ul(data)
    return msg, np.stack([obs_rows_hidden[row_of[int(a)]] for a in msg.ids])


# ------------------------------------------------------------------ batch mode
def test_batch_ul_carries_sender_and_peer_hidden_states_and_the_cloud_keeps_them(gru):
    run = BatchRun(RunConfig(**BASE))
    assert run.edge.name == "local-gru" and run.link is not None  # --local: PIBT's cloud over the GRU
    assert run.link.channel.air.config.hidden_dim == D_H  # the channel charges for what is sent
    assert run.link.belief.hidden is not None and run.link.belief.hidden.shape == (24, D_H)
    seen_by_cloud = []
    plan = run.link.cloud.plan
    run.link.cloud.plan = lambda view: (seen_by_cloud.append(None if view.hidden is None else view.hidden.copy()),
                                        plan(view))[1]
    row_of = {a: a for a in range(24)}
    peers_checked = 0
    prev_h = None
    while not run.done:
        rec = run.step()
        h = run.edge.hidden_of_rows(rec.obs)  # h_t of every agent (rows = agent ids in batch mode)
        assert h.shape == (24, D_H) and np.abs(h).max() > 0
        if prev_h is not None:
            assert not np.array_equal(h, prev_h)  # the state moves on from step to step
        prev_h = h.copy()
        assert rec.link.ul_packets, "no UL this step"
        for a, data in rec.link.ul_packets.items():
            msg, want = _ul_of(h, data, row_of)
            assert msg.sender_id == a and msg.hidden is not None and msg.hidden.shape == (1 + len(msg.peer_ids), D_H)
            assert np.abs(msg.hidden[0]).max() > 0
            assert _close_to_int8(msg.hidden, want)
            if len(msg.peer_ids):
                assert np.all(np.abs(msg.hidden[1:]).max(axis=1) > 0)  # heard peers: never zero rows
                peers_checked += len(msg.peer_ids)
        # After delivery the cloud's belief holds each reported agent's uploaded state.
        belief = run.link.belief
        for a, data in rec.link.ul_delivered.items():
            msg = packets.decode_ul(data)
            assert np.array_equal(belief.hidden[msg.ids], msg.hidden)
            assert np.array_equal(belief.last_seen[msg.ids], np.full(len(msg.ids), rec.obs.t))
    assert peers_checked > 0
    assert len(seen_by_cloud) == BASE["steps"] and all(v is not None for v in seen_by_cloud)
    assert np.abs(seen_by_cloud[-1]).max() > 0  # CloudView.hidden carries the uploaded states


def test_controller_without_hidden_state_sends_no_hidden_payload():
    from edge_agent import core

    run = BatchRun(RunConfig(**{**BASE, "local": None}))  # PIBT over local-astar
    assert core.hidden_dim(run.edge) == 0
    assert run.link.channel.air.config.hidden_dim == 0 and run.link.belief.hidden is None
    sent = 0
    for _ in range(3):
        rec = run.step()
        for data in rec.link.ul_packets.values():
            assert packets.decode_ul(data).hidden is None
            sent += 1
    assert sent > 0


def test_edge_process_without_hidden_state_does_no_d2d(gru):
    """An edge running local-astar (or any controller without recurrent state) neither publishes
    nor waits for d2d: its step is what it was before the exchange existed."""
    from edge_agent.local_astar import LocalAStar
    from edge_agent.local_gru import LocalGru
    from edge_agent.process import EdgeLoop
    from services.bus.keys import Keys, edge_partition
    from services.bus.timing import StepTiming

    class Node:
        keys = Keys("unit")

        def __init__(self):
            self.sent = []

        def publish(self, key, kind, **fields):
            self.sent.append((key, kind, fields))

    run = BatchRun(RunConfig(**BASE))
    parts = edge_partition(24, 2)
    obs = schemas.decode(schemas.encode_obs_batch(0, 0, run.env.observe(), parts)[0])
    out = {}
    for ctrl in (LocalAStar(), LocalGru()):
        ctrl.reset(run.grid, np.arange(12), run.env.cache, 5)
        node = Node()
        loop = EdgeLoop(node, 0, parts[0], ctrl, run.grid, 5, StepTiming(lockstep=True), True, "override", parts)
        loop.on_message("obs", dict(obs), 0)
        out[ctrl.name] = (loop, node)
    loop, node = out["local-astar"]
    assert not loop.d2d and not any(kind == "d2d" for _, kind, _ in node.sent)
    assert not any(k.startswith("d2d") for k in loop.stats)
    loop, node = out["local-gru"]
    d2d = [(key, f) for key, kind, f in node.sent if kind == "d2d"]
    assert loop.d2d and d2d and all(key == Node.keys.d2d(1) for key, _ in d2d)
    # The rows are this edge's agents that some agent of edge 1 sees, float32, exactly h_t.
    f = d2d[0][1]
    assert f["hidden"].dtype == np.float32 and f["hidden"].shape == (len(f["ids"]), D_H)
    assert np.array_equal(f["hidden"], loop.controller.hidden[f["ids"]])


# ------------------------------------------------------------------ --local validation
def test_local_flag_is_validated():
    with pytest.raises(ConfigError, match=r"^local: unknown on-board controller 'nope'"):
        RunConfig(local="nope").validate()
    with pytest.raises(ConfigError, match=r"^local: "):
        RunConfig(controller="pibt", local="pibt").validate()  # a cloud controller is not on-board
    assert RunConfig(controller="pibt", local="local-astar").validate().edge_controller == "local-astar"
    assert RunConfig(controller="pibt").validate().edge_controller == "pibt"


def test_local_flag_on_the_cli_and_over_rest(cdc, tmp_path):
    from tests.conftest import assert_usage_error

    r = cdc("run", "--controller", "pibt", "--local", "nope", "--steps", "1")
    assert_usage_error(r.returncode, r.stderr, "local: unknown on-board controller 'nope'")
    import httpx

    from services.control_plane.serverproc import ServerProcess

    srv = ServerProcess(tmp_path / "runs", max_parallel=0).start()
    try:
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            ok = {"map": GEN, "agents": 4, "steps": 2, "controller": "pibt"}
            r = c.post("/experiments", json={**ok, "local": "nope"})
            assert r.status_code == 422 and r.json()["field"] == "local", r.text
            assert r.json()["detail"].startswith("local")
            r = c.post("/experiments", json={**ok, "local": "local-gru"})
            assert r.status_code == 201, r.text
    finally:
        srv.stop()


# ------------------------------------------------------------------ service mode
def _bus(path, prefix):
    out = []
    for topic, _, data in read_messages(path):
        if topic.startswith(prefix):
            out.append((topic, schemas.decode(data)))
    return out


def test_lockstep_service_equals_batch_with_pibt_over_local_gru(gru, tmp_path):
    from services.runner.service import run_service

    cfg = dict(BASE, edge_processes=2, steps=14)
    run = BatchRun(RunConfig(**cfg))
    ul_batch = {}
    b = run.run(on_step=lambda rec: ul_batch.__setitem__(rec.t, dict(rec.link.ul_packets)))
    s = run_service(RunConfig(mode="service", lockstep=True, record_bus=True, **cfg), run_dir=tmp_path / "svc")
    assert s["tnct"] == b["tnct"]
    assert s["events"] == b["events"]
    for k in ("attempted", "delivered", "lost_fbl"):
        assert s["packets"][k] == b["packets"][k], k
    assert s["packets"]["attempted"] > 0 and s["packets"]["lost_deadline"] == 0
    # Every UL packet is the same bytes in both modes: the peers' rows came over d2d, losslessly.
    ul_svc: dict[int, dict] = {}
    for _, msg in _bus(s["recording"], "/bus/ul/"):
        ul_svc.setdefault(int(msg["t"]), {}).update({int(a): p for a, p in msg["packets"].items()})
    assert ul_svc == ul_batch
    assert any(packets.decode_ul(p).hidden is not None and len(packets.decode_ul(p).peer_ids)
               for p in ul_svc[0].values())
    d2d = s["d2d"]
    assert d2d["needed"] > 0 and d2d["heard"] == d2d["needed"] and d2d["missing"] == 0 and d2d["bad"] == 0
    assert _bus(s["recording"], "/bus/d2d/")
    assert s["handler_errors"]["edges"] == 0 and s["bad_messages"]["edges"] == 0


def test_hidden_state_is_carried_across_steps_and_reset_when_an_edge_restarts(gru, tmp_path):
    """Real processes, deadlines on: edge/1 is killed and restarted. What it tells edge/0 over d2d
    is h_t = GRU(obs_t, h_{t-1}) from its own last state while it runs, and GRU(obs_t, 0) at its
    first step after the restart (its controller was reset). While it is down, edge/0's granted
    agents with FOV peers on edge/1 send zero rows for them: d2d misses, counted."""
    from edge_agent.gru_net import GruNet
    from services.runner.service import run_service

    seen = {}

    def faults(launch, t):
        if t == 5 and "killed" not in seen:
            seen["killed"] = t
            launch.kill("edge/1")
        if t == 9 and "restarted" not in seen:
            seen["restarted"] = t
            launch.start_edge(1)

    cfg = RunConfig(mode="service", record_bus=True, **dict(BASE, edge_processes=2, steps=30, tpkt=0.15, rch=1.0))
    s = run_service(cfg, run_dir=tmp_path / "svc", faults=faults)
    assert s["steps"] == 30 and s["d2d"]["missing"] > 0
    net = GruNet(gru)
    obs = {int(m["t"]): m["obs"] for _, m in _bus(s["recording"], "/bus/obs/1")}
    told = {int(m["t"]): m for _, m in _bus(s["recording"], "/bus/d2d/0") if int(m["edge"]) == 1}

    def step_rows(t, ids, h):
        o = obs[t]
        r = np.searchsorted(o.agent_ids, ids)
        return net.step(o.fov[r], o.goal_vec[r], o.coords[r], h)[2]

    # Carried: each state is the GRU step from the previous one, not from zeros.
    carried = 0
    for t in sorted(told):
        if t - 1 in told and t < seen["killed"]:
            prev, cur = told[t - 1], told[t]
            ids = np.intersect1d(prev["ids"], cur["ids"])
            if not len(ids):
                continue
            h_prev = prev["hidden"][np.searchsorted(prev["ids"], ids)]
            h_cur = cur["hidden"][np.searchsorted(cur["ids"], ids)]
            assert np.allclose(h_cur, step_rows(t, ids, h_prev), atol=1e-5)
            assert not np.allclose(h_cur, step_rows(t, ids, np.zeros_like(h_prev)), atol=1e-3)
            carried += 1
    assert carried > 0
    # Reset: the restarted edge's first state starts from zeros.
    after = [t for t in sorted(told) if t >= seen["restarted"]]
    assert after, "the restarted edge never told edge/0 its hidden states"
    first = told[after[0]]
    assert np.allclose(first["hidden"], step_rows(after[0], first["ids"], np.zeros((len(first["ids"]), D_H),
                                                                                  np.float32)), atol=1e-5)


def test_summary_reports_the_bits_each_link_carried(gru):
    """packets.ul.bits is exactly the bits of the UL packets put on the air; hidden states make
    the UL many times larger than a position-only UL (what the FBL draw charges)."""
    per = {}
    for local in ("local-astar", "local-gru"):
        sent = []
        run = BatchRun(RunConfig(**dict(BASE, local=local)))
        s = run.run(on_step=lambda rec: sent.extend(len(p) for p in rec.link.ul_packets.values()))
        ul = s["packets"]["ul"]
        assert ul["attempted"] == len(sent) > 0
        assert ul["bits"] == 8 * sum(sent)
        assert ul["bits_per_packet"] == round(ul["bits"] / ul["attempted"], 1)
        assert ul["fbl_loss"] == round(ul["lost_fbl"] / ul["attempted"], 4)
        assert s["packets"]["dl"]["bits"] > 0
        per[local] = ul["bits_per_packet"]
    assert per["local-gru"] > 8 * per["local-astar"]


def test_an_edges_first_step_imports_no_module(gru, tmp_path):
    """An edge's first step (obs, d2d fan-out, grants, UL packets, DL, intent) imports nothing that
    the process had not imported before announcing itself: a lazy import there (np.unique's
    numpy.ma) cost every edge its step-0 deadline in a 64-edge soak. A fresh interpreter, so what
    other tests imported does not hide it."""
    import subprocess
    import sys

    from services.bus.keys import edge_partition

    run = BatchRun(RunConfig(**BASE))
    parts = edge_partition(24, 2)
    (tmp_path / "obs.bin").write_bytes(schemas.encode_obs_batch(0, 0, run.env.observe(), parts)[0])
    script = tmp_path / "first_step.py"
    # only what an edge process imports (edge_agent.__main__), then the step
    script.write_text(f'''
import sys, time
import edge_agent.__main__
import numpy as np
from edge_agent.local_gru import LocalGru
from edge_agent.process import EdgeLoop
from services.bus import packets, schemas
from services.bus.keys import Keys, edge_partition
from services.bus.node import warm_lazy_imports
from services.bus.timing import StepTiming
from services.mapf.fields import FieldCache
from services.mapf.maps import resolve_map

class Node:
    keys = Keys("unit")
    def __init__(self):
        self.sent = []
    def publish(self, key, kind, **fields):
        self.sent.append((key, kind, fields))

grid = resolve_map({GEN!r}, None)
parts = edge_partition(24, 2)
obs = schemas.decode(open({str(tmp_path / "obs.bin")!r}, "rb").read())
ctrl = LocalGru()
ctrl.reset(grid, np.arange(12), FieldCache(grid), 5)
node = Node()
loop = EdgeLoop(node, 0, parts[0], ctrl, grid, 5, StepTiming(lockstep=False, tpkt=5.0), True, "override", parts)
warm_lazy_imports()  # what Node.announce runs
before = set(sys.modules)
now = time.time_ns()
loop.on_message("grants", {{"k": "grants", "t": 0, "ul_ids": np.arange(12), "ul_rbs": np.ones(12, np.int64)}}, now)
loop.on_message("obs", dict(obs, t0=now), now)
loop.on_message("d2d", {{"k": "d2d", "t": 0, "edge": 1, "ids": np.arange(12, 24), "hidden": np.zeros((12, {D_H}), np.float32)}}, now)
loop.on_message("dl", {{"k": "dl", "t": 0, "packets": {{1: packets.encode_dl(0, 1, np.array([1]), actions=np.array([0]))}}}}, now)
print(sorted(set(k for _, k, _ in node.sent)))
print(sorted(set(sys.modules) - before))
''')
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=100)
    assert out.returncode == 0, out.stderr[-2000:]
    kinds, new = out.stdout.strip().splitlines()[-2:]
    assert kinds == "['d2d', 'intent', 'ulb']", out.stdout  # the whole step ran
    assert new == "[]", f"the first step imported {new}"


def test_an_edge_declares_every_publisher_before_it_announces():
    """With d2d an edge declares every other edge's d2d key up front: declared on first use, a
    publisher cost up to 100 ms of wall time inside a step, and an edge meets nearly every other
    edge within tens of steps. Without d2d (or without a cloud) only its own intent / UL keys."""
    from edge_agent.process import publishers
    from services.bus.keys import Keys

    keys = Keys("unit")
    d2d = publishers(keys, 2, 5, True, True)
    assert d2d[:2] == [keys.intent(2), keys.ulb(2)]
    assert sorted(d2d[2:]) == sorted(keys.d2d(k) for k in (0, 1, 3, 4))
    assert publishers(keys, 2, 5, True, False) == [keys.intent(2), keys.ulb(2)]
    assert publishers(keys, 2, 5, False, False) == [keys.intent(2)]
