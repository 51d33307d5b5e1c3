"""The per-step MAC + PHY (AirInterface): budgets, determinism, ideal channel, DL rules."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from channel_emulator.air import AirInterface, fov_peers
from channel_emulator.schedulers import SCHEDULERS, SchedulerError
from services.mapf.maps import SHARED_MAPS, resolve_map
from services.radio.config import RadioConfig, RadioConfigError
from services.radio.messages import dl_bits, ul_bits

GRID = resolve_map("gen:random:20x20:0.2:seed=2")


def positions(seed: int, n: int, grid=GRID) -> np.ndarray:
    return np.random.default_rng([seed, 9]).choice(grid.free_cells, n, replace=False)


def run(air: AirInterface, steps: int, seed: int, pos_seed: int = 0):
    rng = np.random.default_rng(seed)
    out = []
    for t in range(steps):
        pos = positions(pos_seed + t, air.num_agents, air.grid)
        ptr, peers = fov_peers(air.grid, pos)
        out.append(air.step(t, pos, ptr, peers, rng))
    return out, rng


def test_fov_peers():
    g = resolve_map("gen:empty:10x10")
    pos = np.array([g.cell(0, 0), g.cell(3, 3), g.cell(4, 4), g.cell(9, 9)])
    ptr, peers = fov_peers(g, pos)
    assert np.diff(ptr).tolist() == [1, 2, 1, 0]
    assert peers[ptr[1]:ptr[2]].tolist() == [0, 2]


def test_seeded_determinism_and_fixed_draws():
    states = []
    for name in SCHEDULERS:
        for ideal in (False, True):
            a = AirInterface(GRID, None, name, 0.5, 24, seed=3, ideal=ideal)
            b = AirInterface(GRID, None, name, 0.5, 24, seed=3, ideal=ideal)
            ra, rng_a = run(a, 6, 11)
            rb, _ = run(b, 6, 11)
            for x, y in zip(ra, rb):
                assert np.array_equal(x.ul_grants.rbs, y.ul_grants.rbs)
                assert np.array_equal(x.ul.delivered, y.ul.delivered)
                assert np.array_equal(x.dl.delivered, y.dl.delivered)
                assert np.array_equal(x.ul_grants.snr, y.ul_grants.snr)
            states.append(rng_a.bit_generator.state)
    # draws per step do not depend on the scheduler, the outcomes or ideal
    assert all(s == states[0] for s in states)


def test_common_random_numbers_across_schedulers():
    pos = positions(1, 24)
    ptr, peers = fov_peers(GRID, pos)
    snrs = [AirInterface(GRID, None, n, 0.5, 24, seed=3).grants(0, pos, ptr, peers, np.random.default_rng(4)).snr
            for n in SCHEDULERS]
    assert all(np.array_equal(s, snrs[0]) for s in snrs)


def test_shadowing_seed_changes_field_only():
    a = AirInterface(GRID, None, "topk-snr", 0.5, 10, seed=1)
    b = AirInterface(GRID, None, "topk-snr", 0.5, 10, seed=2)
    assert not np.array_equal(a.field.snr_ul_db, b.field.snr_ul_db)


def test_ideal_delivers_every_granted_packet():
    air = AirInterface(GRID, None, "topk-snr", 0.5, 30, seed=0, ideal=True)
    res, _ = run(air, 5, 0)
    for r in res:
        assert np.array_equal(r.ul.delivered, r.ul_grants.granted)
        assert np.array_equal(r.dl.delivered, r.dl_grants.granted)
        assert r.ul.lost_fbl == 0 and r.dl.lost_fbl == 0
        assert r.ul.attempted == 15 and r.connected.sum() == 15


def test_rch_extremes():
    none = AirInterface(GRID, None, "topk-snr", 0.0, 20, seed=0)
    res, _ = run(none, 3, 0)
    assert all(r.ul.attempted == 0 and r.dl.attempted == 0 for r in res)
    full = AirInterface(GRID, None, "topk-snr", 1.0, 20, seed=0, ideal=True)
    res, _ = run(full, 3, 0)
    assert all(r.connected.all() for r in res)


def test_topk_same_agents_ul_and_dl():
    air = AirInterface(GRID, None, "topk-snr", 0.25, 40, seed=5)
    res, _ = run(air, 8, 2)
    for r in res:
        g = r.ul_grants
        assert g.attempted == 10
        assert set(np.flatnonzero(g.granted)) == set(np.argsort(-g.snr)[:10])
        # DL goes exactly to the agents whose UL was delivered (C_DL = K_o >= their number)
        assert np.array_equal(r.dl_grants.granted, r.ul.delivered)
        assert np.array_equal(r.connected, r.ul.delivered & r.dl.delivered)


def test_counts_and_bits():
    air = AirInterface(GRID, None, "submodular-ul", 0.5, 30, seed=5)
    res, _ = run(air, 5, 3)
    for r in res:
        c = r.counts()
        assert c["ul_attempted"] == c["ul_delivered"] + c["ul_lost_fbl"]
        assert c["dl_attempted"] == c["dl_delivered"] + c["dl_lost_fbl"]
        g = r.ul_grants
        assert np.array_equal(g.bits, [ul_bits(int(k)) for k in g.peer_counts])
        assert np.array_equal(r.dl_grants.bits, [dl_bits(int(k)) for k in g.peer_counts])
        assert np.all(g.p_success[~g.granted] == 0) and np.all((g.p_success >= 0) & (g.p_success <= 1))
        assert np.array_equal(g.n_total, g.rbs * 1080)


def test_dl_scores_and_explicit_bits():
    air = AirInterface(GRID, RadioConfig(c_dl=2), "topk-snr", 0.5, 20, seed=5, ideal=True)
    rng = np.random.default_rng(0)
    pos = positions(0, 20)
    ptr, peers = fov_peers(GRID, pos)
    g = air.grants(0, pos, ptr, peers, rng)
    ul = air.uplink(g, rng)
    scores = np.arange(20, dtype=float)
    d = air.dl_grants(g, ul.delivered, scores)
    want = np.flatnonzero(ul.delivered)[-2:]
    assert np.flatnonzero(d.granted).tolist() == want.tolist()
    dl = air.downlink(d, 500, rng)
    assert dl.attempted == 2
    # with huge DL packets on a real channel nothing gets through
    air2 = AirInterface(GRID, RadioConfig(c_dl=2), "topk-snr", 0.5, 20, seed=5)
    assert air2.downlink(d, 10**7, np.random.default_rng(0)).delivered_count == 0


def test_dl_without_ul_requirement():
    air = AirInterface(GRID, None, "topk-snr", 0.25, 20, seed=5, dl_requires_ul=False)
    rng = np.random.default_rng(0)
    pos = positions(0, 20)
    ptr, peers = fov_peers(GRID, pos)
    g = air.grants(0, pos, ptr, peers, rng)
    d = air.dl_grants(g, np.zeros(20, bool))
    assert d.granted.sum() == 5


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(1, 40), rch=st.floats(0, 1),
       c_ul=st.one_of(st.none(), st.integers(0, 80)), c_dl=st.one_of(st.none(), st.integers(0, 80)),
       name=st.sampled_from(sorted(SCHEDULERS)))
def test_air_budgets_never_exceeded(seed, n, rch, c_ul, c_dl, name):
    air = AirInterface(GRID, RadioConfig(c_ul=c_ul, c_dl=c_dl), name, rch, n, seed=seed % 1000)
    res, _ = run(air, 2, seed)
    for r in res:
        assert r.ul_grants.rbs.sum() <= air.c_ul and r.ul.attempted <= air.k
        assert r.dl_grants.rbs.sum() <= air.c_dl
        assert not np.any(r.dl_grants.granted & ~r.ul.delivered)


@pytest.mark.parametrize("kw,field", [
    (dict(rch=1.5), "rch"), (dict(rch=-0.1), "rch"), (dict(num_agents=0), "num_agents"),
    (dict(fov=4), "fov"), (dict(scheduler_name="nope"), "scheduler"),
])
def test_bad_construction(kw, field):
    args = dict(grid=GRID, radio_config=None, scheduler_name="topk-snr", rch=0.5, num_agents=5)
    args.update(kw)
    with pytest.raises((RadioConfigError, SchedulerError), match=f"^{field}:"):
        AirInterface(**args)


def test_bad_step_input():
    air = AirInterface(GRID, None, "topk-snr", 0.5, 5, seed=0)
    rng = np.random.default_rng(0)
    with pytest.raises(RadioConfigError, match="^positions:"):
        air.grants(0, np.zeros(4, np.int64), np.zeros(5, np.int64), None, rng)
    with pytest.raises(RadioConfigError, match="^positions:"):
        air.grants(0, np.full(5, GRID.size), np.zeros(6, np.int64), None, rng)
    with pytest.raises(RadioConfigError, match="^peer_ptr:"):
        air.grants(0, positions(0, 5), np.zeros(5, np.int64), None, rng)


def test_default_radio_makes_communication_matter():
    """Near the AP in LoS a 2-peer UL packet almost always gets through on one RB; far in NLoS
    it often does not (DESIGN: radio defaults)."""
    from services.radio.fbl import mean_success_rayleigh
    from services.radio.snr_field import SnrField

    p = SHARED_MAPS / "den312d.map"
    if not p.is_file():
        pytest.skip(f"benchmark map {p} not found")
    g = resolve_map(str(p))
    f = SnrField(g, RadioConfig(), 0)
    free = g.free_cells
    los = f.los.ravel()[free]
    d = f.distance_m.ravel()[free]
    ps = mean_success_rayleigh(f.snr_ul[free], ul_bits(2), 1080)
    assert ps[los & (d <= 10)].min() >= 0.98
    assert np.median(ps[~los & (d >= 25)]) < 0.5
    many = mean_success_rayleigh(f.snr_ul[free], ul_bits(10), 1080)
    assert np.median(many) < 0.1
