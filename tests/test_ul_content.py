"""The UL content switch (paper | intents | positions) and the DL budget (k_o | binding).

Pins: the intents wire format and its exact bit counts; the edge's pre-sampled intent is the
action it takes without a DL and reaches the cloud's view; ``paper`` (the default) reproduces
main's results bit for bit; lockstep service mode equals batch mode under ``intents``; the DL
budget is never exceeded and deterministic; bad input is one line naming the field.
"""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from cloud_server.core import Belief
from edge_agent import core as edge
from services.bus import packets
from services.mapf.grid import ConfigError
from services.radio.config import RadioConfig, RadioConfigError
from services.radio.messages import ul_bits
from services.runner.batch import BatchRun, run_batch
from services.runner.config import RunConfig

pytestmark = pytest.mark.timeout(300)


# ------------------------------------------------------------------ wire format
@pytest.mark.parametrize("k", [1, 2, 3, 8, 9, 49])
def test_intents_round_trip_and_exact_bits(k):
    rng = np.random.default_rng(k)
    ids = rng.choice(1000, size=k, replace=False)
    pos = rng.integers(0, 64, size=(k, 2))
    intents = rng.integers(0, 5, size=k)
    data = packets.encode_ul(7, int(ids[0]), pos[0], ids[1:], pos[1:], None, intents)
    msg = packets.decode_ul(data)
    assert msg.t == 7 and msg.sender_id == ids[0] and msg.hidden is None
    np.testing.assert_array_equal(msg.ids, ids)
    np.testing.assert_array_equal(np.concatenate([msg.sender_pos[None], msg.peer_pos]), pos)
    np.testing.assert_array_equal(msg.intents, intents)
    # Exactly the positions-only packet plus one bin field of ceil(3k/8) bytes (+ its 2-byte
    # bin8 header: msgpack bin8 = 0xc4, length) — 3 bits an agent on the air.
    plain = packets.encode_ul(7, int(ids[0]), pos[0], ids[1:], pos[1:])
    assert len(data) == len(plain) + 2 + (3 * k + 7) // 8
    assert ul_bits(k - 1, 0, "intents") == 8 * len(data)
    assert ul_bits(k - 1, 0, "positions") == 8 * len(plain)


def test_intents_with_sender_hidden_carries_one_row():
    h = np.linspace(-1, 1, 16, dtype=np.float32)[None, :]
    data = packets.encode_ul(1, 4, (1, 2), [5, 6], [[1, 3], [2, 2]], h, [1, 2, 4])
    msg = packets.decode_ul(data)
    assert msg.hidden.shape == (1, 16) and np.allclose(msg.hidden, h, atol=1 / 127)
    np.testing.assert_array_equal(msg.intents, [1, 2, 4])
    assert ul_bits(2, 16, "intents") == 8 * len(data)
    # paper: every agent's h_t (3 rows of 16 int8 + 3 float32 scales), two bin8 headers (16 bit
    # each) in place of two nils (8 bit each); positions: none
    assert ul_bits(2, 16, "paper") - ul_bits(2, 0, "paper") == 3 * (16 * 8 + 32) + 2 * 16 - 2 * 8
    # intents: the sender's row only, plus the 3 x 3-bit intents field (2 bytes + 2-byte header)
    assert ul_bits(2, 16, "intents") - ul_bits(2, 0, "paper") == (16 * 8 + 32) + 2 * 16 - 2 * 8 + 8 * (2 + 2)
    assert ul_bits(2, 16, "positions") == ul_bits(2, 0, "paper")
    with pytest.raises(packets.WireError, match="hidden"):
        packets.encode_ul(1, 4, (1, 2), [5, 6], [[1, 3], [2, 2]], np.zeros((3, 16), np.float32), [1, 2, 4])


@pytest.mark.parametrize("bad", [[5], [-1], [1.5]])
def test_intent_out_of_range_is_refused(bad):
    with pytest.raises(packets.WireError, match="intents"):
        packets.encode_ul(0, 0, (0, 0), [], np.zeros((0, 2)), None, bad)


def test_bad_intents_field_is_a_wire_error():
    import msgpack

    good = msgpack.unpackb(packets.encode_ul(0, 0, (0, 0), [1], [[0, 1]], None, [3, 4]))
    for field in (b"", b"\x00\x00", b"\xff"):  # wrong length, wrong length, 7 > 4
        bad = msgpack.packb(good[:7] + [field], use_bin_type=True)
        with pytest.raises(packets.WireError):
            packets.decode_ul(bad)


