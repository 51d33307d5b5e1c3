"""The cloud's mirror of the local network and the fused context (issue 13, parts 1 and 2).

- The mirror reconstructs the edge's logits from the int8 hidden state as sent: equal to the
  NumPy edge runtime's policy head on the same dequantized state (1e-5), and to the edge's true
  logits within the exact int8 bound ``(s/2) ||W_pi[a]||_1`` (the measured error is printed).
- A mirror step on a cloud-built observation equals ``GruNet.step`` on the same arrays, and the
  cloud's observation of true positions equals the world's.
- The context: shapes, channels that agree with the FOV (guide, obstacles, agents), mass
  conservation of the belief map, the kernel's move distribution in a corridor, broader beliefs
  for stale reports, PER higher in NLoS than in LoS for the same bits, and no ground truth.
"""
from __future__ import annotations

import ast
from math import comb
from pathlib import Path

import numpy as np
import pytest
import torch

from services.bus import packets
from services.learn.local_net import LocalNet, export_npz
from services.mapf.controller import CloudView, select_actions
from services.mapf.env import EnvConfig, LifelongEnv
from services.mapf.grid import Grid
from services.mapf.heuristics import DistanceCache
from services.mapf.maps import resolve_map
from services.radio.config import RadioConfig
from services.radio.snr_field import SnrField

from cloud_server.context import ContextBuilder, ContextConfig, channel_names, kernel_matrix
from cloud_server.mirror import CloudObserver, Mirror
from edge_agent.gru_net import GruNet
from edge_agent.local_gru import WEIGHTS_DIR, LocalGru

pytestmark = pytest.mark.timeout(120)

REPO = Path(__file__).resolve().parents[1]
WEIGHTS = WEIGHTS_DIR / "local-gru.npz"
GEN = "gen:random:24x24:0.15:seed=3"
EPS = (0.05, 0.05, 0.0)


@pytest.fixture(scope="module")
def mirror():
    return Mirror(WEIGHTS, threads=1)


@pytest.fixture(scope="module")
def episode():
    """An episode of the shipped local-gru on a generated map: per step the world's observation,
    the edge's logits and its h_t (what the UL carries)."""
    grid = resolve_map(GEN)
    cache = DistanceCache(grid)
    n = 24
    env = LifelongEnv(grid, EnvConfig(agents=n, seed=7, eps=EPS), cache=cache)
    edge = LocalGru(WEIGHTS)
    edge.reset(grid, np.arange(n), cache, 7)
    rng = np.random.default_rng(7)
    steps = []
    obs = env.observe()
    for _ in range(24):
        lg = edge.act(obs)
        steps.append((obs, lg.copy(), edge.hidden.copy(), env.goals.copy()))
        env.step(select_actions(lg, obs.mask, True, rng.random(n)))
        obs = env.observe()
    return grid, cache, env, steps


def _certain_net(tmp_path, action: int) -> Path:
    """A local network whose policy is a certain ``action`` whatever it sees (policy head: zero
    weights, bias +20 on the action, -20 elsewhere)."""
    torch.manual_seed(0)
    net = LocalNet()
    with torch.no_grad():
        net.pi.weight.zero_()
        net.pi.bias.fill_(-20.0)
        net.pi.bias[action] = 20.0
    path = tmp_path / f"certain-{action}.npz"
    export_npz(net, str(path))
    return path


def _view(t, positions, last_seen, goals, hidden, answer=None):
    n = len(positions)
    answer = np.ones(n, bool) if answer is None else answer
    return CloudView(t, np.asarray(positions, np.int64), np.asarray(last_seen, np.int64), np.asarray(goals, np.int64),
                     np.asarray(last_seen) == t, np.asarray(answer, bool), np.asarray(hidden, np.float32))


# ------------------------------------------------------------------ 1. the mirror
def test_mirror_logits_from_the_int8_ul_equal_the_edge_head_and_the_edge_logits_within_the_int8_bound(mirror, episode):
    grid, _, _, steps = episode
    gnet = GruNet(WEIGHTS)
    worst_edge, worst_ratio = 0.0, 0.0
    for obs, edge_logits, hidden, _ in steps:
        for i in range(obs.n):
            rc = grid.rc(obs.positions[i:i + 1])[0]
            data = packets.encode_ul(obs.t, i, rc, np.zeros(0, np.int64), np.zeros((0, 2), np.int64), hidden[i:i + 1])
            ids, lg = mirror.logits_from_ul(data)
            assert ids.tolist() == [i]
            h_hat = packets.decode_ul(data).hidden
            # the NumPy edge runtime's policy head on the same dequantized state
            edge_head = (h_hat @ gnet._w_heads + gnet._b_heads)[:, :5]
            np.testing.assert_allclose(lg, edge_head, atol=1e-5, rtol=0)
            # the edge's true logits, within the exact int8 bound
            err = np.abs(lg - edge_logits[i:i + 1])
            bound = mirror.quantization_bound(hidden[i:i + 1])
            assert np.all(err <= bound + 1e-5)
            worst_edge = max(worst_edge, float(err.max()))
            worst_ratio = max(worst_ratio, float((err / bound).max()))
    print(f"\nmirror vs edge logits: max |error| {worst_edge:.2e}, at most {worst_ratio:.2f} of the int8 bound")
    assert worst_edge < 0.05


