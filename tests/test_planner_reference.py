"""The compiled planners equal their plain-Python references on random instances.

``services.mapf.kernel_reference`` (DESIGN.md's arbitration rules one by one) against the compiled
``kernel_step``: same new positions, event flags and wait causes for the same uniforms.
``services.mapf.pibt_reference`` (recursive PIBT, the paper's pseudo-code) against the compiled
``pibt_step`` / ``pibt_best_of`` and the lifelong ``Pibt`` around them: same next cells for the same
order, announced moves and tie uniforms, and the same priorities and draws over several steps.
Instances are small random grids; ties are planted on purpose (uniforms on a coarse lattice, equal
distances), since that is where two implementations of one rule part ways.
"""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from services.mapf import kernel_reference, pibt_reference
from services.mapf.grid import DOWN, LEFT, RIGHT, UP, Grid
from services.mapf.heuristics import DistanceCache
from services.mapf.kernel import EV_BLOCKED, EV_EDGE, WAIT_BLOCKED, WAIT_EDGE, WAIT_NONE, kernel_step
from services.mapf.maps import random_map
from services.mapf.pibt import Pibt, pibt_best_of, pibt_step

SEED = st.integers(0, 2**32 - 1)
# (eps_stay, eps_side, eps_back); none and the default twice each, so planted rotations often survive
EPS = [(0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.05, 0.05, 0.0), (0.05, 0.05, 0.0), (0.2, 0.3, 0.2), (0.25, 0.25, 0.25),
       (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)]


def _instance(seed: int, min_side: int = 1, max_side: int = 8):
    """From the seed: a random map (sides uniform in [min_side, max_side], obstacle density in
    [0, 0.4], at least one free cell) and agents on distinct free cells (5% to 100% of them). Drawn
    from the seed rather than by hypothesis, whose strategies favour the smallest sizes."""
    rng = np.random.default_rng(seed)
    h, w = (int(x) for x in rng.integers(min_side, max_side + 1, 2))
    grid = random_map(h, w, float(rng.uniform(0.0, 0.4)), seed % 100_000)
    if grid.num_free == 0:
        grid = Grid(np.zeros((h, w), bool))
    free = grid.free_cells
    n = max(1, int(round(rng.uniform(0.05, 1.0) * len(free))))
    pos = rng.choice(free, n, replace=False).astype(np.int64)
    return rng, grid, pos


def _uniforms(rng, shape, coarse: bool) -> np.ndarray:
    """Uniforms in [0, 1); ``coarse``: on the lattice k/20, so they hit the eps thresholds and tie."""
    if coarse:
        return rng.integers(0, 20, shape) / 20.0
    return rng.random(shape)


def _plant_rings(rng, grid: Grid, pos: np.ndarray, intents: np.ndarray, rings: int):
    """Rotation cycles (random intents almost never make one): the border of a 2x2 or 2x3 block of
    free cells, agents moved (or added) onto it where needed, turning one way round. Returns the
    new (pos, intents)."""
    planted: set[int] = set()
    for _ in range(rings):
        bw = int(rng.integers(2, 4))
        if grid.height < 2 or grid.width < bw:
            break
        r, c = int(rng.integers(0, grid.height - 1)), int(rng.integers(0, grid.width - bw + 1))
        ring = [(r, c + k) for k in range(bw)] + [(r + 1, c + k) for k in reversed(range(bw))]
        moves = [RIGHT] * (bw - 1) + [DOWN] + [LEFT] * (bw - 1) + [UP]
        if rng.random() < 0.5:  # the other way round
            ring = ring[::-1]
            moves = [{RIGHT: LEFT, LEFT: RIGHT, UP: DOWN, DOWN: UP}[m] for m in moves[::-1]]
            moves = moves[1:] + moves[:1]
        cells = [grid.cell(rr, cc) for rr, cc in ring]
        if grid.obstacles.ravel()[cells].any() or planted & set(cells):
            continue
        at = {int(cell): i for i, cell in enumerate(pos)}
        spare = [i for i in range(len(pos)) if int(pos[i]) not in planted and int(pos[i]) not in cells]
        missing = [cell for cell in cells if cell not in at]
        for cell, i in zip(missing, rng.permutation(spare)):
            pos[i] = cell
        extra = missing[len(spare):]  # not enough agents elsewhere: add some
        pos = np.concatenate([pos, np.array(extra, np.int64)])
        intents = np.concatenate([intents, np.zeros(len(extra), np.int64)])
        at = {int(cell): i for i, cell in enumerate(pos)}
        for cell, a in zip(cells, moves):
            intents[at[cell]] = a
        planted |= set(cells)
    return pos, intents


