"""The execution kernel and arbitration, driven directly through ``kernel_step``.

Hand-built positions and intents pin down every rule DESIGN.md fixes (swap, vertex, blocked
chains, rotation cycles, walls, the kernel's slips); a plain-Python transcription of those rules
is compared with the compiled kernel on random cases (hypothesis); statistical tests check the
outcome frequencies against ε and that the vertex winner is uniform.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st
from scipy.stats import chisquare

from services.mapf.grid import BACK, DELTAS, DOWN, LEFT, RIGHT, SIDES, STAY, UP, Grid
from services.mapf.kernel import (EV_BLOCKED, EV_EDGE, EV_SLIP, EV_VERTEX, EV_WALL, WAIT_BLOCKED, WAIT_EDGE,
                                  WAIT_GOAL, WAIT_INTENT, WAIT_KERNEL, WAIT_NONE, WAIT_VERTEX, WAIT_WALL,
                                  kernel_outcome_probs, kernel_step)
from services.mapf.maps import empty_map, random_map


def run_kernel(nbr, pos, intents, goals=None, eps=(0.0, 0.0, 0.0), u_kernel=None, u_side=None, u_prio=None):
    """One kernel step on hand-built state; returns (new_pos, events, wait, occ)."""
    pos = np.asarray(pos, np.int64)
    n = len(pos)
    size = nbr.shape[0]
    intents = np.asarray(intents, np.int64)
    goals = np.full(n, -1, np.int64) if goals is None else np.asarray(goals, np.int64)
    u_kernel = np.full(n, 0.999) if u_kernel is None else np.asarray(u_kernel, np.float64)
    u_side = np.full(n, 0.25) if u_side is None else np.asarray(u_side, np.float64)
    u_prio = np.linspace(0.1, 0.9, n) if u_prio is None else np.asarray(u_prio, np.float64)
    occ = np.full(size, -1, np.int64)
    occ[pos] = np.arange(n)
    scratch = np.full(size, -1, np.int64)
    new_pos = np.empty(n, np.int64)
    events = np.empty(n, np.uint8)
    wait = np.empty(n, np.uint8)
    kernel_step(pos, intents, goals, u_kernel, u_side, u_prio, nbr, *map(float, eps), occ, scratch, new_pos, events,
                wait)
    assert (scratch == -1).all(), "scratch must be left all -1"
    expect = np.full(size, -1, np.int64)
    expect[new_pos] = np.arange(n)
    assert np.array_equal(occ, expect), "occupancy must follow the new positions"
    return new_pos, events, wait, occ


def cells(grid: Grid, *rcs):
    return [grid.cell(r, c) for r, c in rcs]


G = empty_map(6, 6)


# ------------------------------------------------------------------------------------ single rules
def test_free_moves_and_stay_intents():
    pos = cells(G, (2, 2), (0, 0), (4, 4), (5, 0))
    new, ev, wt, _ = run_kernel(G.neighbors, pos, [UP, STAY, LEFT, STAY], goals=[-1, -1, -1, pos[3]])
    assert new.tolist() == cells(G, (1, 2), (0, 0), (4, 3), (5, 0))
    assert ev.tolist() == [0, 0, 0, 0]
    assert wt.tolist() == [WAIT_NONE, WAIT_INTENT, WAIT_NONE, WAIT_GOAL]


def test_wall_and_outside_bounce_to_stay():
    g = Grid(np.array([[0, 1, 0], [0, 0, 0]], bool))
    pos = [g.cell(0, 0), g.cell(1, 2)]
    new, ev, wt, _ = run_kernel(g.neighbors, pos, [RIGHT, DOWN])  # into an obstacle; off the map
    assert new.tolist() == pos
    assert ev.tolist() == [EV_WALL, EV_WALL]
    assert wt.tolist() == [WAIT_WALL, WAIT_WALL]


def test_edge_swap_both_stay():
    a, b = cells(G, (2, 2), (2, 3))
    new, ev, wt, _ = run_kernel(G.neighbors, [a, b], [RIGHT, LEFT])
    assert new.tolist() == [a, b]
    assert ev.tolist() == [EV_EDGE, EV_EDGE]
    assert wt.tolist() == [WAIT_EDGE, WAIT_EDGE]


def test_follower_behind_a_swap_is_blocked():
    a, b, c = cells(G, (2, 2), (2, 3), (2, 1))
    new, ev, wt, _ = run_kernel(G.neighbors, [a, b, c], [RIGHT, LEFT, RIGHT])
    assert new.tolist() == [a, b, c]
    assert wt.tolist() == [WAIT_EDGE, WAIT_EDGE, WAIT_BLOCKED]
    assert ev[2] == EV_BLOCKED


@pytest.mark.parametrize("prio,winner", [([0.2, 0.7, 0.5], 0), ([0.9, 0.1, 0.5], 1), ([0.6, 0.7, 0.3], 2)])
def test_vertex_conflict_one_winner_by_priority(prio, winner):
    target = G.cell(2, 2)
    pos = cells(G, (1, 2), (2, 1), (3, 2))
    new, ev, wt, _ = run_kernel(G.neighbors, pos, [DOWN, RIGHT, UP], u_prio=prio)
    for i in range(3):
        assert ev[i] == EV_VERTEX  # every contender records the conflict
        assert new[i] == (target if i == winner else pos[i])
        assert wt[i] == (WAIT_NONE if i == winner else WAIT_VERTEX)


def test_vertex_loser_blocks_its_follower():
    # 0 and 1 contend for (2,2); 2 follows 1. 0 wins, so 1 stays and 2 is blocked.
    pos = cells(G, (1, 2), (2, 1), (2, 0))
    new, ev, wt, _ = run_kernel(G.neighbors, pos, [DOWN, RIGHT, RIGHT], u_prio=[0.1, 0.5, 0.9])
    assert new.tolist() == [G.cell(2, 2), pos[1], pos[2]]
    assert wt.tolist() == [WAIT_NONE, WAIT_VERTEX, WAIT_BLOCKED]
    assert ev.tolist() == [EV_VERTEX, EV_VERTEX, EV_BLOCKED]


def test_chain_follows_its_leader():
    # A train of 5 agents moving right along row 3, the leader into a free cell: all move.
    pos = cells(G, (3, 0), (3, 1), (3, 2), (3, 3), (3, 4))
    new, ev, wt, _ = run_kernel(G.neighbors, pos[::-1], [RIGHT] * 5)  # ids in reverse order
    assert new.tolist() == [p + 1 for p in pos[::-1]]
    assert (wt == WAIT_NONE).all() and (ev == 0).all()


@pytest.mark.parametrize("leader_intent,leader_wait", [(RIGHT, WAIT_WALL), (STAY, WAIT_INTENT), (UP, WAIT_EDGE)])
def test_chain_blocked_by_a_staying_leader(leader_intent, leader_wait):
    # A train along row 1 whose leader, at the right border, stays: it moves off the map, or it
    # intends to stay, or it tries to swap with the agent above it.
    row = 1
    pos = cells(G, (row, 2), (row, 3), (row, 4), (row, 5))
    intents = [RIGHT, RIGHT, RIGHT, leader_intent]
    extra_pos, extra_int = [], []
    if leader_intent == UP:  # the leader and the agent above it want to swap
        extra_pos, extra_int = [G.cell(row - 1, 5)], [DOWN]
    new, ev, wt, _ = run_kernel(G.neighbors, pos + extra_pos, intents + extra_int)
    assert new[:4].tolist() == pos
    assert wt[3] == leader_wait
    assert wt[:3].tolist() == [WAIT_BLOCKED] * 3
    assert all(e & EV_BLOCKED for e in ev[:3])


def test_rotation_cycle_of_four_moves():
    # 2x2 square rotating clockwise: (1,1)->right, (1,2)->down, (2,2)->left, (2,1)->up.
    pos = cells(G, (1, 1), (1, 2), (2, 2), (2, 1))
    new, ev, wt, _ = run_kernel(G.neighbors, pos, [RIGHT, DOWN, LEFT, UP])
    assert new.tolist() == [pos[1], pos[2], pos[3], pos[0]]
    assert (wt == WAIT_NONE).all() and (ev == 0).all()


def _ring(n_cells: int, tail: bool = False) -> np.ndarray:
    """A neighbour table for a directed ring of cells (action RIGHT goes to the next cell), with an
    optional extra cell whose RIGHT enters cell 0. Grid graphs are bipartite, so the 3-cycle of
    DESIGN.md can only be built on a hand-made table; the kernel takes any table."""
    size = n_cells + (1 if tail else 0)
    nbr = np.full((size, 5), -1, np.int64)
    nbr[:, STAY] = np.arange(size)
    for c in range(n_cells):
        nbr[c, RIGHT] = (c + 1) % n_cells
    if tail:
        nbr[n_cells, RIGHT] = 0
    return nbr


def test_rotation_cycle_of_three_moves():
    new, ev, wt, _ = run_kernel(_ring(3), [0, 1, 2], [RIGHT] * 3)
    assert new.tolist() == [1, 2, 0]
    assert (wt == WAIT_NONE).all() and (ev == 0).all()


def test_three_cycle_with_a_blocked_member_stays():
    # Agent 2 stays: the cycle is broken, 1 is blocked by 2, 0 by 1.
    new, ev, wt, _ = run_kernel(_ring(3), [0, 1, 2], [RIGHT, RIGHT, STAY])
    assert new.tolist() == [0, 1, 2]
    assert wt.tolist() == [WAIT_BLOCKED, WAIT_BLOCKED, WAIT_INTENT]


@pytest.mark.parametrize("tail_wins", [False, True])
def test_three_cycle_with_a_contender(tail_wins):
    # Cells 0-1-2 form a ring of agents; agent 3 on the tail cell also wants cell 0, which the
    # ring agent on cell 2 is entering. The vertex winner decides: if the ring agent wins, the
    # cycle rotates and the tail waits; if the tail wins, the ring agent on 2 stays and the ring
    # is a blocked chain behind it, so cell 0 never frees and the tail is blocked too.
    prio = [0.5, 0.5, 0.6, 0.1 if tail_wins else 0.9]
    new, ev, wt, _ = run_kernel(_ring(3, tail=True), [0, 1, 2, 3], [RIGHT] * 4, u_prio=prio)
    if tail_wins:
        assert new.tolist() == [0, 1, 2, 3]
        assert wt.tolist() == [WAIT_BLOCKED, WAIT_BLOCKED, WAIT_VERTEX, WAIT_BLOCKED]
    else:
        assert new.tolist() == [1, 2, 0, 3]
        assert wt.tolist() == [WAIT_NONE, WAIT_NONE, WAIT_NONE, WAIT_VERTEX]
    assert ev[2] & EV_VERTEX and ev[3] & EV_VERTEX


# ------------------------------------------------------------------------------------ the kernel K_eps
def test_stay_intent_is_deterministic():
    pos = cells(G, (2, 2), (4, 4))
    for eps in [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (0.3, 0.3, 0.4)]:
        for u in (0.0, 0.5, 0.99):
            new, ev, wt, _ = run_kernel(G.neighbors, pos, [STAY, STAY], eps=eps, u_kernel=[u, u], u_side=[u, u])
            assert new.tolist() == pos and ev.tolist() == [0, 0] and wt.tolist() == [WAIT_INTENT] * 2


@pytest.mark.parametrize("a", [UP, DOWN, LEFT, RIGHT])
def test_kernel_outcome_mapping(a):
    c = G.cell(2, 2)

    def after(eps, u, us=0.25):
        new, ev, wt, _ = run_kernel(G.neighbors, [c], [a], eps=eps, u_kernel=[u], u_side=[us])
        return new[0], ev[0], wt[0]

    def cell_of(action):
        return c + DELTAS[action, 0] * G.width + DELTAS[action, 1]

    assert after((0.0, 0.0, 0.0), 0.0) == (cell_of(a), 0, WAIT_NONE)  # forward
    assert after((0.5, 0.0, 0.0), 0.49) == (c, EV_SLIP, WAIT_KERNEL)  # slipped to stay
    assert after((0.5, 0.0, 0.0), 0.5) == (cell_of(a), 0, WAIT_NONE)
    assert after((0.0, 1.0, 0.0), 0.3, 0.49) == (cell_of(SIDES[a, 0]), EV_SLIP, WAIT_NONE)  # side, first
    assert after((0.0, 1.0, 0.0), 0.3, 0.5) == (cell_of(SIDES[a, 1]), EV_SLIP, WAIT_NONE)  # side, second
    assert after((0.2, 0.3, 0.4), 0.85) == (cell_of(BACK[a]), EV_SLIP, WAIT_NONE)  # back: [0.5, 0.9)
    assert after((0.2, 0.3, 0.4), 0.95) == (cell_of(a), 0, WAIT_NONE)


def test_slip_into_a_wall_bounces_to_stay():
    g = Grid(np.array([[1, 1, 1], [0, 0, 0], [1, 1, 1]], bool))  # a horizontal corridor
    c = g.cell(1, 1)
    new, ev, wt, _ = run_kernel(g.neighbors, [c], [RIGHT], eps=(0.0, 1.0, 0.0), u_kernel=[0.1])
    assert new[0] == c and ev[0] == EV_WALL | EV_SLIP and wt[0] == WAIT_WALL


def _lattice(h: int, w: int, spacing: int = 3):
    """Agents on a lattice: no two can ever interact (each target is private)."""
    g = empty_map(h, w)
    rr, cc = np.meshgrid(np.arange(1, h - 1, spacing), np.arange(1, w - 1, spacing), indexing="ij")
    return g, (rr * w + cc).ravel().astype(np.int64)


def test_kernel_frequencies_match_eps():
    eps = (0.1, 0.2, 0.15)
    g, pos = _lattice(150, 150)
    n = len(pos)
    rng = np.random.default_rng(12345)
    counts = {"forward": 0, "stay": 0, "side0": 0, "side1": 0, "back": 0}
    for rep in range(4):
        a = rng.integers(1, 5, n)
        u = rng.random((3, n))
        new, ev, wt, _ = run_kernel(g.neighbors, pos, a, eps=eps, u_kernel=u[0], u_side=u[1], u_prio=u[2])
        delta = new - pos
        step = {act: DELTAS[act, 0] * g.width + DELTAS[act, 1] for act in range(5)}
        got_side0 = delta == np.array([step[s] for s in SIDES[a, 0]])
        got_side1 = delta == np.array([step[s] for s in SIDES[a, 1]])
        counts["forward"] += int((delta == np.array([step[x] for x in a])).sum())
        counts["stay"] += int((delta == 0).sum())
        counts["side0"] += int(got_side0.sum())
        counts["side1"] += int(got_side1.sum())
        counts["back"] += int((delta == np.array([step[x] for x in BACK[a]])).sum())
        assert (wt[delta == 0] == WAIT_KERNEL).all()
        assert ((ev & EV_SLIP) > 0).sum() == (delta != np.array([step[x] for x in a])).sum()
    total = sum(counts.values())
    assert total == 4 * n
    p = kernel_outcome_probs(*eps)
    expected = np.array([p["forward"], p["stay"], p["side_each"], p["side_each"], p["back"]]) * total
    stat, pval = chisquare(np.array(list(counts.values())), expected)
    assert pval > 1e-3, (counts, expected)
    assert abs(counts["stay"] / total - 0.1) < 0.01


def test_vertex_winner_is_uniform():
    # Plus-shaped groups: four agents around a free centre all move into it; the group's winner
    # must be uniform over the four sides and over the agents' id order.
    g = empty_map(120, 120)
    centres = [(r, c) for r in range(2, 118, 5) for c in range(2, 118, 5)]
    pos, intents = [], []
    for r, c in centres:
        for (dr, dc), a in (((-1, 0), DOWN), ((1, 0), UP), ((0, -1), RIGHT), ((0, 1), LEFT)):
            pos.append(g.cell(r + dr, c + dc))
            intents.append(a)
    pos, intents = np.array(pos), np.array(intents)
    n = len(pos)
    rng = np.random.default_rng(2024)
    wins = np.zeros(4, np.int64)
    perm_wins = np.zeros(4, np.int64)
    for rep in range(5):
        order = rng.permutation(n)  # shuffle ids so "side" and "id order" are not the same thing
        new, ev, wt, _ = run_kernel(g.neighbors, pos[order], intents[order], u_prio=rng.random(n))
        moved = new != pos[order]
        side = np.arange(n)[order] % 4
        assert moved.sum() == len(centres)  # exactly one winner per centre
        assert (wt[~moved] == WAIT_VERTEX).all() and (ev & EV_VERTEX).all()
        wins += np.bincount(side[moved], minlength=4)
        # Rank of the winner's id among its group's ids.
        group = np.arange(n)[order] // 4
        ids = np.arange(n)
        for gi in np.unique(group):
            members = ids[group == gi]
            winner = members[moved[group == gi]][0]
            perm_wins[int(np.searchsorted(np.sort(members), winner))] += 1
    for w in (wins, perm_wins):
        assert chisquare(w).pvalue > 1e-3, w


# ------------------------------------------------------------------------------------ reference
def reference_step(nbr, pos, intents, goals, u_kernel, u_side, u_prio, eps):
    """DESIGN.md's rules, transcribed literally: realised action, bounce, swaps, vertex, then the
    greatest fixed point of 'a mover stays if the occupant of its target stays'."""
    n = len(pos)
    s0, s1, s2 = eps
    realised, events, wait = [], [0] * n, [0] * n
    for i in range(n):
        a = int(intents[i])
        if a == STAY:
            realised.append(STAY)
            wait[i] = WAIT_GOAL if pos[i] == goals[i] else WAIT_INTENT
            continue
        u = u_kernel[i]
        r = a
        if u < s0:
            r = STAY
        elif u < s0 + s1:
            r = int(SIDES[a, 1] if u_side[i] >= 0.5 else SIDES[a, 0])
        elif u < s0 + s1 + s2:
            r = int(BACK[a])
        if r != a:
            events[i] |= EV_SLIP
        realised.append(r)
        if r == STAY:
            wait[i] = WAIT_KERNEL
        elif nbr[pos[i], r] < 0:
            events[i] |= EV_WALL
            wait[i] = WAIT_WALL
    target = [int(nbr[pos[i], realised[i]]) if realised[i] != STAY and wait[i] == 0 else int(pos[i])
              for i in range(n)]
    movers = {i for i in range(n) if target[i] != pos[i]}
    at = {int(p): i for i, p in enumerate(pos)}
    swapped = {i for i in movers if at.get(target[i]) in movers and target[at[target[i]]] == pos[i]}
    for i in swapped:
        events[i] |= EV_EDGE
        wait[i] = WAIT_EDGE
    movers -= swapped
    by_cell: dict[int, list[int]] = {}
    for i in sorted(movers):
        by_cell.setdefault(target[i], []).append(i)
    for c, group in by_cell.items():
        if len(group) > 1:
            best = min(group, key=lambda i: (u_prio[i], i))
            for i in group:
                events[i] |= EV_VERTEX
                if i != best:
                    movers.discard(i)
                    wait[i] = WAIT_VERTEX
    changed = True
    while changed:
        changed = False
        for i in sorted(movers):
            o = at.get(target[i])
            if o is not None and o not in movers:
                movers.discard(i)
                events[i] |= EV_BLOCKED
                wait[i] = WAIT_BLOCKED
                changed = True
    new = [target[i] if i in movers else int(pos[i]) for i in range(n)]
    return new, events, wait


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), h=st.integers(1, 7), w=st.integers(1, 7), density=st.floats(0.0, 0.5),
       fill=st.floats(0.05, 1.0), eps=st.sampled_from([(0.0, 0.0, 0.0), (0.05, 0.05, 0.0), (0.2, 0.3, 0.2),
                                                        (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)]),
       ties=st.booleans(), cycles=st.integers(0, 3))
def test_kernel_matches_the_reference_and_keeps_invariants(seed, h, w, density, fill, eps, ties, cycles):
    rng = np.random.default_rng(seed)
    grid = random_map(h, w, density, seed)
    free = grid.free_cells
    assume(len(free) > 0)
    n = max(1, int(round(fill * len(free))))
    pos = rng.choice(free, n, replace=False).astype(np.int64)
    intents = rng.integers(0, 5, n)
    # Plant rotation cycles (random intents almost never make one): a 2x2 block of free cells,
    # occupied, turning clockwise or counter-clockwise.
    at = {int(c): i for i, c in enumerate(pos)}
    for _ in range(cycles if h > 1 and w > 1 else 0):
        r, c = int(rng.integers(0, h - 1)), int(rng.integers(0, w - 1))
        block = [grid.cell(r, c), grid.cell(r, c + 1), grid.cell(r + 1, c + 1), grid.cell(r + 1, c)]
        if all(b in at for b in block):
            turn = [RIGHT, DOWN, LEFT, UP] if rng.random() < 0.5 else [DOWN, LEFT, UP, RIGHT]
            for b_cell, a in zip(block, turn):
                intents[at[b_cell]] = a
    goals = np.where(rng.random(n) < 0.2, pos, rng.choice(free, n))
    u = rng.random((3, n))
    if ties:
        u[2] = np.round(u[2], 1)  # equal priorities: the lower id wins
    new, ev, wt, _ = run_kernel(grid.neighbors, pos, intents, goals, eps, u[0], u[1], u[2])
    ref_new, ref_ev, ref_wt = reference_step(grid.neighbors, pos, intents, goals, u[0], u[1], u[2], eps)
    assert new.tolist() == ref_new
    assert ev.tolist() == ref_ev
    assert wt.tolist() == ref_wt
    # Invariants after any step.
    assert len(np.unique(new)) == n  # no two agents share a cell
    assert not grid.obstacles.ravel()[new].any()  # never on an obstacle
    dr = np.abs(new // w - pos // w)
    dc = np.abs(new % w - pos % w)
    assert np.all(dr + dc <= 1)  # at most one cell
    where = {int(c): i for i, c in enumerate(pos)}
    for i in range(n):
        j = where.get(int(new[i]))
        if j is not None and j != i:
            assert new[j] != pos[i]  # no swap
    assert np.array_equal(new != pos, wt == WAIT_NONE)  # a wait cause exactly for those that stayed
