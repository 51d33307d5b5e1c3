"""Shortest-path distance fields with the compiled BFS (numba): the cache the world, the cloud
and batch mode use.

The fields, the NumPy BFS variants and the cache itself are in :mod:`services.mapf.fields`
(NumPy only, what the edge runtime imports); this module adds the compiled BFS and
:class:`DistanceCache`, a :class:`~services.mapf.fields.FieldCache` that uses it by default.
"""
from __future__ import annotations

import numpy as np

from .fields import UNREACHABLE, BitBFS, FieldCache, bfs_field_numpy
from .grid import Grid

__all__ = ["UNREACHABLE", "BitBFS", "DistanceCache", "FieldCache", "bfs_field", "bfs_field_numpy"]


def bfs_field(neighbors: np.ndarray, goal: int, out: np.ndarray) -> None:
    """Compiled BFS (numba, loaded on first use)."""
    from ._bfs_jit import bfs_field_jit

    bfs_field_jit(neighbors, goal, out)


class DistanceCache(FieldCache):
    """LRU cache of distance fields keyed by goal cell, filled by the compiled BFS
    (``compiled=False``: the NumPy BFS of :class:`FieldCache`, identical fields).

    ``max_bytes`` bounds memory (default 128 MiB): den520d fields are 256 KiB each, so
    about 500 of them stay resident; small maps keep thousands.
    """

    def __init__(self, grid: Grid, max_bytes: int = 128 * 2**20, compiled: bool = True):
        super().__init__(grid, max_bytes, bfs_field if compiled else None)
