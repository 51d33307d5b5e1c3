"""EEM training targets (cloud_server/events.py): Monte-Carlo rollouts of the real env, decay, balance."""
from __future__ import annotations

import numpy as np
import pytest

from cloud_server.events import (E_EDGE, E_VERTEX, E_WAIT, E_WALL, EVENTS, TargetConfig, balanced_bce,
                                 class_weights, counterfactual_targets, env_at, event_targets, legal_mask)
from services.mapf.grid import Grid
from services.mapf.maps import resolve_map


def _one_hot(actions, big=20.0):
    lg = np.full((len(actions), 5), -big, np.float32)
    lg[np.arange(len(actions)), actions] = big
    return lg


def _corridor(width=6):
    return Grid(np.zeros((1, width), bool), name=f"corridor-1x{width}")


def test_certain_swap_gives_edge_target_one_for_both():
    g = _corridor()
    pos = [g.cell(0, 2), g.cell(0, 3)]  # adjacent, facing each other
    goals = [g.cell(0, 5), g.cell(0, 0)]
    cfg = TargetConfig(horizon=4, xi=0.5, rollouts=8, eps=(0.0, 0.0, 0.0))
    t = event_targets(g, pos, goals, _one_hot([4, 3]), 0, cfg)
    assert t.y.shape == (2, len(EVENTS))
    np.testing.assert_array_equal(t.y[:, E_EDGE], [1.0, 1.0])
    np.testing.assert_array_equal(t.y[:, E_WAIT], [1.0, 1.0])  # a swap attempt leaves both standing
    np.testing.assert_array_equal(t.y[:, E_VERTEX], [0.0, 0.0])
    np.testing.assert_array_equal(t.y[:, E_WALL], [0.0, 0.0])
    assert (t.first[:, :, E_EDGE] == 1).all()


def test_decay_weights_a_later_first_occurrence():
    g = _corridor(8)
    pos = [g.cell(0, 1), g.cell(0, 4)]  # two free cells between: they meet, then try to swap at step 2
    goals = [g.cell(0, 7), g.cell(0, 0)]
    cfg = TargetConfig(horizon=4, xi=0.5, rollouts=4, eps=(0.0, 0.0, 0.0))
    t = event_targets(g, pos, goals, _one_hot([4, 3]), 1, cfg)
    np.testing.assert_allclose(t.y[:, E_EDGE], [0.5, 0.5])
    assert (t.first[:, :, E_EDGE] == 2).all()


def test_alone_in_open_space_has_no_vertex_or_edge_events():
    g = resolve_map("gen:empty:9x9")
    logits = np.array([[0.0, 0.5, 0.2, 0.1, 2.0]], np.float32)  # mostly right, some spread
    t = event_targets(g, [g.cell(4, 1)], [g.cell(4, 8)], logits, 3, TargetConfig(horizon=5, rollouts=16))
    assert t.y[0, E_VERTEX] == 0.0 and t.y[0, E_EDGE] == 0.0
    assert 0.0 <= t.y[0, E_WAIT] <= 1.0


def test_a_certain_wall_bounce_is_a_wall_event():
    g = _corridor(3)
    cfg = TargetConfig(horizon=2, rollouts=4, eps=(0.0, 1.0, 0.0))  # every move slips sideways: into the wall
    t = event_targets(g, [g.cell(0, 0)], [g.cell(0, 2)], _one_hot([4]), 0, cfg)
    assert t.y[0, E_WALL] == 1.0 and t.y[0, E_WAIT] == 1.0


def _busy_state(seed=0, n=40):
    g = resolve_map("gen:random:16x16:0.2:seed=1")
    env = env_at(g, *_random_state(g, n, seed))
    rng = np.random.default_rng(seed)
    return g, env, rng.normal(size=(n, 5)).astype(np.float32)


def _random_state(g, n, seed):
    rng = np.random.default_rng(seed)
    big = np.flatnonzero(g.component == np.argmax(g.component_size))
    pos = rng.choice(big, n, replace=False)
    goals = rng.choice(big, n)
    goals = np.where(goals == pos, np.roll(pos, 1), goals)
    return pos, goals


