"""ODrM*: optimal at epsilon = 1 against brute-force joint A*, epsilon-suboptimal when inflated,
collision-free plans under our vertex/swap rules and moving obstacles, independent collision sets
split (rM*), and the wall-clock budget honoured with a valid partial plan."""
from __future__ import annotations

import heapq
import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.mapf import odrm
from services.mapf.grid import Grid
from services.mapf.heuristics import DistanceCache


def brute_force(moves, dists, starts, goals, ext=(), horizon=None):
    """Joint A* over all 5^k joint moves: the same objective, independently written."""
    k = len(starts)
    T = max((len(p) - 1 for p in ext), default=0)
    if horizon is not None:
        T = min(T, horizon)
    cap = horizon if horizon is not None else T

    def h(pos):
        return sum(d[c] for d, c in zip(dists, pos))

    start = (tuple(starts), 0)
    best = {start: 0}
    heap = [(h(starts), 0, start)]
    while heap:
        _, g, s = heapq.heappop(heap)
        if g > best[s]:
            continue
        pos, t = s
        if horizon is not None and t >= horizon:
            return g + h(pos)
        if horizon is None and h(pos) == 0 and t >= T:
            return g
        t1 = t + 1
        for new in itertools.product(*[moves[c] for c in pos]):
            if len(set(new)) < k:
                continue  # vertex
            ok = True
            for i in range(k):
                if new[i] == pos[i]:
                    continue
                for j in range(k):
                    if j != i and new[i] == pos[j] and new[j] == pos[i]:
                        ok = False  # swap
                for p in ext:
                    if t1 < len(p) and t1 <= T and (new[i] == p[t1] or (new[i] == p[t1 - 1] and p[t1] == pos[i])):
                        ok = False  # a moving obstacle's cell or a swap with it
            if not ok:
                continue
            cost = sum(0 if a == b == gl else 1 for a, b, gl in zip(pos, new, goals))
            ns = (tuple(new), min(t1, cap))
            if g + cost < best.get(ns, 1 << 60):
                best[ns] = g + cost
                heapq.heappush(heap, (g + cost + h(new), g + cost, ns))
    return None


