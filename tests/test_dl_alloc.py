"""Event-aware DL allocation, priorities and conflict gating (cloud_server/dl_alloc.py)."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from cloud_server.dl_alloc import (DEFAULT_OMEGA, DL_ALLOCATORS, DlInputs, Priorities, ScoreDl, SnrDl, dl_scores,
                                   footprints, gate_crops, grant, make_dl_allocator, phi, refinement_kl)


def _inputs(n, seed=0, **over):
    rng = np.random.default_rng(seed)
    kw = dict(p_dl=rng.random(n), eligible=np.ones(n, bool), rbs=np.ones(n, np.int64), rho=rng.random((n, 4)),
              sigma=rng.random((n, 4)), local=rng.normal(size=(n, 5)), residual=rng.normal(size=(n, 5)),
              mask=np.ones((n, 5), bool), kappa=None)
    kw.update(over)
    return DlInputs(**kw)


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 40), st.integers(0, 2**31 - 1), st.integers(0, 12), st.integers(0, 30),
       st.sampled_from(["score", "snr"]))
def test_never_exceeds_c_dl_or_the_rb_budget(n, seed, c_dl, budget, name):
    rng = np.random.default_rng(seed)
    eligible = rng.random(n) < 0.7
    assume(eligible.any())
    rbs = rng.integers(1, 5, n)
    inp = _inputs(n, seed, eligible=eligible, rbs=rbs, kappa=rng.permutation(n))
    g = make_dl_allocator(name).allocate(inp, c_dl, budget)
    assert g.granted.sum() <= c_dl
    assert g.rbs.sum() <= budget
    assert not (g.granted & ~eligible).any()
    np.testing.assert_array_equal(g.rbs, np.where(g.granted, rbs, 0))
    if g.granted.sum() < c_dl:  # greedy: every eligible agent left out did not fit when its turn came
        left = eligible & ~g.granted
        assert (rbs[left] > budget - g.rbs.sum()).all()


def test_grant_ranks_by_key_with_id_tie_break_and_skips_what_does_not_fit():
    key = np.array([0.5, 0.9, 0.5, np.nan, 0.9, 0.1])
    g = grant(key, np.ones(6, bool), np.array([1, 1, 1, 1, 1, 1]), 3, 10)
    np.testing.assert_array_equal(g.order, [1, 4, 0, 2, 5, 3])  # ties by id, NaN last
    np.testing.assert_array_equal(np.flatnonzero(g.granted), [0, 1, 4])
    g = grant(key, np.ones(6, bool), np.array([1, 3, 1, 1, 1, 1]), 3, 3)  # agent 1 needs 3 RBs: it fits alone
    np.testing.assert_array_equal(np.flatnonzero(g.granted), [1])
    g = grant(key, np.ones(6, bool), np.array([1, 4, 1, 1, 1, 1]), 3, 3)  # now it does not: skipped
    np.testing.assert_array_equal(np.flatnonzero(g.granted), [0, 2, 4])


def test_deterministic_for_a_seed():
    n = 50
    w = np.random.default_rng(1).random(n)
    a, b, c = Priorities(n, 4, 11), Priorities(n, 4, 11), Priorities(n, 4, 12)
    for t in range(12):
        assert a.update(t, w) == b.update(t, w) == c.update(t, w) == (t % 4 == 0)
        np.testing.assert_array_equal(a.kappa, b.kappa)
    assert sorted(a.kappa) == list(range(n))
    assert not np.array_equal(a.kappa, c.kappa)
    inp = _inputs(n, 3, kappa=a.kappa, rbs=np.random.default_rng(3).integers(1, 4, n))
    g1, g2 = ScoreDl().allocate(inp, 8, 14), ScoreDl().allocate(inp, 8, 14)
    np.testing.assert_array_equal(g1.granted, g2.granted)
    np.testing.assert_array_equal(g1.order, g2.order)


def test_priorities_are_drawn_in_proportion_to_the_weights():
    p = Priorities(3, 1, 0)
    first = np.zeros(3)
    for t in range(6000):
        p.update(t, np.array([3.0, 1.0, 0.0]))
        first[np.argmin(p.kappa)] += 1
        assert p.kappa[2] == 2  # weight 0: always last
    assert first[0] / 6000 == pytest.approx(0.75, abs=0.02)


def test_zero_residual_gives_zero_kl_zero_score_and_ranks_last():
    n = 6
    inp = _inputs(n, 4, rbs=np.ones(n, np.int64))
    res = inp.residual.copy()
    res[[1, 3]] = 0.0
    res[5] = 2.5  # constant over the legal actions: no change in the distribution either
    inp.residual = res
    dd = refinement_kl(inp.local, inp.residual, inp.mask)
    assert dd[1] == 0.0 and dd[3] == 0.0 and dd[5] == pytest.approx(0.0, abs=1e-12)
    assert (dd[[0, 2, 4]] > 0).all()
    s = dl_scores(inp)
    assert s[1] == 0.0 and s[3] == 0.0
    g = ScoreDl().allocate(inp, n, n)
    assert set(g.order[-3:]) == {1, 3, 5} and set(g.order[:3]) == {0, 2, 4}
    g = ScoreDl(positive_only=True).allocate(inp, n, n)
    np.testing.assert_array_equal(np.flatnonzero(g.granted), [0, 2, 4])


def test_kl_ignores_illegal_actions():
    local = np.array([[0.0, 1.0, 2.0, 0.5, -1.0]])
    mask = np.array([[True, True, False, True, False]])
    res = np.array([[0.0, 0.0, 9.0, 0.0, -7.0]])  # only on illegal actions
    assert refinement_kl(local, res, mask)[0] == 0.0
    res = np.array([[0.0, 1.0, 0.0, 0.0, 0.0]])
    p = np.exp([0.0, 1.0, 0.5]); p /= p.sum()
    q = np.exp([0.0, 2.0, 0.5]); q /= q.sum()
    assert refinement_kl(local, res, mask)[0] == pytest.approx(float((p * np.log(p / q)).sum()), rel=1e-12)


def test_vertex_and_edge_risk_outrank_wait_only_risk():
    n = 4
    rho = np.zeros((n, 4))
    rho[0, 3] = 0.8  # wait only
    rho[1, 0] = 0.8  # vertex
    rho[2, 2] = 0.8  # wall
    rho[3, 1] = 0.8  # edge
    same = dict(p_dl=np.full(n, 0.9), rho=rho, sigma=np.full((n, 4), 0.5),
                local=np.zeros((n, 5)), residual=np.tile([0.0, 1.0, 0.0, 0.0, 0.0], (n, 1)))
    g = ScoreDl().allocate(_inputs(n, 0, **same), 2, 10)
    np.testing.assert_array_equal(np.flatnonzero(g.granted), [1, 3])
    np.testing.assert_array_equal(g.order, [1, 3, 0, 2])  # wait and wall tie (0.25 each): by id
    assert DEFAULT_OMEGA == (1.0, 1.0, 0.25, 0.25)


def test_phi_down_weights_high_priority_agents():
    np.testing.assert_allclose(phi(np.array([0, 1, 2]), 3), [0.5, 2 / 3, 1.0])
    same = dict(p_dl=np.full(2, 0.9), rho=np.full((2, 4), 0.5), sigma=np.full((2, 4), 0.5),
                local=np.zeros((2, 5)), residual=np.tile([0.0, 1.0, 0.0, 0.0, 0.0], (2, 1)))
    g = ScoreDl().allocate(_inputs(2, 0, kappa=np.array([0, 1]), **same), 1, 10)
    np.testing.assert_array_equal(np.flatnonzero(g.granted), [1])  # the lower-priority agent gets the DL


def test_snr_allocator_ranks_by_p_dl_and_is_selectable():
    inp = _inputs(5, 0, p_dl=np.array([0.2, 0.9, 0.5, 0.9, 0.1]), eligible=np.array([1, 1, 1, 0, 1], bool))
    g = SnrDl().allocate(inp, 2, 10)
    np.testing.assert_array_equal(np.flatnonzero(g.granted), [1, 2])  # agent 3's UL was not delivered
    assert set(DL_ALLOCATORS) == {"score", "snr"} and isinstance(make_dl_allocator("snr"), SnrDl)
    with pytest.raises(ValueError, match="unknown"):
        make_dl_allocator("nope")


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="rho"):
        dl_scores(_inputs(3, 0, rho=np.full((3, 4), 1.5)))
    with pytest.raises(ValueError, match="rbs"):
        ScoreDl().allocate(_inputs(3, 0, rbs=np.zeros(3, np.int64)), 1, 1)
    with pytest.raises(ValueError, match="kappa"):
        phi(np.array([0, 5]), 2)


# ---------------------------------------------------------------------------- conflict gating
def _gating_case():
    from cloud_server.context import Rollout, channel_names

    w = 9
    cell = lambda r, c: r * w + c  # noqa: E731
    ids = np.array([0, 1, 2])
    anchors = np.array([cell(4, 4), cell(4, 6), cell(2, 4)])
    big_r, hz = 1, 1
    b = np.zeros((hz + 1, 3, 3, 3), np.float32)
    b[0, :, 1, 1] = 1.0
    b[1, 0, 1, 1] = 1.0  # agent 0 stays
    b[1, 1, 1, 1], b[1, 1, 1, 0], b[1, 1, 0, 1] = 0.5, 0.45, 0.05  # agent 1: (4,6) and (4,5); (3,6) below tau
    b[1, 2, 1, 1], b[1, 2, 2, 1] = 0.1, 0.9  # agent 2: (2,4) and (3,4)
    ro = Rollout(0, ids, anchors, np.zeros(3, np.int64), np.zeros(3, np.int64), big_r, b, np.zeros((3, 5), np.float32),
                 np.ones((3, 5), bool), np.zeros(3, np.int64), np.ones(3, bool), 0)
    chans = channel_names(hz)
    k = 5
    rng = np.random.default_rng(0)
    x = rng.random((2, len(chans), k, k)).astype(np.float32)
    x[:, 0] = 0.0
    x[0, 0, 0, 0] = 1.0  # a real obstacle in agent 0's crop
    return ro, chans, x, w


def test_gating_removes_exactly_the_higher_priority_footprint_cells():
    ro, chans, x, w = _gating_case()
    kappa = np.array([1, 0, 2])  # agent 1 first, then 0, then 2
    fp = footprints(ro, 0.1)
    assert fp[1].sum() == 2 and fp[2].sum() == 2
    out = gate_crops(x, np.array([0, 1]), ro, kappa, w, chans, tau=0.1, ignore_lower=False)
    changed = (out[0] != x[0]).any(axis=0)
    want = np.zeros((5, 5), bool)
    want[2, 3] = want[2, 4] = True  # (4,5) and (4,6) in the crop centred on (4,4)
    np.testing.assert_array_equal(changed, want)
    for c, v in zip(chans, (1.0, 0.0, 1.0, 0.0, 0.0, 0.0)):
        assert (out[0, chans.index(c)][want] == v).all()
    np.testing.assert_array_equal(out[1], x[1])  # the highest-priority agent sees no gated cell
    assert out is not x and np.array_equal(x[0, 0, 0, 0], 1.0)


def test_gating_ignores_lower_priority_mass_and_never_gates_the_centre():
    ro, chans, x, w = _gating_case()
    out = gate_crops(x[:1], np.array([0]), ro, np.array([1, 0, 2]), w, chans, tau=0.1, ignore_lower=True)
    o0, o1 = chans.index("others_0"), chans.index("others_1")
    # Agent 2 (lower) stands at (2,4) -> crop (0,2) at t and moves to (3,4) -> crop (1,2) at t+1.
    assert out[0, o0, 0, 2] == pytest.approx(max(x[0, o0, 0, 2] - 1.0, 0.0))
    assert out[0, o1, 1, 2] == pytest.approx(max(x[0, o1, 1, 2] - 0.9, 0.0), abs=1e-6)
    assert out[0, o1, 0, 2] == pytest.approx(max(x[0, o1, 0, 2] - 0.1, 0.0), abs=1e-6)
    # A higher-priority agent whose footprint covers agent 0's own cell: the centre stays free.
    ro.belief[1, 1, 1, 0] = 0.0
    ro.belief[1, 1, 1, 1] = 0.0
    ro.belief[0, 1] = 0.0
    ro.anchors[1] = 4 * w + 5
    ro.belief[:, 1, 1, 0] = 0.9  # (4,4): agent 0's cell
    ro.belief[:, 1, 1, 1] = 0.5  # (4,5)
    out = gate_crops(x[:1], np.array([0]), ro, np.array([1, 0, 2]), w, chans, tau=0.1, ignore_lower=False)
    changed = (out[0] != x[0]).any(axis=0)
    assert not changed[2, 2] and changed[2, 3] and changed.sum() == 1


def test_gating_lines_up_with_a_real_fused_context():
    """On a ContextBuilder's own crops: the highest-priority agent, ignoring all the lower ones, sees
    no other mass; the lowest-priority one gets exactly every other footprint (in the map) gated."""
    import torch

    torch.set_num_threads(1)
    from tests.helpers import random_cloud_context

    grid, mirror, view, ctx, rng = random_cloud_context()
    n = len(view.goals)
    ro, w, k = ctx.rollout, grid.width, ctx.x.shape[-1]
    a = 0
    g0 = int(ctx.agents[a])
    kappa = np.arange(n)
    kappa[[0, g0]] = kappa[[g0, 0]]  # g0 first
    out = gate_crops(ctx.x, ctx.agents, ro, kappa, w, ctx.channels, tau=2.0, ignore_lower=True)  # tau 2: no footprint
    others = [ctx.channels.index(c) for c in ctx.channels if c.startswith("others_")]
    assert ctx.x[a, others].sum() > 0.5  # there was other mass to remove
    assert np.abs(out[a, others]).max() < 1e-5
    np.testing.assert_array_equal(out[a, :others[0]], ctx.x[a, :others[0]])
    # g0 last: every other rolled agent's footprint is a hard obstacle in g0's crop.
    kappa = n - 1 - kappa
    out = gate_crops(ctx.x, ctx.agents, ro, kappa, w, ctx.channels, tau=0.1, ignore_lower=False)
    fp = footprints(ro, 0.1)
    union = np.zeros(grid.size, bool)
    big_r = ro.radius
    for j, gj in enumerate(ro.ids):
        if gj == g0:
            continue
        r0, c0 = ro.anchors[j] // w - big_r, ro.anchors[j] % w - big_r
        for y, x in zip(*np.nonzero(fp[j])):
            rr, cc = r0 + y, c0 + x
            if 0 <= rr < grid.height and 0 <= cc < w:
                union[rr * w + cc] = True
    row = int(np.flatnonzero(ro.ids == g0)[0])
    ar, ac = ro.anchors[row] // w, ro.anchors[row] % w
    want = np.zeros((k, k), bool)
    for yy in range(k):
        for xx in range(k):
            rr, cc = ar - k // 2 + yy, ac - k // 2 + xx
            if 0 <= rr < grid.height and 0 <= cc < w and not grid.obstacles[rr, cc]:
                want[yy, xx] = union[rr * w + cc]
    want[k // 2, k // 2] = False
    assert want.any()
    np.testing.assert_array_equal((out[a] != ctx.x[a]).any(axis=0), want)
    assert (out[a, 0][want] == 1.0).all()