def test_mirror_reads_sender_and_peer_states_from_one_ul(mirror, episode):
    grid, _, _, steps = episode
    obs, edge_logits, hidden, _ = steps[-1]
    i = int(np.argmax(np.diff(obs.peer_ptr)))
    peers = obs.peers[obs.peer_ptr[i]:obs.peer_ptr[i + 1]]
    assert len(peers) >= 1
    ids = np.concatenate([[i], peers])
    data = packets.encode_ul(obs.t, i, grid.rc(obs.positions[i:i + 1])[0], peers, grid.rc(obs.positions[peers]),
                             hidden[ids])
    got_ids, lg = mirror.logits_from_ul(data)
    assert got_ids.tolist() == ids.tolist()
    assert np.all(np.abs(lg - edge_logits[ids]) <= mirror.quantization_bound(hidden[ids]) + 1e-5)
    with pytest.raises(ValueError, match="no hidden"):
        mirror.logits_from_ul(packets.encode_ul(0, 1, (0, 0), [], []))


def test_cloud_observation_of_true_positions_is_the_worlds_and_a_mirror_step_equals_the_edge_step(mirror, episode):
    grid, cache, _, steps = episode
    gnet = GruNet(WEIGHTS)
    observer = CloudObserver(grid, cache, mirror.fov)
    for obs, _, hidden, goals in steps[::6]:
        n = obs.n
        view = _view(obs.t, obs.positions, np.full(n, obs.t), goals, hidden)
        co = observer.observe_view(view)
        assert co.agent_ids.tolist() == list(range(n))
        for a in ("fov", "mask", "goal_vec", "coords", "peer_ptr", "peers", "peer_pos"):
            np.testing.assert_array_equal(getattr(co, a), getattr(obs, a), err_msg=a)
        h_prev = np.asarray(packets.decode_ul(packets.encode_ul(0, 0, (0, 0), np.arange(1, n), np.zeros((n - 1, 2)),
                                                                hidden)).hidden)
        lm, vm, hm = mirror.step(co.fov, co.goal_vec, co.coords, h_prev)
        le, ve, he = gnet.step(co.fov, co.goal_vec, co.coords, h_prev)
        np.testing.assert_allclose(lm, le, atol=1e-5, rtol=0)
        np.testing.assert_allclose(vm, ve, atol=1e-5, rtol=0)
        np.testing.assert_allclose(hm, he, atol=1e-5, rtol=0)


# ------------------------------------------------------------------ 2. the context
def _builder(grid, cache, mirror, radio=None, **cfg):
    return ContextBuilder(grid, mirror, cache, SnrField(grid, radio or RadioConfig(), 0), ContextConfig(**cfg))


@pytest.mark.parametrize("crop,horizon", [(7, 3), (9, 2), (5, 1)])
def test_context_shapes_and_channels_agree_with_the_fov(mirror, episode, crop, horizon):
    grid, cache, _, steps = episode
    obs, edge_logits, hidden, goals = steps[10]
    n = obs.n
    answer = np.arange(n) % 3 != 0
    view = _view(obs.t, obs.positions, np.full(n, obs.t), goals, hidden, answer)
    b = _builder(grid, cache, mirror, crop=crop, horizon=horizon)
    ctx = b.build(view)
    c = 3 + (horizon + 1) + horizon
    assert ctx.channels == channel_names(horizon) and len(ctx.channels) == c
    assert ctx.agents.tolist() == np.flatnonzero(answer).tolist()
    assert ctx.x.shape == (len(ctx.agents), c, crop, crop) and ctx.x.dtype == np.float32
    assert ctx.logits.shape == (len(ctx.agents), 5) and ctx.mask.shape == (len(ctx.agents), 5)
    assert ctx.tensor().shape == ctx.x.shape and np.isfinite(ctx.x).all()
    np.testing.assert_array_equal(ctx.mask, obs.mask[ctx.agents])
    assert np.all(np.abs(ctx.logits - edge_logits[ctx.agents]) <= mirror.quantization_bound(hidden[ctx.agents]) + 1e-5)
    if crop == 7:  # the FOV's size: obstacles, guide and (all reports fresh) agents at t are the FOV's channels
        f = obs.fov[ctx.agents]
        np.testing.assert_array_equal(ctx.x[:, 0], f[:, 0])
        np.testing.assert_allclose(ctx.x[:, 1], f[:, 2], atol=1e-6)
        np.testing.assert_allclose(ctx.x[:, 3], f[:, 1], atol=1e-6)
    per = ctx.x[:, 2]
    assert per.min() >= 0.0 and per.max() <= 1.0