def _compiled_kernel(grid, pos, intents, goals, u, eps):
    n, size = len(pos), grid.size
    occ = np.full(size, -1, np.int64)
    occ[pos] = np.arange(n)
    scratch = np.full(size, -1, np.int64)
    new, events, wait = np.empty(n, np.int64), np.empty(n, np.uint8), np.empty(n, np.uint8)
    kernel_step(pos, intents, goals, u[0], u[1], u[2], grid.neighbors, *eps, occ, scratch, new, events, wait)
    assert (scratch == -1).all()
    expect = np.full(size, -1, np.int64)
    expect[new] = np.arange(n)
    assert np.array_equal(occ, expect)  # the occupancy follows the new positions
    return new, events, wait


@settings(max_examples=600, deadline=None, derandomize=True)
@given(seed=SEED, eps=st.sampled_from(EPS), coarse=st.booleans(), rings=st.sampled_from([0, 1, 3]))
def test_kernel_step_equals_the_reference(seed, eps, coarse, rings):
    rng, grid, pos = _instance(seed)
    intents = rng.integers(0, 5, len(pos)).astype(np.int64)
    pos, intents = _plant_rings(rng, grid, pos, intents, rings)
    n = len(pos)
    goals = np.where(rng.random(n) < 0.2, pos, rng.choice(grid.free_cells, n)).astype(np.int64)
    u = _uniforms(rng, (3, n), coarse)
    new, events, wait = _compiled_kernel(grid, pos, intents, goals, u, eps)
    ref_new, ref_events, ref_wait = kernel_reference.kernel_step(pos, intents, goals, u[0], u[1], u[2],
                                                                 grid.neighbors, *eps)
    assert new.tolist() == ref_new
    assert events.tolist() == ref_events
    assert wait.tolist() == ref_wait
    assert np.array_equal(new != pos, wait == WAIT_NONE)


def _pibt_inputs(seed, flat, min_side=1):
    """Random PIBT step inputs: positions (some unknown), distance rows (BFS to random goals, or
    ``flat``: random small integers, many equal), an order over a random subset (unknown agents
    included: skipped), announced next cells for some of the others (and a few of the planned and
    of the unknown)."""
    rng, grid, pos = _instance(seed, min_side)
    n = len(pos)
    pos = np.where(rng.random(n) < 0.1, -1, pos).astype(np.int64)
    if flat:
        dist = rng.integers(0, 3, (n, grid.size)).astype(np.int32)
    else:
        cache = DistanceCache(grid)
        dist = np.stack([cache.field(int(g)) for g in rng.choice(grid.free_cells, n)]).astype(np.int32)
    planned = rng.random(n) < rng.random()
    order = rng.permutation(np.flatnonzero(planned)).astype(np.int64)
    fixed = np.full(n, -1, np.int64)
    for i in range(n):
        if pos[i] >= 0 and (not planned[i] or rng.random() < 0.05) and rng.random() < 0.7:
            nb = grid.neighbors[pos[i]]
            fixed[i] = rng.choice(nb[nb >= 0])
        elif pos[i] < 0 and rng.random() < 0.3:  # announced but unknown: ignored by both
            fixed[i] = rng.choice(grid.free_cells)
    return rng, grid, pos, dist, order, fixed


@settings(max_examples=600, deadline=None, derandomize=True)
@given(seed=SEED, coarse=st.booleans(), flat=st.booleans(), avoid=st.booleans())
def test_pibt_step_equals_the_reference(seed, coarse, flat, avoid):
    rng, grid, pos, dist, order, fixed = _pibt_inputs(seed, flat)
    n = len(pos)
    tie = _uniforms(rng, (n, 5), coarse)
    occ_now, occ_next = np.full(grid.size, -1, np.int64), np.full(grid.size, -1, np.int64)
    q_to = np.empty(n, np.int64)
    pibt_step(grid.neighbors, dist, pos, order, fixed, tie, avoid, occ_now, occ_next, q_to)
    assert (occ_now == -1).all() and (occ_next == -1).all()
    assert q_to.tolist() == pibt_reference.pibt_step(grid.neighbors, dist, pos, order, fixed, tie, avoid)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(seed=SEED, coarse=st.booleans(), flat=st.booleans(), samples=st.sampled_from([1, 2, 4]))
def test_pibt_best_of_equals_the_reference(seed, coarse, flat, samples):
    rng, grid, pos, dist, order, fixed = _pibt_inputs(seed, flat, min_side=2)
    n = len(pos)
    ties = _uniforms(rng, (samples, n, 5), coarse)
    occ_now, occ_next = np.full(grid.size, -1, np.int64), np.full(grid.size, -1, np.int64)
    q_to, scratch = np.empty(n, np.int64), np.empty(n, np.int64)
    total = pibt_best_of(grid.neighbors, dist, pos, order, fixed, ties, True, occ_now, occ_next, q_to, scratch)
    ref_q, ref_total = pibt_reference.pibt_best_of(grid.neighbors, dist, pos, order, fixed, ties, True)
    assert (q_to.tolist(), int(total)) == (ref_q, ref_total)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(seed=SEED, priority=st.sampled_from(["aging-distance", "elapsed"]), samples=st.sampled_from([1, 3]),
       avoid=st.booleans(), equal_offsets=st.booleans())
