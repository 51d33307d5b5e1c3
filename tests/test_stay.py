"""``stay``: the no-work controller that measures the emulator's floor."""
from __future__ import annotations

import numpy as np
import pytest

from edge_agent.stay import Stay
from services.mapf.controller import select_actions
from services.mapf.env import EnvConfig, LifelongEnv
from services.mapf.maps import random_map
from services.runner.batch import BatchRun
from services.runner.config import RunConfig


def test_every_robot_stays_and_nothing_moves_without_slips():
    grid = random_map(16, 16, 0.2, 4)
    env = LifelongEnv(grid, EnvConfig(agents=20, seed=1, eps=(0.0, 0.0, 0.0)))
    ctl = Stay()
    ctl.reset(grid, np.arange(20), env.cache, 0)
    start = env.pos.copy()
    for _ in range(15):
        obs = env.observe()
        logits = ctl.act(obs)
        assert (select_actions(logits, obs.mask) == 0).all()
        env.step(select_actions(logits, obs.mask))
    assert np.array_equal(env.pos, start)
    assert env.episode.completed == 0


def test_logits_are_shared_read_only_and_follow_the_row_count():
    grid = random_map(8, 8, 0.0, 1)
    env = LifelongEnv(grid, EnvConfig(agents=6, seed=0))
    ctl = Stay()
    ctl.reset(grid, np.arange(6), env.cache, 0)
    logits = ctl.act(env.observe())
    with pytest.raises(ValueError):
        logits[0, 1] = 5.0  # a caller writing into them would change every later step
    assert ctl.act(env.observe().subset(np.array([1, 4]))).shape == (2, 5)


def test_batch_run_with_stay_completes_nothing():
    s = BatchRun(RunConfig(controller="stay", agents=12, steps=10, seed=3,
                           map="gen:random:16x16:0.2:seed=2", eps_stay=0.0, eps_side=0.0, eps_back=0.0)).run()
    assert s["tnct"] == 0 and s["controller"] == "stay"
    assert s["events"]["waits"]["intent"] == 12 * 10  # every robot chose to wait, every step
