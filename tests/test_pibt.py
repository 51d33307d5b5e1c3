"""PIBT: never a vertex or swap conflict among the agents it plans (nor with announced moving
obstacles), only legal moves, priority inheritance that pushes agents out of the way, and a
lifelong episode that never needs the arbitration."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cloud_server.pibt_controller import PibtController
from services.mapf.controller import CloudView, select_actions
from services.mapf.env import EnvConfig, LifelongEnv
from services.mapf.grid import Grid
from services.mapf.heuristics import DistanceCache
from services.mapf.maps import maze_map, random_map
from services.mapf.pibt import Pibt


def _check_step(grid, pos, nxt, planned, fixed):
    n = len(pos)
    act = np.flatnonzero((pos >= 0) & (planned | (fixed >= 0)))
    # every planned agent got a cell it can reach in one step
    for i in np.flatnonzero(planned & (pos >= 0)):
        assert nxt[i] == pos[i] or nxt[i] in grid.neighbors[pos[i], 1:], (i, pos[i], nxt[i])
    # vertex: no two agents (planned or announced) in one cell, except a fixed agent that will be
    # blocked by a planned agent that cannot leave (the arbitration stops the fixed one)
    cells = {}
    for i in act:
        c = nxt[i]
        if c in cells:
            j = cells[c]
            assert not (planned[i] and planned[j]), ("vertex", i, j)
            if planned[i] or planned[j]:  # only a planned agent that cannot leave its own cell
                p = i if planned[i] else j
                assert nxt[p] == pos[p], ("vertex with a moving obstacle", i, j)
        cells[c] = i
    # swap among the planned agents and with announced movers
    where = {int(pos[i]): i for i in range(n) if pos[i] >= 0}
    for i in np.flatnonzero(planned & (pos >= 0)):
        if nxt[i] == pos[i]:
            continue
        j = where.get(int(nxt[i]))
        if j is not None and j != i and (planned[j] or fixed[j] >= 0):
            assert nxt[j] != pos[i], ("swap", i, j)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(st.integers(0, 2**31 - 1), st.integers(4, 10), st.sampled_from([0.0, 0.15, 0.3]),
       st.floats(0.05, 0.9), st.floats(0.0, 1.0))
def test_pibt_step_has_no_conflict_among_the_agents_it_plans(seed, side, density, fill, share):
    rng = np.random.default_rng(seed)
    grid = random_map(side, side, density, seed=seed % 1000)
    free = grid.free_cells
    n = max(1, int(fill * len(free)))
    pos = rng.choice(free, n, replace=False).astype(np.int64)
    goals = rng.choice(free, n).astype(np.int64)
    for i in range(n):
        if grid.component[goals[i]] != grid.component[pos[i]]:
            goals[i] = pos[i]
    planned = rng.random(n) < share
    fixed = np.full(n, -1, np.int64)
    for i in np.flatnonzero(~planned):  # announced next cells of the agents not planned
        nb = grid.neighbors[pos[i]]
        fixed[i] = rng.choice(nb[nb >= 0])
    unknown = rng.random(n) < 0.1
    pos_view = np.where(unknown & ~planned, -1, pos)
    fixed[unknown & ~planned] = -1
    core = Pibt(grid, n, DistanceCache(grid), seed, samples=1 + seed % 3)
    nxt = core.step(pos_view, goals, planned, fixed, t=0).copy()
    _check_step(grid, pos_view, nxt, planned & (pos_view >= 0), fixed)
    # a second step from the resulting configuration (priorities advance)
    if (~planned).sum() == 0:
        nxt2 = core.step(nxt, goals, planned, None, t=1)
        _check_step(grid, nxt, nxt2, planned, np.full(n, -1, np.int64))
    # scratch arrays are left clean
    assert (core._occ_now == -1).all() and (core._occ_next == -1).all()


def test_priority_inheritance_pushes_a_blocker_out_of_the_way():
    # Corridor 0..5 with a bay under cell 3. Agent 0 (high priority, at 2) wants to go right to 5;
    # agent 1 (low priority, at 3) has its goal there and would stay. PIBT makes 1 move on.
    obs = np.ones((2, 6), bool)
    obs[0, :] = False
    obs[1, 3] = False
    g = Grid(obs)
    core = Pibt(g, 2, DistanceCache(g), 0, priority="elapsed", samples=1)
    core.offset[:] = [0.9, 0.1]
    pos = np.array([2, 3], np.int64)
    goals = np.array([5, 3], np.int64)
    nxt = core.step(pos, goals, np.ones(2, bool), None, t=0)
    assert nxt[0] == 3  # the high-priority agent advances
    assert nxt[1] in (4, 9)  # the blocker is pushed on or into the bay


def test_lifelong_episode_never_needs_arbitration():
    for grid in (random_map(24, 24, 0.2, seed=3), maze_map(21, 21, 1, seed=2)):
        n = min(120, grid.num_free // 3)
        env = LifelongEnv(grid, EnvConfig(agents=n, steps=64, seed=1, eps=(0.0, 0.0, 0.0)))
        ctl = PibtController()
        ctl.reset(grid, n, DistanceCache(grid), 1)
        everyone = np.ones(n, bool)
        while not env.done:
            obs = env.observe()
            view = CloudView(env.t, obs.positions, np.full(n, env.t), obs.goals, everyone, everyone)
            logits = ctl.plan(view)
            a = select_actions(logits, obs.mask)
            assert (a == np.argmax(logits, axis=1)).all()  # the planned move is legal
            info = env.step(a)
            assert not (info.events & 0b1111).any()  # no wall, vertex, swap or blocked event
        assert env.episode.completed > 0


def test_plain_and_default_variants_both_complete_tasks():
    grid = random_map(24, 24, 0.2, seed=5)
    done = {}
    for kw in ({"priority": "elapsed", "samples": 1}, {}):
        env = LifelongEnv(grid, EnvConfig(agents=80, steps=48, seed=3, eps=(0.0, 0.0, 0.0)))
        ctl = PibtController(**kw)
        ctl.reset(grid, 80, DistanceCache(grid), 3)
        one = np.ones(80, bool)
        while not env.done:
            obs = env.observe()
            info = env.step(select_actions(ctl.plan(CloudView(env.t, obs.positions, np.full(80, env.t), obs.goals,
                                                                  one, one)), obs.mask))
            assert not (info.events & 0b1110).any()
        done[kw.get("priority", "default")] = env.episode.completed
        s = ctl.summary()["pibt"]
        assert s["steps"] == 48 and s["plan_ms_mean"] > 0
    assert min(done.values()) > 0


def test_rejects_bad_options():
    import pytest

    grid = random_map(6, 6, 0.0, seed=0)
    with pytest.raises(ValueError, match="priority"):
        Pibt(grid, 2, DistanceCache(grid), priority="random")
    with pytest.raises(ValueError, match="samples"):
        Pibt(grid, 2, DistanceCache(grid), samples=0)


def test_pibt_is_deterministic_for_a_seed():
    grid = random_map(16, 16, 0.2, seed=1)

    def run():
        env = LifelongEnv(grid, EnvConfig(agents=40, steps=30, seed=2, eps=(0.0, 0.0, 0.0)))
        ctl = PibtController()
        ctl.reset(grid, 40, DistanceCache(grid), 2)
        one = np.ones(40, bool)
        while not env.done:
            obs = env.observe()
            env.step(select_actions(ctl.plan(CloudView(env.t, obs.positions, np.full(40, env.t), obs.goals, one, one)),
                                    obs.mask))
        return env.episode.completed, env.pos.copy()

    a, b = run(), run()
    assert a[0] == b[0] and (a[1] == b[1]).all()
