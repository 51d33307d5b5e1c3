"""The paper's per-step local reward table (Table "reward-return"), one rule for every consumer.

    +r_goal on a goal, -c_step, -c_fail per wall/vertex/edge failure, -c_wait for a wait away from
    the goal, +alpha_d * (d_t - d_t+1), -c_comm * (1 - c~)

Used by the local actor-critic stage (``ac_local``), the cloud stage (``cloud``) and the learning
environments (``services.envs``). It needs NumPy only (no torch), so an environment can import it
without the training stack. The choices the paper leaves open are in :class:`RewardConfig`'s doc.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.mapf.kernel import EV_EDGE, EV_VERTEX, EV_WALL, WAIT_GOAL


@dataclass
class RewardConfig:
    """The paper's reward table (module doc), the first fields of the local and the cloud stage's configs.

    Choices the paper leaves open: ``alpha_d = 1`` with the distance measured along the grid (the
    BFS distance, read from the guide channel: Manhattan distance rewards walking into a dead end of
    a maze that points at the goal); ``c_comm = 0``, since a local policy never communicates and a
    constant penalty changes no gradient. Rewards are scaled by ``reward_scale`` for the value
    regression."""

    r_goal: float = 100.0
    c_step: float = 0.1
    c_fail: float = 10.0
    c_wait: float = 1.0
    alpha_d: float = 1.0
    c_comm: float = 0.0
    reward_scale: float = 0.01


def displacement(pos0: np.ndarray, pos1: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    return pos1 // width - pos0 // width, pos1 % width - pos0 % width


def step_rewards(cfg: RewardConfig, obs, info, pos0: np.ndarray, pos1: np.ndarray, width: int,
                 connected: np.ndarray | None = None) -> np.ndarray:
    """Per-agent rewards of one step (unscaled). ``connected``: c~ per agent (UL and DL delivered this
    step); None for a controller that never communicates (c~ = 0 every step)."""
    r = np.full(len(pos0), -cfg.c_step, np.float32)
    r += cfg.r_goal * info.completed
    r -= cfg.c_fail * ((info.events & (EV_WALL | EV_VERTEX | EV_EDGE)) != 0)
    r -= cfg.c_wait * (~info.moved & (info.wait != WAIT_GOAL))
    dr, dc = displacement(pos0, pos1, width)
    c = obs.fov.shape[-1] // 2
    r += cfg.alpha_d * obs.fov[np.arange(len(r)), 2, c + dr, c + dc] * (obs.fov.shape[-1] - 1)
    if connected is None:
        r -= cfg.c_comm  # a local policy has no exchange: c~ = 0 every step
    else:
        r -= cfg.c_comm * (1.0 - np.asarray(connected, np.float32))
    return r
