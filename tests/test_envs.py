"""The learning environments (services/envs): PettingZoo's and Gymnasium's own checkers, the
episode equal to the batch runner's for the same seed and actions, seeding, masks, rewards."""
from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

import pettingzoo  # noqa: E402,F401  (make setup installs it: a missing reference is an error, never a skip)

from services.envs.core import EpisodeCore, obs_layout
from services.envs.pettingzoo_env import CdcParallelEnv
from services.envs.vector_env import RobotsVectorEnv, TeamEnv
from services.mapf.grid import ConfigError
from services.runner.batch import BatchRun
from services.runner.config import RunConfig
from services.train.rewards import RewardConfig

SMALL = RunConfig(map="gen:random:16x16:0.2:seed=3", agents=8, steps=12, seed=5, controller="pibt", rch=0.5)


def test_pettingzoo_parallel_api_test():
    from pettingzoo.test import parallel_api_test

    parallel_api_test(CdcParallelEnv(SMALL), num_cycles=40)


def test_pettingzoo_seed_test():
    from pettingzoo.test import parallel_seed_test

    parallel_seed_test(lambda: CdcParallelEnv(SMALL))


def test_gymnasium_env_checker_passes_without_a_warning():
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(TeamEnv(SMALL), skip_render_check=True)


def test_vector_env_spaces_seeding_and_autoreset():
    env = RobotsVectorEnv(SMALL)
    obs, info = env.reset(seed=11)
    assert env.num_envs == 8 and obs.shape == (8, env.single_observation_space.shape[0])
    assert obs in env.observation_space and info["action_mask"].shape == (8, 5)
    again, _ = RobotsVectorEnv(SMALL).reset(seed=11)
    assert np.array_equal(obs, again)
    rng = np.random.default_rng(0)
    for t in range(SMALL.steps):
        obs, r, term, trunc, info = env.step(rng.integers(0, 5, 8))
        assert r.shape == (8,) and r.dtype == np.float32 and not term.any()
        assert trunc.all() == (t == SMALL.steps - 1)
    assert "final_observation" in info and info["final_observation"][0].shape == obs[0].shape
    assert env.core.seed == 12 and env.core.t == 0  # autoreset to the next episode of the sequence
    assert obs in env.observation_space


def _batch_actions(cfg):
    run = BatchRun(cfg)
    recs = []
    run.run(on_step=recs.append)
    return run, recs


@pytest.mark.parametrize("controller,rch", [("pibt", 0.5), ("odrm-astar", 0.25), ("local-astar", 1.0)])
def test_episode_equals_the_batch_runners_for_the_same_seed_and_actions(controller, rch):
    cfg = dataclasses.replace(SMALL, agents=12, steps=30, controller=controller, rch=rch, seed=7)
    run, recs = _batch_actions(cfg)
    summary = run.summary()
    env = CdcParallelEnv(cfg)
    env.reset(seed=cfg.seed)
    lay = obs_layout(cfg.fov)
    for rec in recs:
        got = np.array([env.core.obs[i, lay["dl"].start] for i in range(cfg.agents)]) > 0
        want = rec.link.connected if rec.link is not None else np.zeros(cfg.agents, bool)
        assert np.array_equal(got, want), rec.t  # the same DL reached the same robots
        env.step({a: int(rec.actions[i]) for i, a in enumerate(env.possible_agents)})
        assert np.array_equal(env.core.run.env.pos, rec.positions), rec.t
        assert np.array_equal(env.core.last.info.events, rec.info.events), rec.t
    assert not env.agents
    mine = env.core.summary()
    assert mine["tnct"] == summary["tnct"] > 0
    assert mine["events"] == summary["events"]
    assert mine["packets"] == summary["packets"]


def test_dl_in_the_observation_is_the_clouds_action_under_an_override_cloud():
    cfg = dataclasses.replace(SMALL, rch=1.0, channel="ideal")
    core = EpisodeCore(cfg)
    core.reset()
    dl = core.obs[:, obs_layout(cfg.fov)["dl"]]
    link = core._link
    assert dl[:, 0].sum() == link.connected.sum() > 0
    rows = np.flatnonzero(link.connected)
    cloud_moves = np.argmax(link.final_logits[rows], axis=1)
    legal = core.mask[rows, cloud_moves] == 1
    assert np.array_equal(np.argmax(dl[rows, 1:], axis=1)[legal], cloud_moves[legal])
    assert np.allclose(dl[rows, 1:].sum(axis=1), 1.0) and (dl[~link.connected] == 0).all()


def test_rewards_are_the_paper_table_and_the_comm_term_uses_the_exchange():
    cfg = dataclasses.replace(SMALL, rch=0.5)
    a = EpisodeCore(cfg)
    b = EpisodeCore(cfg, RewardConfig(c_comm=3.0))
    a.reset()
    b.reset()
    moves = np.zeros(cfg.agents, np.int64)
    connected = b._link.connected.copy()
    ra, rb = a.step(moves), b.step(moves)
    assert np.allclose(ra - rb, 3.0 * (1 - connected))
    # all stay away from the goal: -c_step - c_wait each (no goal, no failure, no distance change)
    assert np.allclose(ra, -0.1 - 1.0)


def test_bad_config_is_a_one_line_error():
    with pytest.raises(ConfigError, match="local"):
        EpisodeCore(dataclasses.replace(SMALL, local="local-astar"))
    with pytest.raises(ConfigError, match="^controller: hybrid's cloud reads the hidden states"):
        EpisodeCore(dataclasses.replace(SMALL, controller="hybrid"))
    core = EpisodeCore(SMALL)
    with pytest.raises(ConfigError, match="seed"):
        core.reset(seed=-1)


def test_env_bench_replays_the_batch_episode_and_reports_the_ratio():
    # The speed target itself (ratio >= 0.5 at N = 64) is checked by `cdc bench env`, not by a timed test.
    from services.envs.bench import TARGET_RATIO, bench_env, format_row

    row = bench_env("gen:random:32x32:0.2:seed=1", agents=64, steps=8, repeats=1)
    assert row["tnct"]["batch"] == row["tnct"]["pettingzoo"] == row["tnct"]["vector"]
    assert row["ratio_pettingzoo"] > 0 and row["ratio_vector"] > 0 and row["target_ratio"] == TARGET_RATIO
    assert row["holds"] == (min(row["ratio_pettingzoo"], row["ratio_vector"]) >= TARGET_RATIO)
    assert "agent-steps/s" in format_row(row)