@st.composite
def instances(draw):
    h = draw(st.integers(3, 5))
    w = draw(st.integers(3, 5))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    obs = rng.random((h, w)) < draw(st.sampled_from([0.0, 0.1, 0.2]))
    grid = Grid(obs)
    free = grid.free_cells
    k = draw(st.integers(2, 4))
    if len(free) < 2 * k + 2:
        k = max(1, (len(free) - 2) // 2)
    cells = rng.choice(free, 2 * k + 2, replace=False)
    starts, goals = [int(c) for c in cells[:k]], [int(c) for c in cells[k:2 * k]]
    for i in range(k):  # goals in the start's component
        if grid.component[goals[i]] != grid.component[starts[i]]:
            goals[i] = starts[i]
    ext = []
    for e in range(draw(st.integers(0, 2))):
        path = [int(cells[2 * k + e])]
        for _ in range(draw(st.integers(1, 3))):
            nb = [int(c) for c in grid.neighbors[path[-1]] if c >= 0]
            path.append(int(rng.choice(nb)))
        ext.append(path)
    horizon = draw(st.sampled_from([None, 1, 2, 3, 5]))
    if horizon is None and len(set(goals)) < k:
        horizon = 3
    cache = DistanceCache(grid)
    return odrm.moves_table(grid.neighbors), [cache.field(g).tolist() for g in goals], starts, goals, ext, horizon


def _check_plan(res, moves, dists, starts, goals, ext, horizon):
    assert res.paths is not None
    assert all(p[0] == s for p, s in zip(res.paths, starts))
    for p in res.paths:
        for a, b in zip(p, p[1:]):
            assert b in moves[a]
    assert odrm.plan_conflicts(res.paths, ext) == []
    tail = 0 if horizon is None else sum(d[p[-1]] for d, p in zip(dists, res.paths))
    assert res.cost == pytest.approx(odrm.path_cost(res.paths, goals) + tail)
    if horizon is None:
        assert [p[-1] for p in res.paths] == list(goals)
    else:
        assert all(len(p) <= horizon + 1 for p in res.paths)


@settings(max_examples=200, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(instances())
def test_optimal_at_epsilon_1_matches_brute_force(inst):
    moves, dists, starts, goals, ext, horizon = inst
    best = brute_force(moves, dists, starts, goals, ext, horizon)
    res = odrm.solve(moves, dists, starts, goals, ext, horizon=horizon, epsilon=1.0)
    if best is None:  # agents that cannot pass each other in a dead-end corridor
        assert horizon is None and res.status == "infeasible" and res.paths is None
        return
    assert res.status == "solved"
    assert res.cost == best
    _check_plan(res, moves, dists, starts, goals, ext, horizon)


@settings(max_examples=120, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(instances(), st.sampled_from([1.2, 2.0, 5.0]))
def test_inflated_heuristic_is_epsilon_suboptimal(inst, eps):
    moves, dists, starts, goals, ext, horizon = inst
    best = brute_force(moves, dists, starts, goals, ext, horizon)
    res = odrm.solve(moves, dists, starts, goals, ext, horizon=horizon, epsilon=eps)
    if best is None:
        assert res.status == "infeasible"
        return
    assert res.status == "solved"
    assert best <= res.cost <= eps * best + 1e-9
    _check_plan(res, moves, dists, starts, goals, ext, horizon)


def _corridor_grid(length: int, rows: int = 1) -> Grid:
    return Grid(np.zeros((rows, length), bool))


def test_head_on_in_a_corridor_with_a_bay():
    # 0 1 2 3 4 on the top row, a bay under cell 2: the two agents must use the bay to pass.
    obs = np.ones((2, 5), bool)
    obs[0, :] = False
    obs[1, 2] = False
    g = Grid(obs)
    cache = DistanceCache(g)
    starts, goals = [0, 4], [4, 0]
    dists = [cache.field(x).tolist() for x in goals]
    moves = odrm.moves_table(g.neighbors)
    res = odrm.solve(moves, dists, starts, goals, epsilon=1.0)
    assert res.status == "solved"
    assert res.cost == brute_force(moves, dists, starts, goals)
    assert odrm.plan_conflicts(res.paths) == []
    assert any(7 in p for p in res.paths)  # someone waits in the bay (cell row 1, col 2)


def test_independent_collision_sets_are_split():
    # Two head-on pairs in two open areas far apart: M* may only couple agents that collide, and
    # rM* keeps the two pairs in separate groups (the largest group has two agents).
    g = Grid(np.zeros((3, 24), bool))
    w = g.width
    starts = [1 * w + 0, 1 * w + 4, 1 * w + 16, 1 * w + 20]
    goals = [1 * w + 4, 1 * w + 0, 1 * w + 20, 1 * w + 16]
    cache = DistanceCache(g)
    dists = [cache.field(x).tolist() for x in goals]
    moves = odrm.moves_table(g.neighbors)
    res = odrm.solve(moves, dists, starts, goals, epsilon=1.0)
    assert res.status == "solved"
    assert res.max_group == 2
    assert res.subplanners >= 2
    assert odrm.plan_conflicts(res.paths) == []
    assert res.cost == 4 * 4 + 2 * 2  # in each pair one agent steps aside and back: two extra moves


def test_staying_never_conflicts_with_an_external_agent():
    # An external agent moves into the cell of a boxed-in planned agent: staying is allowed (the
    # environment blocks the mover), so the instance stays solvable.
    obs = np.ones((1, 3), bool)
    obs[0, :2] = False
    g = Grid(obs)
    moves = odrm.moves_table(g.neighbors)
    cache = DistanceCache(g)
    res = odrm.solve(moves, [cache.field(0).tolist()], [0], [0], ext=[[1, 0]], horizon=2)
    assert res.status == "solved" and res.paths[0][:2] == [0, 0]


def _dense_instance(n_agents=60, side=14, seed=3):
    rng = np.random.default_rng(seed)
    g = Grid(rng.random((side, side)) < 0.1)
    big = np.flatnonzero(g.component == np.argmax(g.component_size))
    cells = rng.choice(big, 2 * n_agents, replace=False)
    starts, goals = cells[:n_agents].tolist(), cells[n_agents:].tolist()
    cache = DistanceCache(g)
    return g, odrm.moves_table(g.neighbors), [cache.field(x).tolist() for x in goals], starts, goals


@pytest.mark.parametrize("budget_ms", [5.0, 20.0])
def test_budget_is_honoured_and_the_partial_plan_is_valid(budget_ms):
    g, moves, dists, starts, goals = _dense_instance()
    ext = []
    # (How closely the wall-clock budget is kept is measured by `cdc bench odrm`, not asserted here.)
    last = odrm.solve(moves, dists, starts, goals, ext, horizon=None, epsilon=1.0, budget_s=budget_ms / 1e3)
    assert last.status == "partial" and last.timed_out  # far too hard for the budget: stopped by it
    step = last.first_step()
    assert step is not None
    assert odrm.plan_conflicts([[s, c] for s, c in zip(starts, step)]) == []
    for s, c in zip(starts, step):
        assert c in moves[s]


def test_deepening_returns_the_deepest_window_solved():
    g, moves, dists, starts, goals = _dense_instance(n_agents=12, side=8, seed=5)
    res = odrm.solve_deepening(moves, dists, starts, goals, horizon=3, epsilon=2.0, budget_s=5.0)
    assert res.status == "solved" and res.horizon == 3
    direct = odrm.solve(moves, dists, starts, goals, horizon=3, epsilon=2.0)
    assert direct.status == "solved"
    assert odrm.plan_conflicts(res.paths) == []


def test_rejects_bad_input():
    g = Grid(np.zeros((2, 2), bool))
    moves = odrm.moves_table(g.neighbors)
    d = DistanceCache(g).field(0).tolist()
    with pytest.raises(ValueError, match="epsilon"):
        odrm.solve(moves, [d], [1], [0], epsilon=0.5)
    with pytest.raises(ValueError, match="distinct"):
        odrm.solve(moves, [d, d], [1, 1], [0, 0])
