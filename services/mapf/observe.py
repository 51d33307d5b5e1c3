"""Egocentric observations, compiled: FOV channels, legality mask and FOV peer lists.

FOV channels (``F x F``, agent at the centre):
0. obstacles: 1 for an obstacle or a cell outside the map;
1. other agents: 1 where another agent stands (the agent itself is not marked);
2. guide: ``(d(self) - d(cell)) / (F - 1)`` for free reachable cells, with ``d`` the
   shortest-path distance to the agent's goal, so +1 marks the best progress visible in the
   window and negative values lead away; 0 on obstacles and unreachable cells.

:func:`observe_all` is the hot path (one call per step builds every array of an
:class:`~services.mapf.controller.Observation`). It reads padded tables (:class:`PaddedMaps`:
obstacles, occupancy and each agent's distance field with an ``F // 2`` border), so the window
needs no bounds checks, and it is specialised for the default 7x7 FOV (a compile-time window
size lets the compiler unroll the window loops).
:func:`observe_kernel` is the plain reference version with the same channels.
"""
from __future__ import annotations

import numba as nb
import numpy as np

DEFAULT_FOV = 7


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


class PaddedMaps:
    """The static padded tables :func:`observe_all` reads, for one grid and FOV radius ``r``.

    Padded coordinates add an ``r``-wide border around the map, so the window of the agent at
    (row, col) starts at padded position ``row * (W + 2r) + col`` and needs no bounds checks.
    ``obs`` is the obstacle channel (1.0 on obstacles and on the border); ``occ`` is int32
    scratch (-1) for the padded occupancy; :meth:`field` lays a distance field out padded
    (``UNREACHABLE`` on the border), which is what the guide channel reads.
    """

    def __init__(self, obstacles: np.ndarray, radius: int):
        h, w = obstacles.shape
        self.h, self.w, self.r = h, w, int(radius)
        self.hp, self.wp = h + 2 * self.r, w + 2 * self.r
        obs = np.ones((self.hp, self.wp), np.float32)
        obs[self.r:self.r + h, self.r:self.r + w] = obstacles
        self.obs = obs.ravel()
        self.occ = np.full(self.hp * self.wp, -1, np.int32)

    @property
    def size(self) -> int:
        return self.hp * self.wp

    def empty_fields(self, n: int) -> np.ndarray:
        return np.full((n, self.size), UNREACHABLE_I32, np.int32)

    def set_field(self, out_row: np.ndarray, field: np.ndarray) -> None:
        """Write the (H*W,) field into ``out_row`` (one padded row); the border stays unreachable."""
        _pad_field(field, out_row, self.h, self.w, self.r)


UNREACHABLE_I32 = np.int32(2**30)


@nb.njit(cache=True, nogil=True, boundscheck=False)
def _pad_field(field, out_row, h, w, r):
    wp = w + 2 * r
    for row in range(h):
        src = row * w
        dst = (row + r) * wp + r
        for c in range(w):
            out_row[dst + c] = field[src + c]


_U = np.uint64  # unsigned indices: no negative-index wraparound code in the hot loops


@nb.njit(inline="always", boundscheck=False)
def _observe_body(pos, goals, goal_pad, pad_obs, pad_occ, h, w, fsize, nbr, fov, mask, goal_vec, coords,
                  peer_ptr, peers, peer_pos):
    n = pos.shape[0]
    r = fsize // 2
    wp = w + 2 * r
    scale = 1.0 / max(fsize - 1, 1)
    hw = max(h, w)
    hm = max(h - 1, 1)
    wm = max(w - 1, 1)
    # Padded occupancy (agent id, -1 elsewhere), set here and cleared before returning.
    for i in range(n):
        p = pos[i]
        pr = p // w
        pad_occ[_U((pr + r) * wp + (p - pr * w) + r)] = i
    k = _U(0)
    peer_ptr[0] = 0
    for i in range(n):
        ui = _U(i)
        p = pos[ui]
        pr = p // w
        pc = p - pr * w
        q = goals[ui]
        gr = q // w
        gc = q - gr * w
        goal_vec[ui, _U(0)] = np.float32((gr - pr) / hw)
        goal_vec[ui, _U(1)] = np.float32((gc - pc) / hw)
        coords[ui, _U(0)] = np.float32(pr / hm)
        coords[ui, _U(1)] = np.float32(pc / wm)
        base = _U(pr * wp + pc)  # top-left of the window in padded coordinates
        gd = goal_pad[ui]
        dself = gd[base + _U(r * wp + r)]
        self_ok = np.int32(dself < 1073741824)
        fo = fov[ui]
        for dy in range(fsize):
            rowb = base + _U(dy * wp)
            for dx in range(fsize):
                fo[_U(0), _U(dy), _U(dx)] = pad_obs[rowb + _U(dx)]
            for dx in range(fsize):
                o = pad_occ[rowb + _U(dx)]
                v = (o >= 0) & (o != i)
                fo[_U(1), _U(dy), _U(dx)] = np.float32(v)
                peers[k] = o  # written always, kept only for another agent (branch-free append)
                k += _U(v)
            for dx in range(fsize):
                d = gd[rowb + _U(dx)]  # unreachable on obstacles, other components and the border
                valid = np.int32(d < 1073741824) & self_ok
                fo[_U(2), _U(dy), _U(dx)] = np.float32(np.float64(np.int32((dself - d) * valid)) * scale)
        peer_ptr[ui + _U(1)] = k
        at_goal = p == q
        mask[ui, _U(0)] = True
        for a in range(1, 5):
            mask[ui, _U(a)] = (nbr[_U(p), _U(a)] >= 0) and not at_goal
    for j in range(k):
        peer_pos[j] = pos[_U(peers[j])]
    for i in range(n):
        p = pos[i]
        pr = p // w
        pad_occ[_U((pr + r) * wp + (p - pr * w) + r)] = -1
    return k


@nb.njit(cache=True, nogil=True, boundscheck=False)
def observe_all(pos, goals, goal_pad, pad_obs, pad_occ, h, w, fov_size, nbr):
    """Every array of an Observation of all agents, freshly allocated:
    (fov, mask, goal_vec, coords, peer_ptr, peers, peer_pos, positions, goals).

    ``goal_pad`` (N, padded size) int32 holds each agent's distance field laid out by
    :meth:`PaddedMaps.set_field`; ``pad_obs`` and ``pad_occ`` are :class:`PaddedMaps` ``obs`` and
    ``occ`` for radius ``fov_size // 2`` (``pad_occ`` is scratch, restored before returning)."""
    n = pos.shape[0]
    fov = np.empty((n, 3, fov_size, fov_size), np.float32)
    mask = np.empty((n, 5), np.bool_)
    goal_vec = np.empty((n, 2), np.float32)
    coords = np.empty((n, 2), np.float32)
    ptr = np.empty(n + 1, np.int64)
    buf = np.empty(n * fov_size * fov_size + 1, np.int64)
    pbuf = np.empty(n * fov_size * fov_size + 1, np.int64)
    if fov_size == DEFAULT_FOV:  # a constant window size: the compiler unrolls the window loops
        k = _observe_body(pos, goals, goal_pad, pad_obs, pad_occ, h, w, DEFAULT_FOV, nbr, fov, mask,
                          goal_vec, coords, ptr, buf, pbuf)
    else:
        k = _observe_body(pos, goals, goal_pad, pad_obs, pad_occ, h, w, fov_size, nbr, fov, mask,
                          goal_vec, coords, ptr, buf, pbuf)
    return fov, mask, goal_vec, coords, ptr, buf[:k].copy(), pbuf[:k].copy(), pos.copy(), goals.copy()
