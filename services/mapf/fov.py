"""FOV peer lists from positions alone (what the radio side needs: who is near whom).

Same scan order as the observation kernel (window rows, then columns), so the lists equal the
``peer_ptr`` / ``peers`` of an :class:`~services.mapf.controller.Observation`.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from .grid import Grid


@nb.njit(cache=True, nogil=True)
def _fov_peers(pos, h, w, obstacles, fov_size, occ, counts, buf):
    r = fov_size // 2
    n = pos.shape[0]
    for i in range(n):
        occ[pos[i]] = i
    for i in range(n):
        pr = pos[i] // w
        pc = pos[i] % w
        k = 0
        for dy in range(fov_size):
            rr = pr + dy - r
            if rr < 0 or rr >= h:
                continue
            for dx in range(fov_size):
                cc = pc + dx - r
                if cc < 0 or cc >= w or obstacles[rr, cc]:
                    continue
                o = occ[rr * w + cc]
                if o >= 0 and o != i:
                    buf[i, k] = o
                    k += 1
        counts[i] = k
    for i in range(n):
        occ[pos[i]] = -1


def fov_peers(grid: Grid, positions: np.ndarray, fov: int) -> tuple[np.ndarray, np.ndarray]:
    pos = np.asarray(positions, np.int64)
    n = len(pos)
    occ = np.full(grid.size, -1, np.int64)
    counts = np.zeros(n, np.int64)
    buf = np.empty((n, fov * fov), np.int64)
    _fov_peers(pos, grid.height, grid.width, grid.obstacles, fov, occ, counts, buf)
    ptr = np.zeros(n + 1, np.int64)
    np.cumsum(counts, out=ptr[1:])
    peers = buf[np.arange(fov * fov)[None, :] < counts[:, None]]
    return ptr, peers