def test_belief_keeps_this_steps_intents_only():
    b = Belief(6, 4)
    h = np.ones((1, 4), np.float32)
    ul = {1: packets.encode_ul(3, 1, (0, 1), [2, 4], [[0, 2], [1, 0]], h, [2, 0, 3])}
    reported, bad = b.update(3, ul, 8)
    assert bad == 0 and reported.tolist() == [False, True, True, False, True, False]
    view = b.view(3, np.zeros(6, np.int64), reported, reported)
    assert view.intents.tolist() == [-1, 2, 0, -1, 3, -1]
    assert np.allclose(view.hidden[1], 1, atol=1 / 127) and not view.hidden[[2, 4]].any()  # sender's own only
    b.update(4, {}, 8)
    assert (b.view(4, np.zeros(6, np.int64), reported, reported).intents == -1).all()


# ------------------------------------------------------------------ the edge and the cloud's view
class _RecordingPibt:
    """A pibt cloud that records the intents its view shows (what a planner would read)."""

    def __init__(self, inner):
        self.inner, self.seen = inner, []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def plan(self, view):
        self.seen.append((view.t, view.intents.copy(), view.reported.copy()))
        return self.inner.plan(view)


@pytest.mark.parametrize("local", [None, "local-gru"])
def test_pre_sampled_intent_is_the_no_dl_action_and_reaches_the_cloud(local):
    from services.runner.controllers import CONTROLLERS

    cfg = RunConfig(agents=16, steps=6, seed=4, controller="pibt", local=local, rch=0.5,
                    ul_content="intents").validate()
    cloud = _RecordingPibt(CONTROLLERS["pibt"].make_cloud(cfg))
    run = BatchRun(cfg, cloud=cloud)
    checked = 0
    for _ in range(cfg.steps):
        obs = run.env.observe()
        logits = run.edge.act(obs)
        intents = edge.local_intents(cfg.seed, obs, logits, run.edge.sample)
        link = run.exchange(obs, logits)
        actions = edge.select(cfg.seed, obs, link.final_logits, run.edge.sample)
        no_dl = ~link.connected
        np.testing.assert_array_equal(actions[no_dl], intents[no_dl])  # the intent is the no-DL action
        t, seen, reported = cloud.seen[-1]
        assert t == obs.t
        np.testing.assert_array_equal(seen[reported], intents[reported])  # every reported agent's intent
        assert (seen[~reported] == -1).all()
        checked += int(reported.sum())
        run.apply(obs, actions, link)
    assert checked > 0


# ------------------------------------------------------------------ default content unchanged
# Recorded from main (before the UL content switch) with
#   cdc run --mode batch --controller C [--local L] --rch 0.5 --agents 24 --steps S --seed 3 --json
MAIN = {
    ("pibt", None, 20): dict(tnct=8, ul_bits=67488, ul=(240, 240, 0), dl=240),
    ("hybrid", None, 12): dict(tnct=4, ul_bits=485392, ul=(144, 144, 0), dl=None),
    ("pibt", "local-gru", 12): dict(tnct=4, ul_bits=455560, ul=(144, 144, 0), dl=None),
}


@pytest.mark.parametrize("key", list(MAIN), ids=lambda k: f"{k[0]}-{k[1]}")
def test_paper_content_reproduces_main(key):
    controller, local, steps = key
    want = MAIN[key]
    out = run_batch(RunConfig(controller=controller, local=local, rch=0.5, agents=24, steps=steps, seed=3).validate())
    ul = out["packets"]["ul"]
    assert ul["content"] == "paper"
    assert out["tnct"] == want["tnct"]
    assert ul["bits"] == want["ul_bits"]
    assert (ul["attempted"], ul["delivered"], ul["lost_fbl"]) == want["ul"]
    if want["dl"] is not None:
        assert out["packets"]["dl"]["attempted"] == want["dl"]


