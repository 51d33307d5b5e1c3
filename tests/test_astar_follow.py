"""``astar-follow``: Follower's static and dynamic costs, its plans, and service ≡ batch."""
from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from edge_agent.astar_follow import AStarFollow
from services.mapf.centrality import mean_bfs_distance, static_cost, weighted_field
from services.mapf.controller import select_actions
from services.mapf.fields import FieldCache
from services.mapf.grid import Grid
from services.mapf.maps import resolve_map
from services.runner.batch import run_batch
from services.runner.config import RunConfig
from services.runner.service import run_service


def _bfs(obst: np.ndarray, r: int, c: int) -> dict:
    h, w = obst.shape
    dist = {(r, c): 0}
    q = deque([(r, c)])
    while q:
        a, b = q.popleft()
        for da, db in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            x, y = a + da, b + db
            if 0 <= x < h and 0 <= y < w and not obst[x, y] and (x, y) not in dist:
                dist[(x, y)] = dist[(a, b)] + 1
                q.append((x, y))
    return dist


def _small_maps():
    rng = np.random.default_rng(7)
    maps = [Grid(rng.random((9, 11)) < 0.25, name=f"rand{k}") for k in range(3)]
    maze = np.zeros((7, 7), bool)
    maze[1, :5] = maze[3, 2:] = maze[5, :5] = True
    maze[6, 6] = True
    maps.append(Grid(maze, name="maze"))
    return maps


@pytest.mark.parametrize("grid", _small_maps(), ids=lambda g: g.name)
def test_static_cost_equals_brute_force_mean_bfs(grid):
    obst = grid.obstacles
    avg = np.zeros(grid.size)
    for cell in grid.free_cells:
        d = _bfs(obst, *divmod(int(cell), grid.width))
        others = [v for v in d.values() if v > 0]
        avg[cell] = sum(others) / len(others) if others else 0.0
    np.testing.assert_allclose(mean_bfs_distance(grid), avg, rtol=1e-12)
    cost = static_cost(grid)
    free = grid.free_cells
    want = np.where(avg[free] > 0, avg[free].max() / np.where(avg[free] > 0, avg[free], 1), 1.0)
    np.testing.assert_allclose(cost[free], want, rtol=1e-12)
    assert np.isinf(cost[obst.ravel()]).all() and (cost[free] >= 1).all()


def test_weighted_field_with_unit_costs_is_bfs():
    grid = resolve_map("gen:random:32x32:0.2:seed=3")  # (generated: the test runs without ../shared)
    unit = np.where(grid.obstacles.ravel(), np.inf, 1.0)
    for goal in grid.free_cells[::97]:
        bfs = FieldCache(grid).field(goal).astype(np.float64)
        bfs[bfs >= 2**30] = np.inf
        # sums of unit costs are whole numbers; a tolerance anyway, as for every float compared here
        np.testing.assert_allclose(weighted_field(grid, unit, int(goal)), bfs, rtol=0, atol=1e-9)


def test_shortest_path_when_no_costs_apply():
    grid = resolve_map("gen:maze:32x32:4:seed=3")  # (generated: the test runs without ../shared)
    cache = FieldCache(grid)
    free = grid.free_cells
    rng = np.random.default_rng(0)
    for _ in range(5):
        start, goal = (int(x) for x in rng.choice(free, 2, replace=False))
        d = int(cache.field(goal)[start])
        if d >= 2**30:
            continue
        ctl = AStarFollow()
        ctl.use_static_cost = False
        ctl.use_dynamic_cost = False
        ctl.horizon = 4
        ctl.reset(grid, np.arange(1), cache, 0)
        pos, steps = start, 0
        while pos != goal:
            obs = _single_obs(grid, pos, goal)
            a = int(select_actions(ctl.act(obs), obs.mask)[0])
            nxt = int(grid.neighbors[pos, a])
            assert a != 0 and nxt >= 0 and cache.field(goal)[nxt] == cache.field(goal)[pos] - 1
            pos, steps = nxt, steps + 1
        assert steps == d


def _single_obs(grid, pos, goal):
    from services.mapf.controller import Observation

    f = 7
    mask = np.zeros((1, 5), bool)
    mask[0, 0] = True
    mask[0, 1:] = (grid.neighbors[pos, 1:] >= 0) & (pos != goal)
    return Observation(0, np.arange(1), np.array([pos]), np.array([goal]), np.zeros((1, 3, f, f), np.float32),
                       np.zeros((1, 2), np.float32), np.zeros((1, 2), np.float32), mask)


def test_dynamic_cost_counts_sightings_and_resets_on_new_goal():
    grid = Grid(np.zeros((9, 9), bool))
    ctl = AStarFollow()
    ctl.reset(grid, np.arange(1), FieldCache(grid), 0)
    pos, goal = grid.cell(4, 4), grid.cell(0, 0)
    obs = _single_obs(grid, pos, goal)
    obs.fov[0, 1, 3, 4] = 1.0  # another agent right of the robot (FOV centre 3, 3)
    seen_cell = ctl._to_pad[grid.cell(4, 5)]
    ctl.act(obs)
    ctl.act(obs)
    assert ctl._seen[0, seen_cell] == 2.0 and ctl._seen.sum() == 2.0
    obs2 = _single_obs(grid, pos, grid.cell(8, 8))  # a new goal: the counts start again
    obs2.fov[0, 1, 3, 4] = 1.0
    ctl.act(obs2)
    assert ctl._seen[0, seen_cell] == 1.0 and ctl._seen.sum() == 1.0
    # The count raises the plan's cost through that cell: right (towards (8, 8)) now costs more
    # than down, which is as short without the sighting.
    q = -ctl.act(obs2)[0]
    assert q[4] > q[2]


def test_lockstep_service_reproduces_batch(tmp_path):
    cfg = dict(agents=12, steps=20, seed=3, edge_processes=3, controller="astar-follow")
    b = run_batch(RunConfig(**cfg))
    s = run_service(RunConfig(mode="service", lockstep=True, **cfg), run_dir=tmp_path / "svc")
    assert s["tnct"] == b["tnct"] > 0
    assert s["events"] == b["events"]
    assert s["steps"] == b["steps"] == 20


def test_fields_kept_past_their_bound_stay_correct():
    grid = resolve_map("gen:random:32x32:0.2:seed=3")  # (generated: the test runs without ../shared)
    ctl = AStarFollow()
    ctl.reset(grid, np.arange(2), FieldCache(grid), 0)
    free = grid.free_cells
    for k in range(0, 200, 2):  # more goals than the bound keeps, old ones coming back
        goals = np.array([free[k % 150], free[(7 * k) % 150]])
        rows = ctl._fields_for(goals)
        for g, f in zip(goals, rows):
            want = weighted_field(grid, ctl.cost, int(g))
            np.testing.assert_allclose(f[ctl._to_pad], want.astype(np.float32))
