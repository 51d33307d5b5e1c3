"""A PettingZoo ``ParallelEnv``: one agent per robot, the channel inside (services/envs/core.py).

    env = CdcParallelEnv(RunConfig(map="random-32-32-20", agents=32, controller="pibt"))
    obs, infos = env.reset(seed=0)
    while env.agents:
        actions = {a: policy(obs[a]["observation"], obs[a]["action_mask"]) for a in env.agents}
        obs, rewards, terminations, truncations, infos = env.step(actions)

Each agent's observation is ``{"observation": float32 vector (core.obs_layout), "action_mask": int8
(5,)}`` (PettingZoo's convention for masks); its action one of the 5 moves (stay, up, down, left,
right); its reward the paper's local reward. A lifelong episode never terminates: every robot is
truncated together at the horizon, and ``agents`` is then empty. ``infos[agent]`` is empty.
The per-agent dicts are only packing: the step itself runs on arrays of all robots at once.
"""
from __future__ import annotations

import functools
from operator import itemgetter

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from services.envs.core import N_ACTIONS, EpisodeCore, obs_bounds, obs_size
from services.runner.config import RunConfig
from services.train.rewards import RewardConfig


class CdcParallelEnv(ParallelEnv):
    metadata = {"name": "cdc_mapf_v0", "render_modes": []}

    def __init__(self, config: RunConfig | None = None, rewards: RewardConfig | None = None):
        self.core = EpisodeCore(config or RunConfig(controller="pibt"), rewards)
        n = self.core.n
        self.possible_agents = [f"robot_{i}" for i in range(n)]
        self.agents: list[str] = []
        self._take = itemgetter(*self.possible_agents) if n > 1 else (lambda d: (d[self.possible_agents[0]],))
        self.render_mode = None
        low, high = obs_bounds(self.core.fov, self.core.cells)
        self._obs_space = spaces.Dict({"observation": spaces.Box(low, high, (obs_size(self.core.fov),), np.float32),
                                       "action_mask": spaces.Box(0, 1, (N_ACTIONS,), np.int8)})
        self._act_space = spaces.Discrete(N_ACTIONS)

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent):
        return self._obs_space

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent):
        return self._act_space

    def reset(self, seed: int | None = None, options: dict | None = None):
        self.core.reset(seed)
        self.agents = list(self.possible_agents)
        return self._observations(), {a: {} for a in self.agents}

    def step(self, actions: dict):
        if not self.agents:
            raise RuntimeError("step after the episode ended: reset first")
        moves = np.asarray(self._take(actions), np.int64)  # in agent order, without a Python loop
        r = self.core.step(moves)
        agents = self.agents
        obs = self._observations()
        rewards = dict(zip(agents, r.tolist()))
        done = self.core.done
        terminations = dict.fromkeys(agents, False)
        truncations = dict.fromkeys(agents, done)
        infos = {a: {} for a in agents}
        if done:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def _observations(self) -> dict:
        core = self.core
        return {a: {"observation": o, "action_mask": m}
                for a, o, m in zip(self.possible_agents, core.obs.copy(), core.mask.copy())}

    def state(self) -> np.ndarray:
        """Every robot's observation, stacked (N, D)."""
        return self.core.obs.copy()

    def close(self) -> None:
        pass