def test_belief_mass_is_the_number_of_known_agents(mirror, episode):
    grid, cache, _, steps = episode
    obs, _, hidden, goals = steps[12]
    n, t = obs.n, obs.t
    pos = obs.positions.copy()
    last = np.full(n, t)
    last[[1, 4, 9]] = t - np.array([1, 3, 6])  # stale reports
    pos[2], last[2] = -1, -1  # never heard of
    pos[5], last[5] = pos[6], t - 2  # a stale report in a cell agent 6 was just reported in: contradicted
    view = _view(t, pos, last, goals, hidden)
    b = _builder(grid, cache, mirror)
    ro = b.rollout(view)
    assert sorted(ro.ids.tolist()) == sorted(set(range(n)) - {2, 5})
    m = len(ro.ids)
    for tau in range(ro.belief.shape[0]):
        assert abs(float(ro.belief[tau].sum(dtype=np.float64)) - m) < 1e-4
        assert np.allclose(ro.belief[tau].sum(axis=(1, 2)), 1.0, atol=1e-5)
    assert ro.catchup[ro.ids.tolist().index(9)] == 2  # age 6 clipped at max_catchup
    ctx = b.build(view, agents=np.arange(n))
    assert 2 not in ctx.agents and 5 not in ctx.agents and len(ctx.agents) == m
    # with the default 7x7 crop and H = 3 a fresh agent's own mass stays inside its crop
    fresh = ctx.age == 0
    own = ctx.x[fresh][:, 3 + 4:].sum(axis=(2, 3))
    np.testing.assert_allclose(own, 1.0, atol=1e-5)
    # mass never sits on obstacles
    assert np.all(ctx.x[:, 3:][np.broadcast_to(ctx.x[:, :1] > 0, ctx.x[:, 3:].shape)] == 0)


def test_a_certain_move_in_a_corridor_moves_the_mass_as_the_kernel_says(tmp_path):
    obst = np.ones((3, 20), bool)
    obst[1, :] = False  # a one-wide corridor: side slips hit walls and bounce to stay
    grid = Grid(obst, "corridor")
    cache = DistanceCache(grid)
    mir = Mirror(_certain_net(tmp_path, 4), threads=1)  # always "right"
    b = _builder(grid, cache, mir, horizon=3, eps=EPS)
    start, goal = grid.cell(1, 2), grid.cell(1, 19)
    view = _view(5, [start], [5], [goal], np.zeros((1, mir.d_h)))
    ctx = b.build(view)
    fwd = 1.0 - sum(EPS)
    stay = 1.0 - fwd  # eps_stay, plus both side slips bounced by the walls
    row = ctx.x[0, 3 + 4:, 3, :]  # own occupancy at t+1..t+3 along the corridor row of the crop
    # crop column 3 is the agent's cell, column 3 + j is j cells to the right
    want = np.zeros((3, 7))
    for tau in (1, 2, 3):
        for j in range(tau + 1):  # j moves forward out of tau steps (binomial)
            want[tau - 1, 3 + j] = comb(tau, j) * fwd ** j * stay ** (tau - j)
    np.testing.assert_allclose(row, want, atol=1e-6)
    assert ctx.x[0, 3 + 4:, [0, 2]].sum() == 0  # nothing in the walls
    # on open floor the side slips are real moves: eps_side / 2 each, eps_stay stays
    grid2 = Grid(np.zeros((9, 9), bool), "open")
    b2 = _builder(grid2, DistanceCache(grid2), mir, horizon=1, eps=EPS)
    v2 = _view(0, [grid2.cell(4, 4)], [0], [grid2.cell(4, 8)], np.zeros((1, mir.d_h)))
    s1 = b2.build(v2).x[0, 3 + 2]  # self_1
    assert s1[3, 4] == pytest.approx(fwd, abs=1e-6) and s1[3, 3] == pytest.approx(EPS[0], abs=1e-6)
    assert s1[2, 3] == pytest.approx(EPS[1] / 2, abs=1e-6) and s1[4, 3] == pytest.approx(EPS[1] / 2, abs=1e-6)
    np.testing.assert_allclose(kernel_matrix(*EPS).sum(axis=1), 1.0)


