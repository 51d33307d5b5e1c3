"""``hybrid-plan``: the cloud plans on its belief (cloud_server/plan_on_belief.py).

Pins: the planner never sends two agents into one cell or a swap, nor into a cell another known
agent's expected move claims (property test over random small worlds); the DL set never exceeds
C_DL and is deterministic for a seed; the action mask drops exactly the gated DL; with r_ch 0
``hybrid-plan`` is ``local-gru`` action for action; lockstep service mode equals batch mode; the
controller's defaults (intent ULs, a binding DL budget, a DL of one row) and bad input.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cloud_server.plan_on_belief import (CLUSTER_RADIUS, DENSITY_HI, DENSITY_LO, claim_conflicts, cluster_scores,
                                         plan_on_belief)
from services.bus import packets
from services.mapf.controller import CloudView
from services.mapf.grid import ConfigError, Grid
from services.mapf.heuristics import DistanceCache
from services.mapf.maps import empty_map, random_map
from services.mapf.pibt import Pibt
from services.radio.config import RadioConfig
from services.runner.batch import BatchRun, run_batch
from services.runner.config import RunConfig

pytestmark = pytest.mark.timeout(300)


def _world(seed: int, n: int, h: int = 8, w: int = 8):
    grid = random_map(h, w, 0.15, seed)
    rng = np.random.default_rng(seed)
    free = np.flatnonzero(~grid.obstacles.ravel())
    n = min(n, len(free) // 2)
    pos = rng.choice(free, n, replace=False).astype(np.int64)
    goals = rng.choice(free, n).astype(np.int64)
    return grid, rng, pos, goals, n


def _legal_intents(grid: Grid, pos, rng) -> np.ndarray:
    nbr = grid.neighbors[pos]
    out = np.zeros(len(pos), np.int64)
    for k in range(len(pos)):
        legal = np.flatnonzero(nbr[k] >= 0)
        out[k] = rng.choice(legal)
    return out


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), n=st.integers(2, 14), c_dl=st.integers(0, 14),
       frac_answer=st.floats(0.0, 1.0), frac_intent=st.floats(0.0, 1.0))
def test_sent_dls_never_collide_with_each_other_or_with_claims(seed, n, c_dl, frac_answer, frac_intent):
    grid, rng, pos, goals, n = _world(seed, n)
    intents = np.where(rng.random(n) < frac_intent, _legal_intents(grid, pos, rng), -1)
    answer = rng.random(n) < frac_answer
    view = CloudView(3, pos.copy(), np.full(n, 3), goals, answer.copy(), answer.copy(), None, intents)
    pibt = Pibt(grid, n, DistanceCache(grid), seed)
    res = plan_on_belief(pibt, view, c_dl, rng.random(n))
    nbr = grid.neighbors
    # The DL set: within the budget, only candidates (answerable, intent arrived)
    assert res.send.sum() <= c_dl
    assert not (res.send & ~(answer & (intents >= 0))).any()
    # What every agent does: a sent DL's action, else the expected move (the intent or the prediction)
    nxt = res.expected.copy()
    s = np.flatnonzero(res.send)
    nxt[s] = nbr[pos[s], res.actions[s]]
    assert (nbr[pos[s], res.actions[s]] >= 0).all()  # a legal move
    assert (nxt[s] != res.expected[s]).all()  # a DL is sent only where it changes the move
    others = np.ones(n, bool)
    for i in s:
        others[:] = True
        others[i] = False
        claim = np.where(others, nxt, -1)
        assert nxt[i] not in claim, "a DL into a claimed cell"
        j = np.flatnonzero(pos == nxt[i])
        assert not (len(j) and j[0] != i and nxt[j[0]] == pos[i]), "a DL that swaps"
    # A candidate without a DL keeps its own intent as its action
    c = res.candidates & ~res.send
    assert (res.actions[c] == intents[c]).all()


def test_deterministic_for_a_seed_and_within_budget():
    grid, rng, pos, goals, n = _world(4, 14)
    intents = _legal_intents(grid, pos, rng)
    answer = np.ones(n, bool)
    out = []
    for _ in range(2):
        pibt = Pibt(grid, n, DistanceCache(grid), 11)
        view = CloudView(0, pos.copy(), np.zeros(n, np.int64), goals, answer, answer, None, intents)
        r = plan_on_belief(pibt, view, 3, np.full(n, 0.9))
        out.append((r.actions.tolist(), r.send.tolist(), r.scores.tolist()))
        assert r.send.sum() <= 3
    assert out[0] == out[1]


def _cluster_by_hand(obstacles, pos, known, agents, w, radius, lo, hi):
    """Step 3b cell by cell: each positive score plus lam x the other agents' scores in its window."""
    h, wd = obstacles.shape
    out = w.astype(np.float64).copy()
    for i in agents:
        if w[i] <= 0:
            out[i] = 0.0
            continue
        r, c = divmod(int(pos[i]), wd)
        window = {rr * wd + cc for rr in range(max(0, r - radius), min(h, r + radius + 1))
                  for cc in range(max(0, c - radius), min(wd, c + radius + 1))}
        free = sum(not obstacles.ravel()[x] for x in window)
        rho = sum(1 for j in range(len(pos)) if known[j] and pos[j] in window) / max(free, 1)
        lam = min(1.0, max(0.0, (rho - lo) / (hi - lo)))
        out[i] = w[i] + lam * sum(w[j] for j in agents if j != i and pos[j] in window)
    return out


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 40), h=st.integers(3, 12), wd=st.integers(3, 12),
       radius=st.integers(1, 3))
