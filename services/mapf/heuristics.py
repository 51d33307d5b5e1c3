"""Shortest-path distance fields on the 4-connected grid, cached per goal cell.

A field ``d[c]`` is the number of moves from cell ``c`` to the goal (``UNREACHABLE`` for
obstacles and other components). Fields are computed by a BFS from the goal (compiled; or NumPy on the edge)
(the graph is undirected, so one BFS serves every start: an exact A* heuristic and the
path itself at once) and kept in a bounded LRU cache, so lifelong reassignment costs one
BFS per new goal, not a recomputation of the world.
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np

from .grid import Grid

UNREACHABLE = np.int32(2**30)


def bfs_field(neighbors: np.ndarray, goal: int, out: np.ndarray) -> None:
    """Compiled BFS (numba, loaded on first use)."""
    from ._bfs_jit import bfs_field_jit

    bfs_field_jit(neighbors, goal, out)


def bfs_field_numpy(neighbors: np.ndarray, goal: int, out: np.ndarray) -> None:
    """The same BFS, layer by layer in NumPy: no JIT, for the edge runtime (small on-board
    computers; the edge process stays far below numba's memory footprint)."""
    out[:] = UNREACHABLE
    if neighbors[goal, 0] < 0:
        return
    out[goal] = 0
    frontier = np.array([goal], np.int64)
    d = 0
    while frontier.size:
        d += 1
        nxt = neighbors[frontier, 1:].ravel()
        nxt = nxt[nxt >= 0]
        nxt = nxt[out[nxt] == UNREACHABLE]
        if not nxt.size:
            break
        nxt = np.unique(nxt)
        out[nxt] = d
        frontier = nxt


class DistanceCache:
    """LRU cache of distance fields keyed by goal cell.

    ``max_bytes`` bounds memory (default 128 MiB): den520d fields are 256 KiB each, so
    about 500 of them stay resident; small maps keep thousands.
    """

    def __init__(self, grid: Grid, max_bytes: int = 128 * 2**20, compiled: bool = True):
        self.grid = grid
        self._nbr = grid.neighbors
        self._fields: OrderedDict[int, np.ndarray] = OrderedDict()
        self.max_fields = max(8, max_bytes // (4 * grid.size))
        self.computed = 0  # number of BFS runs (for benchmarks and tests)
        self._bfs = bfs_field if compiled else bfs_field_numpy

    def field(self, goal: int) -> np.ndarray:
        goal = int(goal)
        f = self._fields.get(goal)
        if f is not None:
            self._fields.move_to_end(goal)
            return f
        f = np.empty(self.grid.size, dtype=np.int32)
        self._bfs(self._nbr, goal, f)
        self.computed += 1
        self._fields[goal] = f
        if len(self._fields) > self.max_fields:
            self._fields.popitem(last=False)
        return f

    def stack(self, goals: np.ndarray) -> np.ndarray:
        """(len(goals), H*W) int32 fields, one row per goal (rows may repeat)."""
        goals = np.asarray(goals, dtype=np.int64)
        uniq, inv = np.unique(goals, return_inverse=True)
        rows = np.stack([self.field(g) for g in uniq]) if len(uniq) else np.empty((0, self.grid.size), np.int32)
        return rows[inv]

    def distances(self, starts: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Shortest-path length from each start to its goal."""
        starts = np.asarray(starts, dtype=np.int64)
        return np.array([self.field(g)[s] for s, g in zip(starts, np.asarray(goals))], dtype=np.int64)