def _spread(win: np.ndarray) -> float:
    """Mean squared distance of a window's mass from its centre."""
    r = win.shape[0] // 2
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    return float((win * (yy ** 2 + xx ** 2)).sum() / win.sum())


def test_stale_reports_give_broader_beliefs(mirror, tmp_path):
    grid = Grid(np.zeros((15, 15), bool), "open")
    cache = DistanceCache(grid)
    mir = Mirror(_certain_net(tmp_path, 4), threads=1)
    b = _builder(grid, cache, mir, horizon=2, max_catchup=3)
    t = 10
    cells = [grid.cell(2, 2), grid.cell(7, 2), grid.cell(12, 2)]
    goals = [grid.cell(2, 14), grid.cell(7, 14), grid.cell(12, 14)]
    view = _view(t, cells, [t, t - 1, t - 3], goals, np.zeros((3, mir.d_h)))
    ro = b.rollout(view)
    order = np.argsort(ro.ids)
    spreads = [_spread(ro.belief[-1, i]) for i in order]
    peaks = [float(ro.belief[-1, i].max()) for i in order]
    assert spreads[0] < spreads[1] < spreads[2]
    assert peaks[0] > peaks[1] > peaks[2]
    assert ro.catchup[order].tolist() == [0, 1, 3]
    # the shipped policy too: staler reports spread further
    v2 = _view(t, cells, [t, t - 1, t - 3], goals, np.zeros((3, mirror.d_h)))
    ro2 = _builder(grid, cache, mirror, horizon=2, max_catchup=3).rollout(v2)
    sp2 = [_spread(ro2.belief[-1, i]) for i in np.argsort(ro2.ids)]
    assert sp2[0] < sp2[2]


def test_per_map_is_higher_in_nlos_than_in_los_for_the_same_bits_and_grows_with_the_packet(mirror):
    obst = np.zeros((41, 41), bool)
    obst[14:27, 14] = True  # a wall west of the AP at (20, 20): the cells behind it are NLoS
    grid = Grid(obst, "wall")
    radio = RadioConfig(shadowing=False)
    field = SnrField(grid, radio, 0)
    b = _builder(grid, DistanceCache(grid), mirror, radio=radio)
    rows = b.per.ensure(np.array([0, 6]))
    tab = b.per.table
    free = ~obst.ravel()
    los, dist = field.los.ravel(), field.distance_m.ravel()
    nlos_cells = np.flatnonzero(free & ~los)
    assert len(nlos_cells) > 10
    pairs = 0
    for c in nlos_cells:
        same = np.flatnonzero(free & los & (np.abs(dist - dist[c]) < 1e-9))
        for p in rows:
            assert np.all(tab[p, c] >= tab[p, same] - 1e-7)
        pairs += len(same)
        if len(same):
            assert tab[rows[0], c] > tab[rows[0], same].max() or tab[rows[0], c] == pytest.approx(1.0)
    assert pairs > 10
    assert np.all(tab[rows[1], free] >= tab[rows[0], free] - 1e-7)  # more peers: a longer UL, more loss
    assert (tab[rows[1], free] > tab[rows[0], free] + 1e-3).any()
    assert np.all(tab[:, obst.ravel()] == 1.0)
    # the crop reads the table of the agent's own packet size: a lone agent sends 0 peers
    a = grid.cell(20, 10)  # west of the wall, NLoS
    view = _view(0, [a], [0], [grid.cell(20, 30)], np.zeros((1, mirror.d_h)))
    ctx = b.build(view)
    r, c = 20, 10
    np.testing.assert_allclose(ctx.x[0, 2], tab[0].reshape(41, 41)[r - 3:r + 4, c - 3:c + 4], atol=0)


