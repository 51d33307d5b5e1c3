"""``local-follow``: a learned follower on top of the on-board congestion-aware planner.

Each step every hosted robot first re-plans with ``astar-follow`` (its static centrality cost and
the dynamic cost of the agents it has seen since its goal was assigned), then the CNN-GRU of
``local-gru`` reads its FOV with one more channel, the plan: 1 on the cells the plan enters
(:func:`~edge_agent.astar_follow.plan_path`). So the network sees where its own planner would
go and learns when to follow it and when to yield, as Follower does (Skrynnik et al., AAAI-24;
../shared/notes/learned_mapf.md). The hidden state (d_h) and its int8 UL copy are the CNN-GRU's,
unchanged.

:class:`FollowInput` is the one rule that builds the network's input from an observation: the
controller, the behaviour-cloning and the actor-critic stages all call it, so what is trained is
what runs on board. ``CDC_LOCAL_FOLLOW_WEIGHTS`` (a path) overrides the shipped weights.
"""
from __future__ import annotations

import numpy as np

from services.mapf.controller import Observation
from services.mapf.fields import FieldCache
from services.mapf.grid import Grid

from .astar_follow import AStarFollow, plan_path
from .local_gru import LocalGru


class FollowInput:
    """The plan channel for a fixed set of robots: ``reset`` once per episode (the planner's
    per-robot sighting counts live here), then one call per step with that step's observation."""

    def reset(self, grid: Grid, agent_ids: np.ndarray, cache: FieldCache | None, seed: int) -> None:
        self.planner = AStarFollow()
        self.planner.reset(grid, agent_ids, cache, seed)
        self._last: tuple[int, np.ndarray] | None = None

    def __call__(self, obs: Observation) -> np.ndarray:
        """-> the network's FOV (n, 4, F, F): the observation's three channels and the plan. A
        second call at the same step returns the first's (the sightings are counted once a step)."""
        if self._last is not None and self._last[0] == obs.t:
            return self._last[1]
        self.logits, through = self.planner.plan(obs)  # the planner's own move logits, kept for tests
        f = obs.fov.shape[-1]
        out = np.empty((obs.n, obs.fov.shape[1] + 1, f, f), np.float32)
        out[:, :-1] = obs.fov
        out[:, -1] = plan_path(through, f)
        self._last = (obs.t, out)
        return out


class LocalFollow(LocalGru):
    name = "local-follow"
    weights = "local-follow.npz"
    env_override = "CDC_LOCAL_FOLLOW_WEIGHTS"

    def reset(self, grid: Grid, agent_ids: np.ndarray, cache: FieldCache, seed: int) -> None:
        if self.net.in_ch != 4:
            raise ValueError(f"{self.net.path}: field '__info__.config.in_ch' must be 4 for local-follow, "
                             f"got {self.net.in_ch}")
        super().reset(grid, agent_ids, cache, seed)
        self.follow = FollowInput()
        self.follow.reset(grid, agent_ids, cache, seed)

    def act(self, obs: Observation) -> np.ndarray:
        if obs.n != len(self.agent_ids) or not np.array_equal(obs.agent_ids, self.agent_ids):
            raise ValueError("agent_ids: local-follow plans for the robots it was reset with, in that order")
        return self._step(self.follow(obs), obs)
