"""``reserve-astar``: the simple centralized controller, shortest paths with a one-step reservation table.

The agents the cloud can answer are taken in priority order (steps since their goal was
assigned, ties by a fixed per-agent offset, as in PIBT). Each takes the unreserved neighbouring
cell closest to its goal (waiting ranks between progress and retreat; a cell where an agent not
yet decided stands costs a little more), never a cell whose agent already moves into its own
cell (a swap), and reserves it. Agents the cloud cannot answer run local A*: their predicted next
cell is reserved first. Unlike PIBT, nobody is pushed out of the way; a move into a cell whose
occupant ends up staying is left to the arbitration.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from services.mapf.controller import CloudView, one_hot_logits
from services.mapf.grid import Grid
from services.mapf.heuristics import DistanceCache
from services.mapf.pibt import Pibt, close_tables, open_tables


@nb.njit(cache=True, nogil=True)
def reserve_step(nbr, dist, pos, order, fixed_next, occ_now, reserved, q_to):
    open_tables(pos, fixed_next, occ_now, reserved, q_to)
    for k in range(order.shape[0]):
        i = order[k]
        p = pos[i]
        best = p
        bd = np.float64(dist[i, p]) + 0.5
        for a in range(1, 5):
            c = nbr[p, a]
            if c < 0 or reserved[c] != -1:
                continue
            j = occ_now[c]
            if j != -1 and q_to[j] == p:
                continue  # swap
            dv = np.float64(dist[i, c])
            if j != -1 and q_to[j] == -1:
                dv += 0.25
            if dv < bd:
                bd = dv
                best = c
        q_to[i] = best
        reserved[best] = i
    close_tables(pos, q_to, occ_now, reserved)


class ReservationPlanner:
    name = "reserve-astar"
    mode = "override"

    def __init__(self, tau_ms: float = 20.0, **_):
        pass

    def reset(self, grid: Grid, num_agents: int, cache: DistanceCache, seed: int) -> None:
        self.grid = grid
        self.n = int(num_agents)
        self.core = Pibt(grid, self.n, cache, seed)  # distance rows and priorities
        self._occ = np.full(grid.size, -1, np.int64)
        self._res = np.full(grid.size, -1, np.int64)
        self._q = np.full(self.n, -1, np.int64)

    def plan(self, view: CloudView) -> np.ndarray:
        core = self.core
        pos, _, planned, fixed = core.view_inputs(view)
        pl = np.flatnonzero(planned)
        order = core.order(pl, int(view.t), pos)
        reserve_step(core.nbr, core.dist, pos, order, fixed, self._occ, self._res, self._q)
        actions = np.zeros(self.n, np.int64)
        if len(pl):
            actions[pl] = core.actions(pos, self._q, pl)
        return one_hot_logits(actions)
