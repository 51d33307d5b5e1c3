"""The edge side: every robot takes a next step on a shortest path to its goal.

Receives the :class:`~services.mapf.controller.Observation` of the robots one edge hosts and
returns ``(n, 5)`` logits: minus the shortest-path distance to the goal after each move (stay
costs half a step more than standing still would, so a robot never waits when a move makes
progress). No recurrent state, so the UL carries positions only.
"""
from __future__ import annotations

import numpy as np

from services.mapf.controller import Observation
from services.mapf.fields import UNREACHABLE, FieldCache
from services.mapf.grid import Grid

STAY_COST = 0.5  # waiting ranks between progress (d - 1) and retreat (d + 1)


def greedy_logits(neighbors: np.ndarray, fields: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """``(n, 5)`` logits ``-distance`` after each move; ``fields`` ``(n, H*W)`` the goal distance
    fields of the ``n`` agents at ``positions``. A move off the map or into an obstacle gets a
    large finite penalty (the selection masks it anyway)."""
    nbr = neighbors[positions]  # (n, 5): the cell each action reaches, -1 if none
    d = np.take_along_axis(fields, np.maximum(nbr, 0), axis=1).astype(np.float32)
    d[(nbr < 0) | (d >= UNREACHABLE)] = 1e6
    d[:, 0] += STAY_COST
    return -d


class GreedyEdge:
    """Greedy shortest-path edge controller (the ``greedy`` and ``greedy-reroute`` plugins)."""

    name = "greedy-edge"
    sample = False  # argmax: deterministic

    def reset(self, grid: Grid, agent_ids: np.ndarray, cache: FieldCache, seed: int) -> None:
        self.grid, self.cache = grid, cache

    def act(self, obs: Observation) -> np.ndarray:
        return greedy_logits(self.grid.neighbors, self.cache.stack(obs.goals), np.asarray(obs.positions, np.int64))