def test_cluster_scores_equal_the_window_sums_by_hand(seed, n, h, wd, radius):
    grid = random_map(h, wd, 0.2, seed)
    rng = np.random.default_rng(seed)
    free = np.flatnonzero(~grid.obstacles.ravel())
    n = min(n, len(free))
    pos = rng.choice(free, n, replace=False).astype(np.int64)
    known = rng.random(n) < 0.9
    agents = np.flatnonzero(known & (rng.random(n) < 0.7))
    w = np.where(rng.random(n) < 0.3, 0.0, rng.random(n) * 3)
    got = cluster_scores(grid.obstacles, pos, known, agents, w, radius, DENSITY_LO, DENSITY_HI)
    want = _cluster_by_hand(grid.obstacles, pos, known, agents, w, radius, DENSITY_LO, DENSITY_HI)
    # summed-area tables add in another order than the loop: equal to rounding
    np.testing.assert_allclose(got[agents], want[agents], rtol=1e-9, atol=1e-9)
    rest = np.setdiff1d(np.arange(n), agents)
    assert (got[rest] == w[rest]).all()  # only the given agents' scores change


def test_cluster_scores_leave_a_sparse_fleet_alone_and_rank_a_dense_cluster_first():
    obstacles = np.zeros((16, 16), bool)
    # sparse: three agents far apart, density 1/25 in every window -> the scores unchanged
    pos = np.array([0, 8 * 16 + 8, 15 * 16 + 15], np.int64)
    w = np.array([1.0, 2.0, 0.5])
    out = cluster_scores(obstacles, pos, np.ones(3, bool), np.arange(3), w)
    assert out.tolist() == w.tolist()
    # a 3 x 3 block of disagreeing candidates (density 9/25 > DENSITY_HI in the centre's window) and an
    # isolated agent with twice their own score: the block's centre gains its 8 neighbours' scores
    block = [(r * 16 + c) for r in range(2, 5) for c in range(2, 5)]
    pos = np.array(block + [12 * 16 + 12], np.int64)
    w = np.array([1.0] * 9 + [2.0])
    out = cluster_scores(obstacles, pos, np.ones(10, bool), np.arange(10), w)
    assert CLUSTER_RADIUS == 2
    assert out[4] == 1.0 + 8.0  # the centre: lam = 1
    assert out[9] == 2.0  # isolated: lam = 0
    assert (out[:9] > out[9]).all()  # every block agent's window is dense enough to outrank it
    # a score of 0 (no disagreement) stays 0 however dense
    w[4] = 0.0
    assert cluster_scores(obstacles, pos, np.ones(10, bool), np.arange(10), w)[4] == 0.0


def test_clustering_changes_nothing_when_the_budget_grants_every_candidate():
    grid, rng, pos, goals, n = _world(7, 14)
    intents = _legal_intents(grid, pos, rng)
    answer = np.ones(n, bool)
    view = CloudView(0, pos.copy(), np.zeros(n, np.int64), goals, answer, answer, None, intents)
    got = []
    for cluster in (True, False):
        r = plan_on_belief(Pibt(grid, n, DistanceCache(grid), 3), view, n, np.full(n, 0.9), cluster=cluster)
        got.append((r.actions.tolist(), r.send.tolist()))
    assert got[0] == got[1]


def test_action_mask_drops_exactly_the_gated_dl():
    # A dead end: agent 0 at (0,0) in a 1x3 corridor ... agent 1 (unconnected) at (0,1) moves into
    # (0,0) (its intent); agent 0's intent is the swap into (0,1). PIBT can only keep agent 0 where it
    # is, a cell agent 1 claims: that DL is masked and agent 0 does its intent.
    grid = Grid(np.array([[0, 0, 0]], bool))
    pos = np.array([0, 1], np.int64)
    goals = np.array([2, 0], np.int64)
    left, right = 3, 4  # action indices: 0 stay, 1 up, 2 down, 3 left, 4 right
    assert grid.neighbors[1, left] == 0 and grid.neighbors[0, right] == 1
    intents = np.array([right, left], np.int64)
    answer = np.array([True, False])
    view = CloudView(0, pos, np.zeros(2, np.int64), goals, answer, answer, None, intents)
    res = plan_on_belief(Pibt(grid, 2, DistanceCache(grid), 0), view, 1, np.ones(2))
    assert res.masked.tolist() == [True, False] and not res.send.any()
    assert res.actions[0] == right and res.scores[0] == 0.0
    # claim_conflicts itself: a vertex claim and a swap are conflicts, a free cell is not
    claims = np.array([-1, 0])
    assert claim_conflicts(pos, np.array([0, 0]), np.array([0]), claims, 3)[0]  # stay where 1 moves in
    assert claim_conflicts(pos, np.array([1, 0]), np.array([0]), claims, 3)[0]  # swap with 1
    assert not claim_conflicts(pos, np.array([1, 2]), np.array([0]), np.array([-1, 2]), 3)[0]


