"""The lifelong environment: configuration, observations, task reassignment, bookkeeping and
determinism (the kernel's own rules are in test_kernel.py)."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st
from scipy.stats import chisquare, kstest

from edge_agent.local_astar import LocalAStar
from services.mapf.controller import select_actions
from services.mapf.env import ConfigError, EnvConfig, LifelongEnv
from services.mapf.fov import fov_peers
from services.mapf.grid import Grid, MapError
from services.mapf.kernel import EVENT_NAMES, WAIT_NAMES, kernel_step
from services.mapf.maps import empty_map, maze_map, random_map
from services.mapf.movingai import ScenEntry, parse_map
from services.mapf.observe import observe_kernel
from services.mapf.rng import keyed_uniforms

from .conftest import reference_bfs

UNR = 2**30


def reference_observation(grid: Grid, pos, goals, fov: int):
    """Plain-Python FOV tensors, mask and peer lists, with distances from a reference BFS."""
    h, w = grid.height, grid.width
    n, r = len(pos), fov // 2
    where = {int(c): i for i, c in enumerate(pos)}
    out = np.zeros((n, 3, fov, fov), np.float32)
    mask = np.zeros((n, 5), bool)
    peers = []
    for i in range(n):
        d = reference_bfs(grid.obstacles, int(goals[i]))
        pr, pc = divmod(int(pos[i]), w)
        mine = []
        for dy in range(fov):
            for dx in range(fov):
                rr, cc = pr + dy - r, pc + dx - r
                if not grid.is_free(rr, cc):
                    out[i, 0, dy, dx] = 1.0
                    continue
                cell = rr * w + cc
                j = where.get(cell)
                if j is not None and j != i:
                    out[i, 1, dy, dx] = 1.0
                    mine.append(j)
                if d[cell] < UNR and d[pos[i]] < UNR:
                    out[i, 2, dy, dx] = (d[pos[i]] - d[cell]) / max(fov - 1, 1)
        peers.append(mine)
        mask[i, 0] = True
        for a, (dr, dc) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1)), start=1):
            mask[i, a] = grid.is_free(pr + dr, pc + dc) and pos[i] != goals[i]
    return out, mask, peers


def run_with(env: LifelongEnv, steps: int, policy: str = "astar", seed: int = 0):
    """Step ``env`` with local-astar (or seeded random actions); returns the StepInfos."""
    pol = LocalAStar()
    pol.reset(env.grid, np.arange(env.n), env.cache, seed)
    rng = np.random.default_rng(seed)
    infos = []
    for _ in range(steps):
        obs = env.observe()
        a = select_actions(pol.act(obs), obs.mask) if policy == "astar" else rng.integers(0, 5, env.n)
        infos.append(env.step(a))
    return infos


# ------------------------------------------------------------------------------------ config
@pytest.mark.parametrize("kw,field", [
    (dict(agents=0), "agents"), (dict(agents=-3), "agents"), (dict(steps=-1), "steps"),
    (dict(fov=4), "fov"), (dict(fov=0), "fov"), (dict(eps=(-0.1, 0.0, 0.0)), "eps_stay"),
    (dict(eps=(0.0, 1.5, 0.0)), "eps_side"), (dict(eps=(0.0, 0.0, float("nan"))), "eps_back"),
    (dict(eps=(0.5, 0.4, 0.2)), "eps: stay + side + back must be <= 1"), (dict(eps=(0.1, 0.1)), "eps"),
])
def test_config_errors_name_the_field(kw, field):
    with pytest.raises(ConfigError) as e:
        EnvConfig(**kw).validate()
    assert str(e.value).startswith(field)


def test_agents_must_fit_on_the_map():
    g = Grid(np.array([[0, 1, 0, 0], [1, 1, 1, 0]], bool))  # one isolated cell and a 3-cell component
    EnvConfig(agents=3).validate(g)
    with pytest.raises(ConfigError, match=r"agents: 4 agents do not fit on map .*\(3 usable free cells\)"):
        EnvConfig(agents=4).validate(g)
    env = LifelongEnv(g, EnvConfig(agents=3, seed=1))
    assert set(env.pos.tolist()) == {2, 3, 7}  # the isolated cell 0 cannot host an agent with a goal
    EnvConfig(steps=0, eps=(1.0, 0.0, 0.0)).validate()  # edges of the valid ranges


# ------------------------------------------------------------------------------------ observations
@pytest.mark.parametrize("grid,n,fov", [
    (random_map(20, 24, 0.25, 3), 60, 7), (maze_map(15, 17, 1, 2), 25, 7), (random_map(12, 9, 0.3, 5), 40, 5),
    (random_map(16, 16, 0.2, 8), 30, 9), (empty_map(3, 3), 4, 7), (random_map(10, 10, 0.2, 1), 20, 1),
    (Grid(np.array([[0, 0, 1, 0, 0]] * 4, bool)), 6, 3),
], ids=["random-7", "maze-7", "random-5", "random-9", "tiny-3x3", "fov-1", "two-components"])
def test_observation_matches_reference(grid, n, fov):
    env = LifelongEnv(grid, EnvConfig(agents=n, seed=4, fov=fov))
    for t in range(6):
        obs = env.observe()
        ref, mask, peers = reference_observation(grid, env.pos, env.goals, fov)
        assert obs.fov.shape == (n, 3, fov, fov) and obs.fov.dtype == np.float32
        np.testing.assert_allclose(obs.fov, ref, rtol=0, atol=1e-6)
        assert np.array_equal(obs.mask, mask)
        assert [obs.peers[obs.peer_ptr[i]:obs.peer_ptr[i + 1]].tolist() for i in range(n)] == peers
        assert np.array_equal(obs.peer_pos, env.pos[obs.peers])
        h, w = grid.height, grid.width
        rc = np.stack([env.pos // w, env.pos % w], 1)
        grc = np.stack([env.goals // w, env.goals % w], 1)
        np.testing.assert_allclose(obs.goal_vec, (grc - rc) / max(h, w), atol=1e-6)
        np.testing.assert_allclose(obs.coords, rc / [max(h - 1, 1), max(w - 1, 1)], atol=1e-6)
        assert np.array_equal(obs.positions, env.pos) and np.array_equal(obs.goals, env.goals)
        assert obs.t == env.t and np.array_equal(obs.agent_ids, np.arange(n))
        # The plain reference kernel (observe_kernel) agrees with the fast padded one.
        f2, m2 = np.empty_like(obs.fov), np.empty_like(obs.mask)
        cnt, buf = np.empty(n, np.int64), np.empty((n, fov * fov), np.int64)
        observe_kernel(env.pos, env.goals, env.goal_dist, grid.obstacles, env.occ, fov, grid.neighbors, f2, m2, cnt,
                       buf)
        assert np.array_equal(f2, obs.fov) and np.array_equal(m2, obs.mask)
        assert np.array_equal(np.diff(obs.peer_ptr), cnt)
        # The radio side's peer lists (positions only) agree with the observation's.
        ptr, pl = fov_peers(grid, env.pos, fov)
        assert np.array_equal(ptr, obs.peer_ptr) and np.array_equal(pl, obs.peers)
        env.step(np.random.default_rng(t).integers(0, 5, n))


def test_fov_channels_by_hand():
    # 5x5 map, obstacle at (1, 2); agent 0 in the top-left corner, agent 1 at (0, 2), agent 2 at (2, 0).
    g = parse_map("type octile\nheight 5\nwidth 5\nmap\n.....\n..@..\n.....\n.....\n.....\n", "hand.map")
    env = LifelongEnv(g, EnvConfig(agents=3, seed=0, fov=5))
    env.pos = np.array([g.cell(0, 0), g.cell(0, 2), g.cell(2, 0)])
    env.goals = np.array([g.cell(0, 1), g.cell(4, 4), g.cell(0, 0)])
    env.occ[:] = -1
    env.occ[env.pos] = np.arange(3)
    env._refresh_fields(np.arange(3))
    obs = env.observe()
    ob, ag, guide = obs.fov[0]
    # The window is centred on (0, 0): rows/cols 0-1 of the window are outside the map.
    assert (ob[:2, :] == 1).all() and (ob[:, :2] == 1).all()
    assert ob[3, 4] == 1  # the obstacle at (1, 2)
    assert ob[2:, 2:].sum() == 1
    assert ag[2, 2] == 0  # the agent itself is not marked
    assert ag[2, 4] == 1 and ag[4, 2] == 1 and ag.sum() == 2
    assert (ag[ob == 1] == 0).all() and (guide[ob == 1] == 0).all()
    # Guide: d(self) = 1 (goal is the right neighbour): +1/4 at the goal, -1/4 below, 0 at self.
    assert guide[2, 2] == 0 and guide[2, 3] == pytest.approx(0.25) and guide[3, 2] == pytest.approx(-0.25)
    assert obs.mask[0].tolist() == [True, False, True, False, True]  # up/left are outside
    assert obs.peers[obs.peer_ptr[0]:obs.peer_ptr[1]].tolist() == [1, 2]
    assert obs.mask[1].tolist() == [True, False, False, True, True]  # down is the obstacle
    sub = obs.subset(np.array([2, 0]))
    assert np.array_equal(sub.fov, obs.fov[[2, 0]]) and sub.agent_ids.tolist() == [2, 0]
    assert sub.peers[sub.peer_ptr[1]:sub.peer_ptr[2]].tolist() == [1, 2]
    assert np.array_equal(sub.peer_pos, env.pos[sub.peers])
    assert np.array_equal(env.observe(np.array([2, 0])).fov, sub.fov)


def test_observations_are_fresh_arrays():
    env = LifelongEnv(random_map(10, 10, 0.2, 1), EnvConfig(agents=10, seed=0))
    a = env.observe()
    keep = a.fov.copy()
    env.step(np.ones(10, np.int64))
    b = env.observe()
    assert np.array_equal(a.fov, keep)  # an old observation is not overwritten by a later step
    a.positions[:] = -5
    assert (env.pos >= 0).all()


# ------------------------------------------------------------------------------------ tasks
def test_random_goals_same_component_never_own_cell():
    # Three components of different sizes.
    obs = np.zeros((7, 9), bool)
    obs[3, :] = True
    obs[:3, 4] = True
    g = Grid(obs)
    assert len(g.component_size) == 3
    env = LifelongEnv(g, EnvConfig(agents=12, seed=2, eps=(0.0, 0.0, 0.0)))
    pol = LocalAStar()
    pol.reset(g, np.arange(12), env.cache, 0)

    def check(pos, goals):
        assert (goals != pos).all()
        assert (g.component[goals] == g.component[pos]).all()

    check(env.pos, env.goals)
    reassigned = 0
    for _ in range(150):
        obs_ = env.observe()
        old_goals = env.goals.copy()
        info = env.step(select_actions(pol.act(obs_), obs_.mask))
        done = np.flatnonzero(info.completed)
        assert np.array_equal(env.pos[done], old_goals[done])  # completed where the goal was
        check(env.pos, info.new_goals)
        keep = np.flatnonzero(~info.completed)
        assert np.array_equal(info.new_goals[keep], old_goals[keep])  # others keep their goal
        reassigned += len(done)
    assert reassigned == env.episode.completed > 20


def test_random_goal_draw_is_uniform_over_the_component():
    g = random_map(12, 12, 0.25, 6)
    env = LifelongEnv(g, EnvConfig(agents=1, seed=3))
    cell = int(env.pos[0])
    comp = np.flatnonzero(g.component == g.component[cell])
    draws = []
    for _ in range(30 * (len(comp) - 1)):
        env._assign_random_goals(np.array([0]))
        draws.append(int(env.goals[0]))
    draws = np.array(draws)
    assert cell not in draws and np.isin(draws, comp).all()
    others = comp[comp != cell]
    counts = np.array([(draws == c).sum() for c in others])
    assert chisquare(counts).pvalue > 1e-3


def _scen_env(tmp_path, grid_text: str, entries, agents: int):
    g = parse_map(grid_text, "s.map")
    scen = [ScenEntry(0, "s.map", s, t, 0.0) for s, t in entries]
    return LifelongEnv(g, EnvConfig(agents=agents, seed=0, eps=(0.0, 0.0, 0.0)), scen)


# A 6x6 map whose right column is cut off by a wall of obstacles (a second component).
SCEN_MAP = "type octile\nheight 6\nwidth 6\nmap\n" + "....@.\n" * 6


def test_scen_task_queue_in_order(tmp_path):
    entries = [((0, 0), (0, 3)),  # agent 0's first task
               ((5, 0), (2, 2)),  # entry 1 (only entry 0's start is used)
               ((0, 0), (2, 2)),  # entry 2: the agent is standing on this goal: skipped
               ((0, 0), (4, 1)),  # entry 3
               ((0, 0), (1, 5)),  # entry 4: other component: skipped
               ((0, 0), (0, 0))]  # entry 5; then the queue wraps to entry 0 (goal (0, 3))
    env = _scen_env(tmp_path, SCEN_MAP, entries, agents=1)
    g = env.grid
    assert env.pos.tolist() == [g.cell(0, 0)] and env.goals.tolist() == [g.cell(0, 3)]
    seen = [g.cell(0, 3)]
    for info in run_with(env, 60):
        if info.completed[0]:
            seen.append(int(info.new_goals[0]))
    expect = [(0, 3), (2, 2), (4, 1), (0, 0), (0, 3), (2, 2), (4, 1)]
    assert seen[:len(expect)] == [g.cell(*rc) for rc in expect]


def test_scen_same_step_completions_served_in_id_order(tmp_path):
    # Agents 0 and 1 are one move from their goals and both arrive at step 0; agent 0 is served first.
    entries = [((0, 0), (0, 1)), ((5, 3), (4, 3)), ((2, 0), (3, 0)), ((0, 0), (5, 0)), ((0, 0), (5, 2))]
    env = _scen_env(tmp_path, SCEN_MAP, entries, agents=3)
    g = env.grid
    info = run_with(env, 1)[0]
    assert info.completed.tolist() == [True, True, True]
    assert info.new_goals.tolist() == [g.cell(5, 0), g.cell(5, 2), g.cell(0, 1)]  # entries 3, 4, then wrap to 0


def test_scen_errors(tmp_path):
    with pytest.raises(ConfigError, match="agents: scenario has 1 entries, fewer than 2 agents"):
        _scen_env(tmp_path, SCEN_MAP, [((0, 0), (0, 1))], agents=2)
    with pytest.raises(ConfigError, match="share a start cell"):
        _scen_env(tmp_path, SCEN_MAP, [((0, 0), (0, 1)), ((0, 0), (2, 2))], agents=2)
    with pytest.raises(MapError, match="goal unreachable"):
        _scen_env(tmp_path, SCEN_MAP, [((0, 0), (3, 5))], agents=1)


def test_shared_scen_starts_and_goals(maps_dir, scen_dir):
    from services.mapf.movingai import read_map, read_scen

    g = read_map(maps_dir / "random-32-32-20.map")
    scen = read_scen(scen_dir / "random-32-32-20-random-1.scen", g)
    env = LifelongEnv(g, EnvConfig(agents=50, seed=0), scen)
    assert env.pos.tolist() == [g.cell(*e.start) for e in scen[:50]]
    assert env.goals.tolist() == [g.cell(*e.goal) for e in scen[:50]]


# ------------------------------------------------------------------------------------ bookkeeping
def test_episode_counts_equal_the_sum_of_step_infos():
    env = LifelongEnv(random_map(16, 16, 0.2, 2), EnvConfig(agents=60, seed=5, eps=(0.1, 0.1, 0.05)))
    infos = run_with(env, 80)
    ev = {name: sum(int(np.count_nonzero(i.events & (1 << b))) for i in infos) for b, name in enumerate(EVENT_NAMES)}
    waits = np.sum([np.bincount(i.wait, minlength=len(WAIT_NAMES)) for i in infos], axis=0)
    assert env.episode.event_counts == ev
    assert env.episode.wait_counts == {name: int(waits[k]) for k, name in enumerate(WAIT_NAMES) if k}
    assert env.episode.completed == sum(int(i.completed.sum()) for i in infos) > 0
    assert all(np.array_equal(i.moved, i.wait == 0) for i in infos)
    assert [i.t for i in infos] == list(range(80)) and env.t == 80 and env.done is False
    assert env.throughput == pytest.approx(env.episode.completed / 80)


def test_env_kernel_frequencies():
    """Through the environment's own seeded stream: among move intents, the kernel turns a
    fraction eps_stay into stays and eps_stay + eps_side + eps_back into slips, whatever the
    agents run into; stay intents never slip."""
    eps = (0.1, 0.15, 0.05)
    env = LifelongEnv(random_map(30, 30, 0.2, 3), EnvConfig(agents=100, seed=8, eps=eps))
    rng = np.random.default_rng(1)
    moves = stays_k = slips = 0
    for _ in range(200):
        a = rng.integers(0, 5, 100)
        info = env.step(a)
        m = a != 0
        moves += int(m.sum())
        stays_k += int((info.wait == WAIT_NAMES.index("kernel")).sum())
        slips += int((info.events & (1 << EVENT_NAMES.index("slip")) > 0).sum())
        assert not (info.events[~m] & (1 << EVENT_NAMES.index("slip"))).any()
    for got, p in ((stays_k, eps[0]), (slips, sum(eps))):
        sd = np.sqrt(moves * p * (1 - p))
        assert abs(got - moves * p) < 4 * sd, (got, moves * p)


def test_step_rejects_bad_actions_without_changing_state():
    env = LifelongEnv(random_map(8, 8, 0.1, 1), EnvConfig(agents=5, seed=0))
    pos, t = env.pos.copy(), env.t
    with pytest.raises(ValueError, match=r"actions: expected shape \(5,\)"):
        env.step(np.zeros(4, np.int64))
    with pytest.raises(ValueError, match="each action must be in 0..4"):
        env.step(np.array([0, 1, 2, 5, 0]))
    with pytest.raises(ValueError, match="each action must be in 0..4"):
        env.step(np.array([0, -1, 2, 3, 0]))
    assert np.array_equal(env.pos, pos) and env.t == t
    env.step([0, 1, 2, 3, 4])  # lists are fine


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 40), density=st.floats(0.0, 0.4),
       eps=st.sampled_from([(0.0, 0.0, 0.0), (0.05, 0.05, 0.0), (0.2, 0.3, 0.2)]))
def test_env_invariants(seed, n, density, eps):
    grid = random_map(9, 11, density, seed)
    assume(int(grid.component_size[grid.component_size >= 2].sum()) >= n)
    env = LifelongEnv(grid, EnvConfig(agents=n, steps=10, seed=seed, eps=eps))
    rng = np.random.default_rng(seed)
    for _ in range(10):
        before, goals_before = env.pos.copy(), env.goals.copy()
        info = env.step(rng.integers(0, 5, n))
        after = env.pos
        assert len(np.unique(after)) == n and not grid.obstacles.ravel()[after].any()
        assert np.all(np.abs(after // 11 - before // 11) + np.abs(after % 11 - before % 11) <= 1)
        assert np.array_equal(info.moved, after != before)
        assert np.array_equal(info.completed, after == goals_before)
        assert np.array_equal(info.new_goals, env.goals) and (env.goals != after).all()
        assert (grid.component[env.goals] == grid.component[after]).all()
        occ = np.full(grid.size, -1)
        occ[after] = np.arange(n)
        assert np.array_equal(env.occ, occ)
    assert env.done


# ------------------------------------------------------------------------------------ determinism
def test_same_seed_same_trajectory_and_reset():
    def trajectory(seed):
        env = LifelongEnv(random_map(20, 20, 0.2, 1), EnvConfig(agents=40, seed=seed))
        first = env.observe()
        infos = run_with(env, 40)
        return env, first, np.array([i.new_goals for i in infos]), np.array([i.events for i in infos])

    env, first, goals_a, events_a = trajectory(3)
    _, _, goals_b, events_b = trajectory(3)
    _, _, goals_c, _ = trajectory(4)
    assert np.array_equal(goals_a, goals_b) and np.array_equal(events_a, events_b)
    assert not np.array_equal(goals_a, goals_c)
    again = env.reset()
    assert env.t == 0 and env.episode.completed == 0
    assert np.array_equal(again.positions, first.positions) and np.array_equal(again.fov, first.fov)


def test_kernel_uniforms_are_the_per_step_stream():
    """The environment draws its kernel uniforms ahead in blocks; the trajectory must be the one of
    one (3, N) draw per step from default_rng([seed, 1]), replayed here through kernel_step."""
    grid = random_map(14, 14, 0.2, 9)
    n, seed, eps = 50, 11, (0.1, 0.2, 0.1)
    env = LifelongEnv(grid, EnvConfig(agents=n, seed=seed, eps=eps))
    rng = np.random.default_rng([seed, 1])
    pos = env.pos.copy()
    occ = env.occ.copy()
    scratch = np.full(grid.size, -1, np.int64)
    acts = np.random.default_rng(0).integers(0, 5, (300, n))
    for t in range(300):
        goals = env.goals.copy()
        env.step(acts[t])
        u = rng.random((3, n))
        new = np.empty(n, np.int64)
        kernel_step(pos, acts[t], goals, u[0], u[1], u[2], grid.neighbors, *eps, occ, scratch, new,
                    np.empty(n, np.uint8), np.empty(n, np.uint8))
        pos = new
        assert np.array_equal(env.pos, pos), t


def test_keyed_uniforms():
    ids = np.arange(1000)
    u = keyed_uniforms(7, 5, 3, ids, 4)
    assert u.shape == (1000, 4) and (u >= 0).all() and (u < 1).all()
    assert np.array_equal(u, keyed_uniforms(7, 5, 3, ids, 4))  # deterministic
    sub = np.array([999, 3, 500, 3])
    assert np.array_equal(keyed_uniforms(7, 5, 3, sub, 4), u[sub])  # any subset, any order: same rows
    assert np.array_equal(keyed_uniforms(7, 5, 3, ids, 2), u[:, :2])
    for other in (keyed_uniforms(8, 5, 3, ids, 4), keyed_uniforms(7, 6, 3, ids, 4), keyed_uniforms(7, 5, 4, ids, 4)):
        assert np.isclose(other, u).mean() < 0.01
    big = keyed_uniforms(1, 2, 3, np.arange(20000), 2)
    assert kstest(big[:, 0], "uniform").pvalue > 1e-3
    assert abs(np.corrcoef(big[:, 0], big[:, 1])[0, 1]) < 0.03
    assert abs(np.corrcoef(big[:-1, 0], big[1:, 0])[0, 1]) < 0.03