def test_contents_charge_what_they_send():
    base = dict(controller="pibt", local="local-gru", rch=0.5, agents=24, steps=8, seed=3)
    per = {}
    for c in ("paper", "intents", "positions"):
        ul = run_batch(RunConfig(ul_content=c, **base).validate())["packets"]["ul"]
        assert ul["content"] == c and ul["attempted"] > 0
        per[c] = ul["bits_per_packet"]
    # positions < intents (3 bits an agent + a bin header) << paper (everyone's int8 h_t)
    assert per["positions"] < per["intents"] < per["positions"] + 40 < per["paper"] / 5


# ------------------------------------------------------------------ lockstep service == batch
@pytest.mark.parametrize("local", [None, "local-gru"])
def test_lockstep_reproduces_batch_with_intents(tmp_path, local):
    from services.runner.service import run_service

    cfg = dict(agents=24, steps=15, seed=5, edge_processes=2, controller="pibt", local=local, rch=0.5,
               ul_content="intents")
    b = run_batch(RunConfig(**cfg))
    s = run_service(RunConfig(mode="service", lockstep=True, **cfg), run_dir=tmp_path / "svc")
    assert s["tnct"] == b["tnct"]
    assert s["events"] == b["events"]
    for k in ("attempted", "delivered", "lost_fbl"):
        assert s["packets"][k] == b["packets"][k], k
    assert s["packets"]["attempted"] > 0 and s["packets"]["lost_deadline"] == 0


# ------------------------------------------------------------------ the DL budget
def test_dl_budget_default_and_binding():
    assert RadioConfig().budgets(128, 0.5) == (64, 64, 64)  # k_o: today's C_DL = K_o
    r = RadioConfig(dl_budget="binding")
    for rch in (0.5, 0.75, 1.0):
        k, _, c_dl = r.budgets(128, rch)
        assert c_dl == 32 < k
    assert r.budgets(128, 0.25)[2] == 32 and r.budgets(128, 0.1)[2] == 13  # min(K_o, round(0.25 N))
    assert RadioConfig(dl_budget="binding", c_dl=5).budgets(128, 1.0)[2] == 5  # an explicit c_dl wins


@pytest.mark.parametrize("controller", ["pibt", "hybrid"])
def test_binding_dl_budget_is_never_exceeded_and_deterministic(controller):
    cfg = RunConfig(controller=controller, agents=24, steps=8, seed=1, rch=1.0,
                    radio={"dl_budget": "binding"}).validate()
    c_dl = RadioConfig(dl_budget="binding").budgets(24, 1.0)[2]
    assert c_dl == 6

    def grants():
        run = BatchRun(cfg)
        out = []
        while not run.done:
            rec = run.step()
            out.append(int(rec.link.dl_granted.sum()))
            assert run.link.channel.dl.rbs.sum() <= c_dl
        return out, run.summary()["tnct"]

    a, b = grants(), grants()
    assert a == b
    assert max(a[0]) == c_dl  # it binds: more UL-delivered candidates than DL RBs


def test_bad_input_is_one_line_naming_the_field():
    with pytest.raises(ConfigError, match="^ul_content: "):
        RunConfig(ul_content="hidden").validate()
    with pytest.raises(ConfigError, match="^radio.c_dl: "):
        RunConfig(agents=20, rch=0.5, radio={"c_dl": 11}).validate()
    RunConfig(agents=20, rch=0.5, radio={"c_dl": 10}).validate()
    with pytest.raises(RadioConfigError, match="^c_dl: "):
        RunConfig(radio={"c_dl": -1}).validate()
    with pytest.raises(RadioConfigError, match="^dl_budget: "):
        RunConfig(radio={"dl_budget": "huge"}).validate()
    with pytest.raises(RadioConfigError, match="^dl_share: "):
        RunConfig(radio={"dl_share": 1.5}).validate()
    with pytest.raises(ConfigError, match="^radio.ul_content: "):
        RunConfig(radio={"ul_content": "intents"}).validate()


@pytest.mark.parametrize("argv,field", [
    (["--ul-content", "hidden"], "ul_content"),
    (["--radio", "c_dl=-1"], "c_dl"),
    (["--agents", "20", "--rch", "0.5", "--radio", "c_dl=11"], "radio.c_dl"),
])
def test_cli_bad_input_exit_2(argv, field):
    p = subprocess.run([sys.executable, "-m", "services.cli", "run", "--steps", "1", "--controller", "pibt", *argv],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == [p.stderr.strip()]
    assert p.stderr.startswith(f"cdc: error: {field}: ")
