"""``reserve-astar``: the simple centralized controller (shortest paths + a one-step reservation table).

For the agents the cloud may answer this step, in priority order (the agent farthest from its
goal first; ties by id), each takes the best move along its distance field whose target cell is
neither reserved by a higher-priority agent nor a swap with one; cells of agents the cloud
believes are standing there (reported this step but not answered) are reserved as obstacles.
Everything comes from the cloud's belief, never ground truth. Deterministic.
"""
from __future__ import annotations

import numpy as np

from services.mapf.controller import CloudView, one_hot_logits
from services.mapf.grid import Grid
from services.mapf.heuristics import UNREACHABLE, DistanceCache


class ReservationPlanner:
    name = "reserve-astar"
    mode = "override"

    def __init__(self, tau_ms: float = 20.0, **_):
        self.tau_ms = tau_ms

    def reset(self, grid: Grid, num_agents: int, cache: DistanceCache, seed: int) -> None:
        self.grid = grid
        self.cache = cache
        self.n = num_agents

    def plan(self, view: CloudView) -> np.ndarray:
        out = np.zeros((self.n, 5), np.float32)
        answer = np.flatnonzero(view.answer & (view.positions >= 0))
        if len(answer) == 0:
            return out
        nbr = self.grid.neighbors
        pos = view.positions
        dist = np.array([self.cache.field(view.goals[i])[pos[i]] for i in answer], np.int64)
        order = answer[np.lexsort((answer, -dist))]
        reserved: dict[int, int] = {}  # cell -> agent that will be there next step
        fresh = np.flatnonzero(view.reported & ~view.answer & (view.positions >= 0))
        for j in fresh:
            reserved[int(pos[j])] = int(j)
        leaving: dict[int, int] = {}  # cell -> agent moving out of it (for swap checks)
        actions = np.zeros(self.n, np.int64)
        planned = set()
        for i in order:
            f = self.cache.field(view.goals[i])
            here = int(pos[i])
            cand = []
            for a in range(5):
                c = nbr[here, a]
                if c < 0:
                    continue
                d = f[c] if f[c] < UNREACHABLE else 2**30
                cand.append((d + (0.5 if a == 0 else 0.0), a, int(c)))
            cand.sort()
            choice = 0
            for _, a, c in cand:
                if c in reserved and reserved[c] != i:
                    continue
                if a != 0 and leaving.get(c) is not None and int(pos[leaving[c]]) == c and \
                        actions[leaving[c]] != 0 and int(nbr[c, actions[leaving[c]]]) == here:
                    continue  # swap with a higher-priority agent
                occupant = next((j for j in planned if int(pos[j]) == c), None)
                if a != 0 and occupant is not None and actions[occupant] == 0:
                    continue  # its occupant stays
                choice = a
                break
            actions[i] = choice
            target = int(nbr[here, choice]) if choice else here
            reserved[target] = int(i)
            leaving[here] = int(i)
            planned.add(int(i))
        out[answer] = one_hot_logits(actions[answer])
        return out
