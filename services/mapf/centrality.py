"""Map centrality and cost-weighted distance fields, NumPy only (the edge runtime imports this).

Follower's static cost (Skrynnik et al., AAAI-24): entering cell ``c`` costs
``max_avg / avg(c)``, where ``avg(c)`` is the mean BFS distance from ``c`` to every other cell
of its component and ``max_avg`` the largest such mean on the map. Central cells (small
``avg``) cost more, so planned paths spread away from bottlenecks. The table depends only on
the map: :func:`static_cost` computes it once per map per process (exact all-pairs BFS, bit
parallel: one bit per (source, target) pair, a whole BFS layer of every source in five ORs)
and keeps it keyed by the map's content.

:func:`weighted_fields` is the cost-to-go to goals under per-cell entering costs (Follower's
A* heuristic under the static cost), for a batch of goals at once by whole-array sweeps.
"""
from __future__ import annotations

import hashlib

import numpy as np

from .grid import Grid

_STATIC: dict[str, np.ndarray] = {}


def map_digest(grid: Grid) -> str:
    return hashlib.sha1(np.packbits(grid.obstacles).tobytes() + repr(grid.obstacles.shape).encode()).hexdigest()


def mean_bfs_distance(grid: Grid) -> np.ndarray:
    """(H*W,) float64: each free cell's mean BFS distance to the other cells of its component
    (0 for obstacles and for cells alone in their component)."""
    free = grid.free_cells
    n = len(free)
    out = np.zeros(grid.size, np.float64)
    if n == 0:
        return out
    row_of = np.full(grid.size, -1, np.int64)
    row_of[free] = np.arange(n)
    nb = grid.neighbors[free, 1:]
    # A missing neighbour points at the row itself: OR-ing a row into itself changes nothing.
    nbr = np.where(nb >= 0, row_of[np.maximum(nb, 0)], np.arange(n)[:, None])
    words = (n + 63) // 64
    reach = np.zeros((n, words), np.uint64)  # reach[i]: cells within the current depth of cell i
    reach[np.arange(n), np.arange(n) // 64] = np.uint64(1) << (np.arange(n) % 64).astype(np.uint64)
    comp = grid.component_size[grid.component[free]]
    total = np.zeros(n, np.int64)  # sum over depths of the cells not yet reached = sum of distances
    active = np.arange(n)
    while True:
        left = comp[active] - np.bitwise_count(reach[active]).sum(axis=1, dtype=np.int64)
        total[active] += left
        active = active[left > 0]
        if not active.size:
            break
        nxt = nbr[active]
        reach[active] = (reach[active] | reach[nxt[:, 0]] | reach[nxt[:, 1]] | reach[nxt[:, 2]]
                         | reach[nxt[:, 3]])  # (the right side is read in full before the write)
    out[free] = total / np.maximum(comp - 1, 1)
    return out


def static_cost(grid: Grid) -> np.ndarray:
    """(H*W,) float64 entering cost ``max_avg / avg(cell)`` (>= 1) on free cells, inf on
    obstacles; 1 for a cell alone in its component. Computed once per map per process."""
    key = map_digest(grid)
    cost = _STATIC.get(key)
    if cost is None:
        avg = mean_bfs_distance(grid)
        cost = np.full(grid.size, np.inf)
        free = grid.free_cells
        a = avg[free]
        top = a.max(initial=0.0)
        cost[free] = np.where(a > 0, top / np.where(a > 0, a, 1.0), 1.0)
        cost.setflags(write=False)
        _STATIC[key] = cost
    return cost


def weighted_fields(grid: Grid, cost: np.ndarray, goals) -> np.ndarray:
    """(len(goals), H*W) float64: row ``k`` is the cost of the cheapest path from each cell to
    ``goals[k]``, a path costing the sum of ``cost`` over the cells it enters (the goal
    included, the start not); inf where the goal cannot be reached (``cost`` inf on obstacles).

    Bellman-Ford on the grid, every goal of the batch at once: each sweep pulls, for every
    cell, the cheapest of its four neighbours' (cost-to-go + entering cost), a handful of
    whole-array operations; it stops when a sweep changes nothing (after about as many sweeps
    as the longest cheapest path has moves)."""
    h, w = grid.height, grid.width
    goals = np.asarray(goals, np.int64).reshape(-1)
    k = len(goals)
    c = np.full((h + 2, w + 2), np.inf)
    c[1:-1, 1:-1] = np.asarray(cost, np.float64).reshape(h, w)
    blocked = np.where(np.isinf(c[1:-1, 1:-1]), np.inf, 0.0)  # added to a sweep: obstacles stay inf
    d = np.full((k, h + 2, w + 2), np.inf)
    gr, gc = np.divmod(goals, w)
    ok = ~grid.obstacles.ravel()[goals]
    d[np.flatnonzero(ok), gr[ok] + 1, gc[ok] + 1] = 0.0
    through = np.empty_like(d)
    best = np.empty((k, h, w))
    inner = d[:, 1:-1, 1:-1]
    while True:
        np.add(d, c, out=through)
        np.minimum(through[:, :-2, 1:-1], through[:, 2:, 1:-1], out=best)
        np.minimum(best, through[:, 1:-1, :-2], out=best)
        np.minimum(best, through[:, 1:-1, 2:], out=best)
        np.add(best, blocked, out=best)
        np.minimum(best, inner, out=best)
        if np.array_equal(best, inner):
            return inner.reshape(k, h * w).copy()
        inner[...] = best


def weighted_field(grid: Grid, cost: np.ndarray, goal: int) -> np.ndarray:
    """:func:`weighted_fields` of one goal, (H*W,)."""
    return weighted_fields(grid, cost, [goal])[0]