@pytest.mark.parametrize("seed,n", [(3011, 14), (3177, 10), (3265, 14), (3575, 10)])
def test_mask_reaches_a_fixpoint_when_a_masked_intent_claims_a_kept_dl(seed, n):
    # Worlds where the first, priority-ordered mask pass keeps a DL and later masks a lower-priority
    # agent whose intent claims that DL's cell (or swaps with it): before the fixpoint, one agent
    # was masked and the kept DL collided with the masked agent's intent.
    grid, rng, pos, goals, n = _world(seed, n)
    intents = np.where(rng.random(n) < 0.8, _legal_intents(grid, pos, rng), -1)
    answer = rng.random(n) < 0.7
    view = CloudView(3, pos.copy(), np.full(n, 3), goals, answer.copy(), answer.copy(), None, intents)
    res = plan_on_belief(Pibt(grid, n, DistanceCache(grid), seed), view, n, rng.random(n))
    assert res.masked.sum() == 2  # the first pass's mask and the one the fixpoint adds
    nbr = grid.neighbors
    nxt = res.expected.copy()
    s = np.flatnonzero(res.send)
    nxt[s] = nbr[pos[s], res.actions[s]]
    for i in s:
        assert nxt[i] not in np.delete(nxt, i), "a DL into a claimed cell"
        j = np.flatnonzero(pos == nxt[i])
        assert not (len(j) and j[0] != i and nxt[j[0]] == pos[i]), "a DL that swaps"


def test_rch_0_is_local_gru_action_for_action():
    cfg = dict(map="gen:random:16x16:0.2:seed=2", agents=20, steps=20, seed=3, rch=0.0)
    acts = {}
    for c in ("hybrid-plan", "local-gru"):
        run = BatchRun(RunConfig(controller=c, **cfg))
        acts[c] = []
        while not run.done:
            acts[c].append(run.step().actions.copy())
    assert all((a == b).all() for a, b in zip(acts["hybrid-plan"], acts["local-gru"]))


def test_defaults_intents_binding_budget_one_row_dl():
    cfg = RunConfig(controller="hybrid-plan", agents=32, steps=6, seed=0, rch=1.0).validate()
    assert cfg.ul_content == "intents" and cfg.radio["dl_budget"] == "binding"
    assert RunConfig(controller="pibt").validate().ul_content == "paper"  # every other: the paper's UL
    assert RunConfig(controller="hybrid-plan", ul_content="paper").validate().ul_content == "paper"  # the run wins
    assert RunConfig(controller="hybrid-plan", radio={"dl_budget": "k_o"}).validate().radio["dl_budget"] == "k_o"
    run = BatchRun(cfg)
    c_dl = RadioConfig(dl_budget="binding").budgets(32, 1.0)[2]
    while not run.done:
        rec = run.step()
        assert rec.link.dl_granted.sum() <= c_dl
    assert run.link.cloud.c_dl == c_dl == 8
    s = run.summary()
    assert s["cloud"]["hybrid_plan"]["steps"] == 6 and s["cloud"]["hybrid_plan"]["dl_meant"] > 0


def test_dl_packet_is_one_row():
    from cloud_server.core import dl_packets
    from cloud_server.hybrid_plan import HybridPlan

    grid = random_map(8, 8, 0.1, 1)
    ctl = HybridPlan()
    ctl.reset(grid, 4, DistanceCache(grid), 0)
    free = np.flatnonzero(~grid.obstacles.ravel())[:4].astype(np.int64)
    intents = np.zeros(4, np.int64)
    answer = np.ones(4, bool)
    view = CloudView(0, free, np.zeros(4, np.int64), free[::-1].copy(), answer, answer, None, intents)
    out = dl_packets(0, ctl, view, {0: np.array([1, 2]), 1: np.array([0])})
    for a, data in out.items():
        assert packets.decode_dl(data).agent_ids.tolist() == [a]


def test_lockstep_service_equals_batch(tmp_path):
    from services.runner.service import run_service

    cfg = dict(agents=24, steps=15, seed=5, edge_processes=2, controller="hybrid-plan", rch=0.75)
    b = run_batch(RunConfig(**cfg))
    s = run_service(RunConfig(mode="service", lockstep=True, **cfg), run_dir=tmp_path / "svc")
    assert s["tnct"] == b["tnct"] and s["events"] == b["events"]
    for k in ("attempted", "delivered", "lost_fbl"):
        assert s["packets"][k] == b["packets"][k], k
    assert b["packets"]["dl"]["delivered"] > 0


def test_bad_input_names_the_field():
    with pytest.raises(ConfigError, match="^ul_content: "):
        RunConfig(controller="hybrid-plan", ul_content="hidden").validate()
    with pytest.raises(ConfigError, match="^radio.c_dl: "):
        RunConfig(controller="hybrid-plan", agents=20, rch=0.5, radio={"c_dl": 11}).validate()