def test_the_context_reads_no_ground_truth(mirror, episode):
    # statically: neither module imports the world, the env, the edge or the channel
    forbidden = ("services.world", "services.mapf.env", "services.runner", "edge_agent", "channel_emulator")
    for mod in ("cloud_server/mirror.py", "cloud_server/context.py"):
        tree = ast.parse((REPO / mod).read_text())
        names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        names += [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
        assert not [m for m in names if m.startswith(forbidden)], mod
    # behaviourally: the output is a function of the CloudView; where the world has moved on but
    # no report came, nothing changes, and a new report changes exactly what it says
    grid, cache, _, steps = episode
    obs, _, hidden, goals = steps[5]
    later, _, _, _ = steps[9]  # the world four steps on
    n, t = obs.n, obs.t
    view = _view(t, obs.positions, np.full(n, t), goals, hidden)
    b = _builder(grid, cache, mirror)
    a1 = b.build(view)
    a2 = b.build(view)  # same view, world has advanced (the builder never sees it)
    np.testing.assert_array_equal(a1.x, a2.x)
    moved = np.flatnonzero(later.positions != obs.positions)
    assert len(moved)
    view2 = _view(t, np.where(np.isin(np.arange(n), moved[:1]), later.positions, obs.positions), np.full(n, t), goals,
                  hidden)
    assert not np.array_equal(b.build(view2).x, a1.x)


def test_only_agents_near_an_answered_agent_are_steered_and_the_rest_still_carry_their_mass(mirror):
    grid = Grid(np.zeros((40, 40), bool), "open")
    b = _builder(grid, DistanceCache(grid), mirror, horizon=3)
    cells = [grid.cell(5, 5), grid.cell(5, 9), grid.cell(30, 30), grid.cell(34, 5)]
    goals = [grid.cell(20, 20)] * 4
    rng = np.random.default_rng(0)
    hidden = rng.uniform(-0.5, 0.5, (4, mirror.d_h)).astype(np.float32)
    answer = np.array([True, False, False, False])
    view = _view(3, cells, [3, 3, 3, 3], goals, hidden, answer)
    ctx = b.build(view)
    ro = ctx.rollout
    steered = dict(zip(ro.ids.tolist(), ro.steered.tolist()))
    assert steered == {0: True, 1: True, 2: False, 3: False}  # reach: k // 2 + R = 3 + 3
    assert ro.gru_agent_steps == 2 * 2  # two steered fresh agents, H - 1 GRU steps each
    assert np.allclose(ro.belief.sum(axis=(2, 3)), 1.0, atol=1e-5)
    full = b.build(view, agents=np.arange(4))
    i0 = full.agents.tolist().index(0)
    # Far agents change nothing the crop reads, up to float32 rounding: the steered agents' GRU
    # roll-outs run as one torch batch (2 agents here, 4 in `full`), and a GEMM's blocking, hence
    # its summation order, depends on the batch shape and on the CPU's kernels (22 of 490 elements
    # differed by <= 1.1e-8 on an AVX-512 EPYC). Crop values are probabilities and 0/1 maps, so
    # 1e-6 is far below any difference a far agent could make (a whole cell's mass).
    np.testing.assert_allclose(ctx.x[0], full.x[i0], rtol=0, atol=1e-6)


@pytest.mark.parametrize("n", [1, 2, 7, 16, 33, 131, 250])
def test_frozen_convolutions_equal_the_eager_pass(n):
    """The mirror's GRU step and CloudNet run their convolutions frozen for inference
    (``local_net.frozen_convs``): every output equals the eager pass. Bit for bit on the machine
    it was written on; compared within 1e-5 because another CPU's oneDNN may pick another kernel
    for the frozen graph (a different summation order, differences of a few ulps)."""
    from cloud_server.hybrid import WEIGHTS_DIR as CLOUD_WEIGHTS
    from services.learn import cloud_net

    torch.set_num_threads(1)
    rng = np.random.default_rng(n)
    m = Mirror(WEIGHTS_DIR / "local-gru.npz")
    fov = (rng.random((n, 3, 7, 7)) < 0.3).astype(np.float32)
    gv, co = (rng.normal(size=(n, 2)).astype(np.float32) for _ in range(2))
    h = rng.normal(size=(n, m.d_h)).astype(np.float32)
    net = cloud_net.load_npz(str(CLOUD_WEIGHTS / "hybrid.npz")).eval()
    x = torch.from_numpy(rng.random((n, net.cfg.in_channels, 7, 7)).astype(np.float32))
    lg = torch.from_numpy(rng.normal(size=(n, 5)).astype(np.float32))
    with torch.inference_mode():
        eager = m.net.step(*(torch.from_numpy(a) for a in (fov, gv, co, h)))
        for a, b in zip(eager, m.step(fov, gv, co, h)):
            assert tuple(a.shape) == b.shape
            np.testing.assert_allclose(b, a.numpy(), rtol=0, atol=1e-5)
        plain, frozen = net(x, lg), net(x, lg, convs=net.frozen_convs())
        for f in ("delta", "value", "relief", "risk"):
            np.testing.assert_allclose(getattr(frozen, f).numpy(), getattr(plain, f).numpy(), rtol=0, atol=1e-5,
                                       err_msg=f)