def test_lifelong_pibt_equals_the_reference(seed, priority, samples, avoid, equal_offsets):
    """Several steps of the planner objects: the priority order (goal ages, offsets, remaining
    distance) and the generator's draws agree too, not only one step. ``equal_offsets``: the
    per-agent offsets replaced by a few values, so that equal priorities (kept in id order) occur."""
    rng, grid, pos = _instance(seed, 3, 9)
    n, free = len(pos), grid.free_cells
    cache = DistanceCache(grid)
    core = Pibt(grid, n, cache, seed, avoid, priority, samples)
    ref = pibt_reference.PibtReference(grid, n, cache, seed, avoid, priority, samples)
    assert ref.offset == core.offset.tolist()
    if equal_offsets:
        core.offset[:] = rng.integers(0, 2, n) / 2.0
        ref.offset = core.offset.tolist()
    goals = rng.choice(free, n).astype(np.int64)
    for t in range(5):
        cur = np.where(rng.random(n) < 0.1, -1, pos).astype(np.int64)
        planned = rng.random(n) < 0.8
        fixed = None
        if t % 2:  # announced next cells for the agents not planned
            fixed = np.full(n, -1, np.int64)
            for i in np.flatnonzero(~planned & (cur >= 0)):
                nb = grid.neighbors[cur[i]]
                fixed[i] = rng.choice(nb[nb >= 0])
        nxt = core.step(cur, goals, planned, fixed, t).copy()
        assert nxt.tolist() == ref.step(cur, goals, planned, fixed, t)
        pos = rng.choice(free, n, replace=False).astype(np.int64)  # the next step's positions
        new_goal = rng.random(n) < 0.3
        goals[new_goal] = rng.choice(free, int(new_goal.sum()))


def test_reference_pibt_pushes_a_blocker_out_of_the_way_and_backtracks():
    # The reference on its own. Corridor 0..5 with a bay (cell 9) under cell 3; agent 0 (first in
    # order, at 2) goes right to 5, agent 1 (at 3) has its goal there: 1 inherits 0's priority and
    # leaves (to the bay: as short as 4, and down comes before right in the action order).
    obs = np.ones((2, 6), bool)
    obs[0, :] = False
    obs[1, 3] = False
    g = Grid(obs)
    cache = DistanceCache(g)
    dist = np.stack([cache.field(5), cache.field(3)])
    assert pibt_reference.pibt_step(g.neighbors, dist, [2, 3], [0, 1], [-1, -1], np.zeros((2, 5)), True) == [3, 9]
    # No bay, and agent 2 at 4 announced to stay: 1 cannot leave (its cell is taken by 0, 4 is
    # reserved, 2 would be a swap), so it stays and 0 backtracks to its next candidate, staying too.
    g = Grid(np.zeros((1, 6), bool))
    cache = DistanceCache(g)
    dist = np.stack([cache.field(5), cache.field(3), cache.field(4)])
    assert pibt_reference.pibt_step(g.neighbors, dist, [2, 3, 4], [0, 1], [-1, -1, 4], np.zeros((3, 5)),
                                    True) == [2, 3, 4]


def test_reference_kernel_moves_a_rotation_and_blocks_a_follower_of_a_swap():
    g = Grid(np.zeros((3, 3), bool))
    c = g.cell
    # a 2x2 rotation (clockwise) and, below it, a swap with a follower behind it
    pos = [c(0, 0), c(0, 1), c(1, 1), c(1, 0), c(2, 0), c(2, 1), c(2, 2)]
    intents = [RIGHT, DOWN, LEFT, UP, RIGHT, LEFT, LEFT]
    n = len(pos)
    as_intended, side = [0.5] * n, [0.5] * n
    new, events, wait = kernel_reference.kernel_step(pos, intents, [-1] * n, as_intended, side, list(range(n)),
                                                     g.neighbors, 0.0, 0.0, 0.0)
    assert new == [c(0, 1), c(1, 1), c(1, 0), c(0, 0), c(2, 0), c(2, 1), c(2, 2)]
    assert events == [0, 0, 0, 0, EV_EDGE, EV_EDGE, EV_BLOCKED]
    assert wait == [WAIT_NONE] * 4 + [WAIT_EDGE, WAIT_EDGE, WAIT_BLOCKED]
