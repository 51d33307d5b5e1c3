"""``local-follow``: the on-board plan as the network's fourth FOV channel, its NumPy runtime,
its training stages, and service ≡ batch."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from edge_agent.astar_follow import AStarFollow, plan_path
from edge_agent.gru_net import GruNet
from edge_agent.local_follow import FollowInput, LocalFollow
from services.learn.local_net import LocalNet, NetConfig, export_npz
from services.mapf.controller import select_actions
from services.mapf.env import EnvConfig, LifelongEnv
from services.mapf.grid import Grid
from services.mapf.heuristics import DistanceCache
from services.mapf.maps import resolve_map

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def follow_weights(tmp_path_factory):
    torch.manual_seed(5)
    net = LocalNet(NetConfig(in_ch=4))
    path = tmp_path_factory.mktemp("w") / "follow.npz"
    export_npz(net, str(path))
    return net, path


def _env(grid, n, seed=0, steps=64):
    return LifelongEnv(grid, EnvConfig(agents=n, steps=steps, seed=seed), None, DistanceCache(grid))


def test_plan_on_an_empty_corridor_is_the_straight_line_to_the_goal():
    grid = Grid(np.zeros((1, 15), bool), name="corridor")
    env = _env(grid, 1)
    env.pos[:] = 2
    env.goals[:] = 5  # three cells to the right
    obs = env.observe()
    planner = AStarFollow()
    planner.reset(grid, obs.agent_ids, None, 0)
    logits, through = planner.plan(obs)
    assert int(np.argmax(logits[0])) == 4  # right
    path = plan_path(through, 7)
    want = np.zeros((7, 7), np.float32)
    want[3, 4:7] = 1.0  # the cells entered: +1, +2, +3 (the goal), nothing past it
    np.testing.assert_array_equal(path[0], want)


def test_plan_path_follows_the_planners_first_move_and_stays_in_the_fov():
    grid = resolve_map("gen:maze:24x24:2:seed=3")
    env = _env(grid, 40, seed=1)
    rule = FollowInput()
    rule.reset(grid, np.arange(40), None, 0)
    rng = np.random.default_rng(0)
    for _ in range(12):
        obs = env.observe()
        fov = rule(obs)
        assert fov.shape == (40, 4, 7, 7)
        np.testing.assert_array_equal(fov[:, :3], obs.fov)
        path = fov[:, 3]
        assert set(np.unique(path)) <= {0.0, 1.0}
        assert (path[:, 3, 3] == 0).all()  # the robot's own cell is not part of the plan
        assert (path * obs.fov[:, 0] == 0).all()  # never through an obstacle
        # the plan's first cell is the neighbour the planner's best move enters
        moves = [(2, 3), (4, 3), (3, 2), (3, 4)]  # up, down, left, right
        first = np.stack([path[:, r, c] for (r, c) in moves], 1)
        assert (first.sum(1) <= 1).all()
        drawn = first.sum(1) == 1
        assert drawn.mean() > 0.5
        np.testing.assert_array_equal(first[drawn].argmax(1), rule.logits[drawn, 1:].argmax(1))
        assert rule(obs) is fov  # a second call at the same step: the same input, counted once
        env.step(select_actions(np.zeros((40, 5), np.float32), obs.mask, True, rng.random(40)))


def test_a_four_channel_checkpoint_refuses_a_three_channel_fov(follow_weights):
    """NumPy ≡ torch with four channels is tests/test_local_gru.py's (parametrized by in_ch)."""
    _, path = follow_weights
    g = GruNet(path)
    assert g.in_ch == 4
    rng = np.random.default_rng(0)
    fov = (rng.random((5, 3, 7, 7)) < 0.3).astype(np.float32)
    with pytest.raises(ValueError, match=r"expects \(n, 4, 7, 7\)"):
        g.step(fov, np.zeros((5, 2), np.float32), np.zeros((5, 2), np.float32), g.zero_state(5))


def test_a_three_channel_checkpoint_is_refused_by_local_follow(tmp_path):
    export_npz(LocalNet(), str(tmp_path / "gru.npz"))
    ctl = LocalFollow(tmp_path / "gru.npz")
    grid = resolve_map("gen:random:16x16:0.1:seed=1")
    with pytest.raises(ValueError, match=r"gru\.npz: field '__info__\.config\.in_ch' must be 4"):
        ctl.reset(grid, np.arange(4), None, 0)


def test_controller_runs_an_episode_and_its_hidden_state_moves(follow_weights):
    _, path = follow_weights
    grid = resolve_map("gen:random:24x24:0.15:seed=2")
    env = _env(grid, 16, seed=2, steps=20)
    ctl = LocalFollow(path)
    ctl.reset(grid, np.arange(16), None, 0)
    rng = np.random.default_rng(1)
    while not env.done:
        obs = env.observe()
        logits = ctl.act(obs)
        assert logits.shape == (16, 5) and np.isfinite(logits).all()
        env.step(select_actions(logits, obs.mask, True, rng.random(16)))
    assert np.abs(ctl.hidden).sum() > 0
    with pytest.raises(ValueError, match="agent_ids"):
        ctl.act(obs.subset(np.arange(8)))


