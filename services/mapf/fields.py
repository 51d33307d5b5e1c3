"""Shortest-path distance fields on the 4-connected grid, NumPy only (no JIT), cached per goal.

A field ``d[c]`` is the number of moves from cell ``c`` to the goal (``UNREACHABLE`` for
obstacles and other components), from a BFS from the goal (the graph is undirected, so one
BFS serves every start: an exact A* heuristic and the path itself at once), kept in a bounded
LRU cache, so lifelong reassignment costs one BFS per new goal.

This module is what the edge runtime uses (a bit-parallel BFS in plain Python); the compiled
BFS and the cache that uses it by default are in :mod:`services.mapf.heuristics`, which the
edge never imports (it would load numba).
"""
from __future__ import annotations

from collections import OrderedDict
from typing import Callable

import numpy as np

from .grid import Grid

UNREACHABLE = np.int32(2**30)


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


class BitBFS:
    """The same BFS with the grid as one Python integer, a bit per cell: a whole BFS layer is
    four shifts and masks of that integer (a few microseconds on a 64x64 map) instead of a
    gather, a filter and a sort over the frontier. The distances are assembled at the end from
    their binary digits (one OR per set bit of each layer's distance). For the edge runtime: no
    JIT, ~3x faster than :func:`bfs_field_numpy` on the benchmark maps, identical fields."""

    def __init__(self, neighbors: np.ndarray, width: int):
        n = len(neighbors)
        idx = np.arange(n)
        steps = (-width, width, -1, 1)  # up, down, left, right: neighbors[:, 1:]
        for k, dk in enumerate(steps, start=1):
            col = neighbors[:, k]
            if not np.all((col < 0) | (col == idx + dk)):
                raise ValueError("BitBFS: neighbor table is not a 4-connected row-major grid")
        self.n, self.width, self.nbytes = n, int(width), (n + 7) // 8
        self.free = neighbors[:, 0] >= 0
        self.up, self.down, self.left, self.right = (self._int(neighbors[:, k] >= 0) for k in range(1, 5))

    def _int(self, mask: np.ndarray) -> int:
        return int.from_bytes(np.packbits(mask, bitorder="little").tobytes(), "little")

    def __call__(self, neighbors: np.ndarray, goal: int, out: np.ndarray) -> None:
        out[:] = UNREACHABLE
        if not self.free[goal]:
            return
        w, up, down, left, right = self.width, self.up, self.down, self.left, self.right
        frontier = visited = 1 << int(goal)
        planes: list[int] = []  # planes[k]: cells whose distance has bit k set
        d = 0
        while True:
            nxt = (((frontier & up) >> w) | ((frontier & down) << w) | ((frontier & left) >> 1)
                   | ((frontier & right) << 1)) & ~visited
            if not nxt:
                break
            d += 1
            visited |= nxt
            frontier = nxt
            k, v = 0, d
            while v:
                if v & 1:
                    if k == len(planes):
                        planes.append(0)
                    planes[k] |= nxt
                v >>= 1
                k += 1
        nb = self.nbytes
        buf = b"".join(p.to_bytes(nb, "little") for p in (visited, *planes))
        bits = np.unpackbits(np.frombuffer(buf, np.uint8), bitorder="little").reshape(len(planes) + 1, -1)[:, :self.n]
        dist = np.zeros(self.n, np.int32)
        for k in range(len(planes)):
            dist |= bits[k + 1].astype(np.int32) << k
        np.copyto(out, dist, where=bits[0].astype(bool))


class FieldCache:
    """LRU cache of distance fields keyed by goal cell (NumPy BFS unless ``bfs`` is given).

    ``max_bytes`` bounds memory (default 128 MiB): den520d fields are 256 KiB each, so
    about 500 of them stay resident; small maps keep thousands.
    """

    def __init__(self, grid: Grid, max_bytes: int = 128 * 2**20,
                 bfs: Callable[[np.ndarray, int, np.ndarray], None] | None = None):
        """``bfs(neighbors, goal, out)`` fills ``out``; by default the bit-parallel BFS (the
        layer-by-layer NumPy one where the grid is not a row-major 4-connected grid)."""
        self.grid = grid
        self._nbr = grid.neighbors
        self._fields: OrderedDict[int, np.ndarray] = OrderedDict()
        self.max_fields = max(8, max_bytes // (4 * grid.size))
        self.computed = 0  # number of BFS runs (for benchmarks and tests)
        if bfs is None:
            try:
                bfs = BitBFS(grid.neighbors, grid.width)
            except ValueError:
                bfs = bfs_field_numpy
        self._bfs = bfs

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

    def fill(self, goals: np.ndarray) -> int:
        """Compute the fields of ``goals`` not yet cached (ahead of the step that needs them);
        the number computed. Goals already cached move to the LRU's recent end."""
        before = self.computed
        for g in np.unique(np.asarray(goals, dtype=np.int64)).tolist():
            self.field(g)
        return self.computed - before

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
