"""``local-astar``: legal actions only, shortest paths, independence from the process split,
better than random (what an edge process imports: tests/test_edge_imports.py)."""
from __future__ import annotations

import numpy as np
import pytest

from edge_agent.local_astar import LocalAStar
from services.mapf.controller import select_actions
from services.mapf.env import EnvConfig, LifelongEnv
from services.mapf.grid import Grid
from services.mapf.maps import maze_map, random_map

from .conftest import reference_bfs


def episode(grid: Grid, n: int, steps: int, seed: int, policy: str = "astar", eps=(0.05, 0.05, 0.0),
            check_legal: bool = False) -> LifelongEnv:
    env = LifelongEnv(grid, EnvConfig(agents=n, steps=steps, seed=seed, eps=eps))
    pol = LocalAStar()
    pol.reset(grid, np.arange(n), env.cache, seed)
    rng = np.random.default_rng(seed)
    while not env.done:
        obs = env.observe()
        if policy == "astar":
            logits = pol.act(obs)
            assert logits.shape == (n, 5) and np.isfinite(logits).all()
            a = select_actions(logits, obs.mask)
            if check_legal:
                assert obs.mask[np.arange(n), a].all()  # the selected action is legal
                raw = np.argmax(logits, axis=1)  # even without the mask it never picks a wall
                assert obs.mask[np.arange(n), raw].all()
        else:
            a = np.where(obs.mask[np.arange(n), (u := rng.integers(0, 5, n))], u, 0)
        env.step(a)
    return env


@pytest.mark.parametrize("grid,n", [(random_map(24, 24, 0.3, 2), 120), (maze_map(21, 21, 1, 4), 40),
                                    (random_map(16, 16, 0.1, 9), 200)], ids=["random", "maze", "crowded"])
def test_never_emits_an_illegal_action(grid, n):
    env = episode(grid, n, 60, seed=3, check_legal=True)
    assert env.episode.event_counts["wall"] == env.episode.wait_counts["wall"]
    # With ε = (stay, side, 0), wall bounces come only from side slips, never from the policy.
    assert env.episode.event_counts["wall"] <= env.episode.event_counts["slip"]


def test_no_walls_at_all_without_slips():
    env = episode(random_map(20, 20, 0.3, 5), 60, 60, seed=1, eps=(0.0, 0.0, 0.0))
    assert env.episode.event_counts["wall"] == 0 and env.episode.event_counts["slip"] == 0


def test_single_agent_follows_a_shortest_path():
    grid = maze_map(25, 25, 1, 7)
    env = LifelongEnv(grid, EnvConfig(agents=1, seed=2, eps=(0.0, 0.0, 0.0)))
    pol = LocalAStar()
    pol.reset(grid, np.arange(1), env.cache, 0)
    for _ in range(4):  # four consecutive tasks, each in exactly d(start, goal) steps
        d = int(reference_bfs(grid.obstacles, int(env.goals[0]))[env.pos[0]])
        for k in range(d):
            obs = env.observe()
            info = env.step(select_actions(pol.act(obs), obs.mask))
            assert info.moved[0]
            assert info.completed[0] == (k == d - 1)


def test_beats_random():
    grid = random_map(32, 32, 0.2, 1)
    astar = episode(grid, 64, 128, seed=0).episode.completed
    rand = episode(grid, 64, 128, seed=0, policy="random").episode.completed
    assert astar >= 5 * max(rand, 1), (astar, rand)
    assert astar > 100


def test_same_actions_however_agents_are_split():
    """Randomness is keyed by (seed, step, agent id): hosting the agents on two edge processes
    gives the same logits as hosting them all in one."""
    grid = random_map(20, 20, 0.2, 3)
    n = 50
    env = LifelongEnv(grid, EnvConfig(agents=n, seed=4))
    whole = LocalAStar()
    whole.reset(grid, np.arange(n), env.cache, 9)
    parts = [np.arange(0, n, 3), np.setdiff1d(np.arange(n), np.arange(0, n, 3))]
    split = []
    for ids in parts:
        p = LocalAStar()
        p.reset(grid, ids, env.cache, 9)
        split.append(p)
    escapes = 0
    for _ in range(60):
        obs = env.observe()
        logits = whole.act(obs)
        for ids, p in zip(parts, split):
            assert np.array_equal(p.act(obs.subset(ids)), logits[ids])
        escapes += int((logits > 1e5).any(axis=1).sum())  # a sidestep was chosen
        env.step(select_actions(logits, obs.mask))
    assert escapes > 0  # the deadlock escape (keyed randomness) was exercised


def test_logits_match_a_plain_per_agent_reading():
    """The vectorized gathers (flat ``take`` through a sink cell) give, for every robot not
    sidestepping, exactly -(distance to go after each move + STAY_COST for waiting +
    OCCUPIED_PENALTY for a move into a cell where the FOV shows an agent)."""
    from edge_agent.local_astar import OCCUPIED_PENALTY, STAY_COST
    from services.mapf.heuristics import UNREACHABLE

    grid = random_map(20, 20, 0.25, 6)
    n = 60
    env = LifelongEnv(grid, EnvConfig(agents=n, seed=2))
    pol = LocalAStar()
    pol.reset(grid, np.arange(n), env.cache, 1)
    f = env.observe().fov.shape[-1] // 2
    cross = [(f, f), (f - 1, f), (f + 1, f), (f, f - 1), (f, f + 1)]  # stay, up, down, left, right
    checked = 0
    for _ in range(40):
        obs = env.observe()
        logits = pol.act(obs)
        for k in range(n):
            if (logits[k] > 1e5).any():  # this robot sidesteps (keyed escape): another test
                continue
            field = env.cache.field(int(obs.goals[k]))
            for a in range(5):
                cell = int(grid.neighbors[obs.positions[k], a])
                want = float(UNREACHABLE if cell < 0 else field[cell])
                want += STAY_COST if a == 0 else OCCUPIED_PENALTY * (obs.fov[k, 1][cross[a]] > 0)
                assert logits[k, a] == np.float32(-want), (k, a)
            checked += 1
        env.step(select_actions(logits, obs.mask))
    assert checked > 30 * n


def test_same_logits_from_wire_observations():
    """Observations decoded from the bus are strided views into the message; the controller
    reads them exactly as it reads the world's own arrays."""
    from services.bus import schemas

    grid = maze_map(21, 21, 1, 3)
    n = 24
    env = LifelongEnv(grid, EnvConfig(agents=n, seed=5))
    direct, wire = LocalAStar(), LocalAStar()
    direct.reset(grid, np.arange(n), env.cache, 3)
    wire.reset(grid, np.arange(n), env.cache, 3)
    for t in range(50):
        obs = env.observe()
        (data,) = schemas.encode_obs_batch(t, 0, obs, [range(n)])
        got = schemas.decode(data)["obs"]
        assert not got.fov.flags.c_contiguous  # a view into the packed rows
        logits = direct.act(obs)
        assert np.array_equal(wire.act(got), logits)
        env.step(select_actions(logits, obs.mask))
