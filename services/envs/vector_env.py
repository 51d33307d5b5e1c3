"""Gymnasium views of the same episode (services/envs/core.py), for single-policy training.

- :class:`RobotsVectorEnv`: a ``gymnasium.vector.VectorEnv`` whose sub-environments are the robots of
  one episode, so one policy acts for all of them in one batched call: observations (N, D) float32,
  actions (N,) in 0..4, rewards (N,) (the paper's local reward of each robot), and
  ``infos["action_mask"]`` (N, 5) int8. The robots share one world, so they end together: at the
  horizon every sub-environment is truncated and the vector env resets to the next episode (seed + 1)
  at once, as a vector env's autoreset does, leaving the last observation in
  ``infos["final_observation"]`` (and ``infos["final_info"]``, ``infos["tnct"]`` of the ended
  episode), Gymnasium 0.28's convention.
- :class:`TeamEnv`: a single ``gymnasium.Env`` over all robots (observation (N * D,) with the masks
  (N * 5,), both flat, row-major by robot,
  action MultiDiscrete([5] * N), reward the team's sum, the paper's r = sum_i r_i), the view
  Gymnasium's env checker and centralized learners take.
"""
from __future__ import annotations

import numpy as np
import gymnasium as gym
from gymnasium import spaces
from gymnasium.vector import VectorEnv

from services.envs.core import N_ACTIONS, EpisodeCore, obs_bounds, obs_size
from services.runner.config import RunConfig
from services.train.rewards import RewardConfig


class RobotsVectorEnv(VectorEnv):
    metadata = {"render_modes": [], "autoreset": True}

    def __init__(self, config: RunConfig | None = None, rewards: RewardConfig | None = None):
        self.core = EpisodeCore(config or RunConfig(controller="pibt"), rewards)
        low, high = obs_bounds(self.core.fov, self.core.cells)
        super().__init__(self.core.n, spaces.Box(low, high, (obs_size(self.core.fov),), np.float32),
                         spaces.Discrete(N_ACTIONS))
        self._started = False

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        if isinstance(seed, (list, tuple)):  # one world: every sub-environment shares the first seed
            seed = seed[0]
        if seed is not None:
            self._np_random, _ = gym.utils.seeding.np_random(int(seed))
        self.core.reset(seed)
        self._started = True
        return self.core.obs.copy(), {"action_mask": self.core.mask.copy()}

    def step(self, actions):
        if not self._started:
            raise RuntimeError("step before reset")
        core = self.core
        r = core.step(np.asarray(actions, np.int64).reshape(self.num_envs))
        n = self.num_envs
        terminated = np.zeros(n, bool)
        truncated = np.full(n, core.done)
        info = {"action_mask": core.mask.copy()}
        if core.done:
            final_obs, final_mask, tnct = core.obs.copy(), core.mask.copy(), core.tnct
            core.reset()  # autoreset: the next episode of the sequence
            info = {"action_mask": core.mask.copy(), "tnct": np.full(n, tnct),
                    "final_observation": np.array(list(final_obs), dtype=object),
                    "_final_observation": np.ones(n, bool),
                    "final_info": np.array([{"action_mask": m} for m in final_mask], dtype=object),
                    "_final_info": np.ones(n, bool)}
        return core.obs.copy(), r, terminated, truncated, info

    def close_extras(self, **kwargs) -> None:
        pass


class TeamEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, config: RunConfig | None = None, rewards: RewardConfig | None = None):
        self.core = EpisodeCore(config or RunConfig(controller="pibt"), rewards)
        n, d = self.core.n, obs_size(self.core.fov)
        low, high = obs_bounds(self.core.fov, self.core.cells)
        # Flat, as Gymnasium's checker wants a 1-D vector: reshape (N, D) and (N, 5) to read per robot.
        self.observation_space = spaces.Dict({
            "observation": spaces.Box(np.tile(low, n), np.tile(high, n), (n * d,), np.float32),
            "action_mask": spaces.MultiBinary(n * N_ACTIONS)})
        self.action_space = spaces.MultiDiscrete(np.full(n, N_ACTIONS))

    def _obs(self) -> dict:
        return {"observation": self.core.obs.ravel().copy(), "action_mask": self.core.mask.ravel().copy()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.core.reset(seed)
        return self._obs(), {}

    def step(self, action):
        r = self.core.step(np.asarray(action, np.int64))
        return self._obs(), float(r.sum()), False, bool(self.core.done), {"rewards": r, "tnct": self.core.tnct}
