"""Egocentric observations, compiled: FOV channels, legality mask and FOV peer lists.

FOV channels (``F x F``, agent at the centre):
0. obstacles: 1 for an obstacle or a cell outside the map;
1. other agents: 1 where another agent stands (the agent itself is not marked);
2. guide: ``(d(self) - d(cell)) / (F - 1)`` for free reachable cells, with ``d`` the
   shortest-path distance to the agent's goal, so +1 marks the best progress visible in the
   window and negative values lead away; 0 on obstacles and unreachable cells.
"""
from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def observe_kernel(pos, goals, goal_dist, obstacles, occ, fov_size, nbr, fov, mask, peer_count, peer_buf):
    """Fill fov (N,3,F,F) float32, mask (N,5) bool, peer_count (N,), peer_buf (N, F*F) int64."""
    n = pos.shape[0]
    h, w = obstacles.shape
    r = fov_size // 2
    scale = 1.0 / max(fov_size - 1, 1)
    for i in range(n):
        pr = pos[i] // w
        pc = pos[i] % w
        dself = goal_dist[i, pos[i]]
        k = 0
        for dy in range(fov_size):
            rr = pr + dy - r
            for dx in range(fov_size):
                cc = pc + dx - r
                if rr < 0 or rr >= h or cc < 0 or cc >= w:
                    fov[i, 0, dy, dx] = 1.0
                    fov[i, 1, dy, dx] = 0.0
                    fov[i, 2, dy, dx] = 0.0
                    continue
                cell = rr * w + cc
                if obstacles[rr, cc]:
                    fov[i, 0, dy, dx] = 1.0
                    fov[i, 1, dy, dx] = 0.0
                    fov[i, 2, dy, dx] = 0.0
                    continue
                fov[i, 0, dy, dx] = 0.0
                o = occ[cell]
                if o >= 0 and o != i:
                    fov[i, 1, dy, dx] = 1.0
                    peer_buf[i, k] = o
                    k += 1
                else:
                    fov[i, 1, dy, dx] = 0.0
                d = goal_dist[i, cell]
                if d >= 2**30 or dself >= 2**30:
                    fov[i, 2, dy, dx] = 0.0
                else:
                    fov[i, 2, dy, dx] = (dself - d) * scale
        peer_count[i] = k
        at_goal = pos[i] == goals[i]
        mask[i, 0] = True
        for a in range(1, 5):
            mask[i, a] = (nbr[pos[i], a] >= 0) and not at_goal
