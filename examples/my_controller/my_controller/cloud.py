"""The cloud side: reroute only the robots whose greedy moves conflict.

From the :class:`~services.mapf.controller.CloudView` (the positions the UL last reported, the
goals, who may get a DL this step) the cloud predicts every known robot's greedy move, finds
the conflicts (two robots heading for one cell, a robot heading into one that stays, two
robots swapping cells) and, for each conflict, lets the robot with the lower id go and
penalises the others' conflicting move and, less, their waiting: they step aside (a waiting
loser would stay in the winner's way in a corridor). It answers in ``residual`` mode: rows of
zeros for robots not in conflict (their local choice stands), ``-PENALTY`` on the conflicting
move and ``-PENALTY / 2`` on stay for the rerouted ones (their edge then takes its best other
move). The DL is 5 quantized logits per
agent; the cloud keeps no hidden state of its own beyond the distance fields.
"""
from __future__ import annotations

import numpy as np

from services.mapf.controller import CloudView
from services.mapf.fields import FieldCache
from services.mapf.grid import Grid

from .edge import greedy_logits

PENALTY = 10.0  # far more than the one step that separates a robot's best move from its next best


class RerouteCloud:
    name = "reroute-cloud"
    mode = "residual"

    def __init__(self, tau_ms: float = 20.0, **_):
        self.tau_ms = tau_ms

    def reset(self, grid: Grid, num_agents: int, cache: FieldCache, seed: int) -> None:
        self.grid, self.cache, self.n = grid, cache, int(num_agents)
        self.rerouted = 0

    def plan(self, view: CloudView) -> np.ndarray:
        out = np.zeros((self.n, 5), np.float32)
        known = np.flatnonzero(view.positions >= 0)
        if len(known) == 0:
            return out
        pos = view.positions[known]
        lg = greedy_logits(self.grid.neighbors, self.cache.stack(view.goals[known]), pos)
        act = np.argmax(lg, axis=1)
        nxt = self.grid.neighbors[pos, act]
        losers: dict[int, int] = {}  # row in ``known`` -> the action it must not take
        claimed: dict[int, int] = {}  # cell -> row of the robot that keeps it
        order = np.argsort(act != 0, kind="stable")  # robots staying claim their cell first
        for k in order.tolist():
            c = int(nxt[k])
            if c in claimed:
                losers[k] = int(act[k])
            else:
                claimed[c] = k
        at = {int(c): k for k, c in enumerate(pos.tolist())}
        for k in range(len(known)):  # swaps: each heads for the other's cell
            j = at.get(int(nxt[k]))
            if j is not None and j != k and int(nxt[j]) == int(pos[k]) and act[k] != 0 and k > j:
                losers[k] = int(act[k])
        for k, a in losers.items():
            agent = int(known[k])
            if view.answer[agent]:
                out[agent, a] = -PENALTY
                out[agent, 0] = -PENALTY / 2  # and not wait in the way: step aside
                self.rerouted += 1
        return out

    def summary(self) -> dict:
        return {"rerouted": self.rerouted}