def _tiny_bc(out, **kw):
    from services.train.bc_local import BCConfig, train

    return train(BCConfig(policy="local-follow", maps=("gen:maze:16x16:2:seed=1",), agents=(8,),
                          cells=("gen:random:16x16:0.1:seed=2/6",), steps=12, episodes=1, epochs=2,
                          dagger_rounds=1, eval_cells=("gen:maze:16x16:2:seed=1/8",), eval_seeds=(100,),
                          out=str(out), **kw), progress=False)


def test_bc_and_ac_train_local_follow_on_its_own_input(tmp_path):
    from services.train.ac_local import ACConfig, train

    row = _tiny_bc(tmp_path / "bc")
    assert row["samples"] == 12 * (8 + 6) * 2  # maps x agents plus the extra cell, 1 expert + 1 DAgger episode
    pool = np.load(tmp_path / "bc" / "pool_fov.npy")
    assert pool.shape[2:] == (4, 7, 7) and set(np.unique(pool[:, :, 3])) == {0.0, 1.0}
    g = GruNet(tmp_path / "bc" / "local-follow.npz")
    assert g.in_ch == 4 and g.meta["policy"] == "local-follow"
    cfg = dict(policy="local-follow", init=str(tmp_path / "bc" / "local-follow.npz"), maps=("gen:maze:16x16:2:seed=1",),
               agents=(8,), steps=16, envs=2, rollout=8, iterations=2, epochs=1, eval_every=2, r_follow=0.5,
               eval_cells=("gen:maze:16x16:2:seed=1/8",), eval_seeds=(100,))
    train(ACConfig(out=str(tmp_path / "ac"), **cfg), progress=False)
    a = np.load(tmp_path / "ac" / "local-follow.npz")
    assert not np.array_equal(a["pi.weight"], np.load(tmp_path / "bc" / "local-follow.npz")["pi.weight"])
    export_npz(LocalNet(), str(tmp_path / "gru.npz"))
    with pytest.raises(ValueError, match="has 3 FOV channels, --policy local-follow needs 4"):
        train(ACConfig(out=str(tmp_path / "ac2"), **{**cfg, "init": str(tmp_path / "gru.npz")}), progress=False)


def test_on_plan_rewards_entering_the_shown_plan_only():
    from services.train.ac_local import on_plan

    fov = np.zeros((3, 4, 7, 7), np.float32)
    fov[:, 3, 3, 4] = 1.0  # every plan goes right first
    pos0 = np.array([10, 10, 10])
    pos1 = np.array([11, 9, 10])  # right (on the plan), left (off it), stayed
    np.testing.assert_array_equal(on_plan(fov, pos0, pos1, 8), [1.0, 0.0, 0.0])


@pytest.mark.parametrize("flags, message", [
    (["--policy", "local-gpt"], "--policy: must be one of local-gru, local-follow, got 'local-gpt'"),
    (["--cells", "gen:maze:16x16:2:seed=1/x"], "cell 'gen:maze:16x16:2:seed=1/x': expected MAP/N"),
])
def test_bad_training_flags_are_one_line_errors(tmp_path, flags, message):
    from tests.conftest import run_cdc

    r = run_cdc("train", "local", "--stage", "bc", *flags, "--out", str(tmp_path / "o"), "--quiet")
    assert r.returncode != 0
    assert message in r.stderr and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_bench_local_pairs_follow_with_gru_and_times_the_whole_act(follow_weights, monkeypatch):
    from services.experiments import local_bench

    _, path = follow_weights
    monkeypatch.setenv("CDC_LOCAL_FOLLOW_WEIGHTS", str(path))
    rows = local_bench.tnct_table(("gen:random:16x16:0.1:seed=1",), (8,), range(2), ("local-follow", "local-gru"), {},
                                  None, 16)
    p = rows[0]["paired_follow_vs_gru"]
    t = rows[0]["tnct"]
    assert p["seeds"] == 2 and p["mean"] == pytest.approx(t["local-follow"]["mean"] - t["local-gru"]["mean"])
    act = local_bench.act_times("local-follow", "gen:random:16x16:0.1:seed=1", None, batches=(4, 16), steps=30, warmup=5)
    assert [r["agents_per_call"] for r in act] == [4, 16]
    assert all(0 < r["act_ms_per_agent_step"] <= r["act_ms_per_agent_step_p90"] < 50 for r in act)
    report = local_bench.format_report({"steps": 16, "seeds": 2, "tnct": rows, "act": act})
    assert "local-follow against local-gru" in report and "| local-follow | gen:random:16x16:0.1:seed=1 | 4 |" in report


def test_lockstep_service_reproduces_batch_with_shipped_local_follow(tmp_path, monkeypatch):
    from services.runner.batch import run_batch
    from services.runner.config import RunConfig
    from services.runner.service import run_service

    monkeypatch.delenv("CDC_LOCAL_FOLLOW_WEIGHTS", raising=False)
    cfg = dict(agents=12, steps=20, seed=3, edge_processes=3, controller="local-follow")
    b = run_batch(RunConfig(**cfg))
    s = run_service(RunConfig(mode="service", lockstep=True, **cfg), run_dir=tmp_path / "svc")
    assert s["tnct"] == b["tnct"] and s["events"] == b["events"] and s["steps"] == b["steps"] == 20
    assert b["tnct"] > 0