def test_targets_are_deterministic_for_a_seed():
    g, env, lg = _busy_state()
    cfg = TargetConfig(horizon=6, rollouts=12)
    a = event_targets(g, env.pos, env.goals, lg, np.random.default_rng(7), cfg)
    b = event_targets(g, env.pos, env.goals, lg, np.random.default_rng(7), cfg)
    c = event_targets(g, env.pos, env.goals, lg, np.random.default_rng(8), cfg)
    np.testing.assert_array_equal(a.y, b.y)
    np.testing.assert_array_equal(a.first, b.first)
    assert not np.array_equal(a.first, c.first)
    assert a.y[:, E_VERTEX].sum() > 0 and a.y[:, E_WAIT].sum() > 0  # a crowded map has conflicts
    assert ((a.y >= 0) & (a.y <= 1)).all()
    # The source env is untouched by its rollouts.
    np.testing.assert_array_equal(env.occ[env.pos], np.arange(env.n))


def test_a_batched_policy_callback_holding_the_logits_equals_the_default():
    g, env, lg = _busy_state(seed=2, n=24)
    cfg = TargetConfig(horizon=5, rollouts=6)
    calls = []

    def hold(k, obs):
        calls.append(k)
        for o in obs:  # the observation's mask is the module's legality mask
            np.testing.assert_array_equal(o.mask, legal_mask(g, o.positions, o.goals))
        return np.broadcast_to(lg, (len(obs),) + lg.shape)

    a = event_targets(g, env.pos, env.goals, lg, 5, cfg)
    b = event_targets(g, env.pos, env.goals, lg, 5, cfg, policy=hold)
    assert calls == [1, 2, 3, 4]
    np.testing.assert_array_equal(a.first, b.first)


def test_counterfactual_pair_shares_seeds_and_gives_relief():
    g = _corridor()
    pos, goals = [g.cell(0, 2), g.cell(0, 3)], [g.cell(0, 5), g.cell(0, 0)]
    cfg = TargetConfig(horizon=3, rollouts=4, eps=(0.0, 0.0, 0.0))
    local = _one_hot([4, 3])
    cloud = _one_hot([4, 0])  # the cloud tells agent 1 to wait

    def with_cloud(k, obs):
        return np.broadcast_to(cloud, (len(obs),) + cloud.shape)

    y0, y1, dy = counterfactual_targets(g, pos, goals, local, with_cloud, cloud, 0, cfg)
    np.testing.assert_array_equal(y0.y[:, E_EDGE], [1, 1])
    np.testing.assert_array_equal(y1.y[:, E_EDGE], [0, 0])
    np.testing.assert_array_equal(dy[:, E_EDGE], [1, 1])
    assert isinstance(dy, np.ndarray) and dy.dtype == np.float64  # NumPy only: no gradient path


def test_class_weights_balance_positives_and_event_types():
    y = np.zeros((10, 4))
    y[0, 0] = 1.0  # vertex rate 0.1
    y[:5, 3] = 1.0  # wait rate 0.5
    pw, alpha = class_weights(y)
    np.testing.assert_allclose(pw[[0, 3]], [9.0, 1.0])
    assert pw[1] == 1.0 and pw[2] == 1.0  # no positive mass: neutral
    np.testing.assert_allclose(alpha * (y.mean(0) * pw + 1 - y.mean(0)), 1.0)  # equal total weight per event
    with pytest.raises(ValueError):
        class_weights(np.full((2, 4), 1.5))


def test_balanced_bce_matches_torch_definition():
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    z, y = rng.normal(size=(32, 4)), rng.random((32, 4))
    pw, alpha = class_weights(y)
    ref = torch.nn.functional.binary_cross_entropy_with_logits(
        torch.tensor(z), torch.tensor(y), pos_weight=torch.tensor(pw), reduction="none")
    expect = float((ref.numpy() * alpha).sum(1).mean())
    assert balanced_bce(z, y, pw, alpha) == pytest.approx(expect, rel=1e-10)


def test_bad_states_are_refused():
    g = _corridor()
    with pytest.raises(ValueError, match="share"):
        env_at(g, [1, 1], [2, 3])
    with pytest.raises(ValueError, match="logits"):
        event_targets(g, [1, 2], [3, 4], np.zeros((3, 5)), 0, TargetConfig(rollouts=1))
    with pytest.raises(ValueError, match="xi"):
        TargetConfig(xi=0.0).validate()
