"""Distance fields: the compiled BFS against a reference BFS, and the LRU DistanceCache."""
from __future__ import annotations

import numpy as np
import pytest

from services.mapf.grid import Grid
from services.mapf.heuristics import UNREACHABLE, BitBFS, DistanceCache, bfs_field, bfs_field_numpy
from services.mapf.maps import empty_map, maze_map, random_map
from services.mapf.movingai import read_map

from .conftest import reference_bfs


def field(grid: Grid, goal: int) -> np.ndarray:
    out = np.empty(grid.size, np.int32)
    bfs_field(grid.neighbors, goal, out)
    return out


@pytest.mark.parametrize("grid", [random_map(17, 23, 0.3, 1), maze_map(21, 21, 1, 3), maze_map(24, 30, 2, 5),
                                  empty_map(1, 9), random_map(12, 12, 0.45, 2)],
                         ids=["random", "maze", "maze-2", "1x9", "fragmented"])
def test_bfs_equals_reference(grid):
    rng = np.random.default_rng(0)
    for goal in rng.choice(grid.free_cells, 8, replace=False):
        d = field(grid, int(goal))
        ref = reference_bfs(grid.obstacles, int(goal))
        assert np.array_equal(d.astype(np.int64), ref)
        # Obstacles and other components are unreachable; the goal's component is all finite.
        same = grid.component == grid.component[goal]
        assert (d[same] < UNREACHABLE).all() and (d[~same] == UNREACHABLE).all()
        assert d[goal] == 0


@pytest.mark.parametrize("grid", [random_map(17, 23, 0.3, 1), maze_map(21, 21, 1, 3), empty_map(1, 9),
                                  empty_map(9, 1), random_map(12, 12, 0.45, 2), random_map(64, 64, 0.2, 1)],
                         ids=["random", "maze", "1x9", "9x1", "fragmented", "64x64"])
def test_edge_bfs_variants_equal_the_compiled_one(grid):
    """The edge runtime's BFS (bit-parallel, and the NumPy fallback) gives the same fields,
    obstacles and other components included."""
    bits = BitBFS(grid.neighbors, grid.width)
    goals = list(np.random.default_rng(3).choice(grid.free_cells, 6, replace=False))
    if grid.obstacles.any():
        goals.append(int(np.flatnonzero(grid.obstacles.ravel())[0]))
    for goal in goals:
        want = field(grid, int(goal))
        for bfs in (bits, bfs_field_numpy):
            got = np.full(grid.size, -7, np.int32)
            bfs(grid.neighbors, int(goal), got)
            assert np.array_equal(got, want)


def test_edge_cache_uses_the_bit_parallel_bfs():
    g = random_map(20, 20, 0.2, 4)
    c = DistanceCache(g, compiled=False)
    assert isinstance(c._bfs, BitBFS)
    goal = int(g.free_cells[5])
    assert np.array_equal(c.field(goal), field(g, goal))


def test_bit_bfs_refuses_a_table_that_is_not_a_grid():
    g = random_map(6, 6, 0.0, 0)
    nbr = g.neighbors.copy()
    nbr[0, 4] = 7  # "right" of cell 0 pointing elsewhere
    with pytest.raises(ValueError, match="4-connected"):
        BitBFS(nbr, g.width)


def test_bfs_from_an_obstacle_reaches_nothing():
    g = Grid(np.array([[0, 1], [0, 0]], bool))
    assert (field(g, 1) == UNREACHABLE).all()


def test_bfs_on_shared_maps(maps_dir):
    for name in ("den312d", "maze-32-32-4", "warehouse-10-20-10-2-1"):
        g = read_map(maps_dir / f"{name}.map")
        for goal in np.random.default_rng(1).choice(g.free_cells, 3, replace=False):
            assert np.array_equal(field(g, int(goal)).astype(np.int64), reference_bfs(g.obstacles, int(goal)))


def test_cache_computes_each_goal_once():
    g = random_map(20, 20, 0.2, 4)
    cache = DistanceCache(g)
    a, b = g.free_cells[:2]
    fa = cache.field(a)
    assert cache.computed == 1
    assert cache.field(a) is fa and cache.computed == 1  # a hit returns the stored field
    cache.field(b)
    assert cache.computed == 2
    st = cache.stack(np.array([b, a, b, a]))
    assert cache.computed == 2 and st.shape == (4, g.size)
    assert np.array_equal(st[0], st[2]) and np.array_equal(st[1], fa)
    starts = g.free_cells[-3:]
    goals = np.array([a, b, a])
    d = cache.distances(starts, goals)
    assert d.tolist() == [int(reference_bfs(g.obstacles, int(q))[s]) for s, q in zip(starts, goals)]
    assert cache.computed == 2
    assert cache.stack(np.array([], np.int64)).shape == (0, g.size)


def test_cache_is_a_bounded_lru():
    g = empty_map(16, 16)
    assert DistanceCache(g, max_bytes=1).max_fields == 8  # the floor
    cache = DistanceCache(g, max_bytes=64 * 4 * g.size)
    assert cache.max_fields == 64
    goals = g.free_cells[:71]
    for q in goals[:70]:
        cache.field(q)
    assert cache.computed == 70 and len(cache._fields) == 64  # goals 0-5 were evicted
    cache.field(goals[69])  # still cached
    assert cache.computed == 70
    cache.field(goals[0])  # evicted earlier: recomputed (evicts goal 6, now the oldest)
    assert cache.computed == 71
    cache.field(goals[7])  # a hit, and goal 7 becomes the most recently used
    assert cache.computed == 71
    cache.field(goals[70])  # new: evicts goal 8, not the touched goal 7
    assert cache.computed == 72
    cache.field(goals[7])
    assert cache.computed == 72
    cache.field(goals[8])
    assert cache.computed == 73 and len(cache._fields) == 64
    big = DistanceCache(g, max_bytes=4 * g.size * 1000)
    assert big.max_fields == 1000


def test_environment_and_policy_share_one_bfs_per_goal():
    from edge_agent.local_astar import LocalAStar
    from services.mapf.controller import select_actions
    from services.mapf.env import EnvConfig, LifelongEnv

    g = random_map(24, 24, 0.2, 3)
    env = LifelongEnv(g, EnvConfig(agents=30, seed=1))
    assert env.cache.computed == len(np.unique(env.goals))
    pol = LocalAStar()
    pol.reset(g, np.arange(30), env.cache, 1)
    seen = set(env.goals.tolist())
    for _ in range(60):
        obs = env.observe()
        info = env.step(select_actions(pol.act(obs), obs.mask))
        seen |= set(info.new_goals.tolist())
    assert env.episode.completed > 30
    assert env.cache.computed == len(seen)  # one BFS per distinct goal, for the env and the policy
