"""The grid graph: obstacles, free cells, 4-connectivity and connected components.

Cells are addressed by flat index ``cell = row * width + col`` on the hot path;
``(row, col)`` pairs appear only at the edges (files, JSON, recordings).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Action order is part of the public contract (logits, recordings, demonstrations).
ACTIONS = ("stay", "up", "down", "left", "right")
STAY, UP, DOWN, LEFT, RIGHT = range(5)
# (drow, dcol) per action.
DELTAS = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.int64)
# The opposite ("back") action and the two orthogonal ("side") actions of each action.
BACK = np.array([STAY, DOWN, UP, RIGHT, LEFT], dtype=np.int64)
SIDES = np.array([[STAY, STAY], [LEFT, RIGHT], [LEFT, RIGHT], [UP, DOWN], [UP, DOWN]], dtype=np.int64)


class MapError(ValueError):
    """A map or scenario that cannot be used; the message names the file (and line)."""


class ConfigError(ValueError):
    """An invalid setting; the message starts with the field's name."""


@dataclass(eq=False)
class Grid:
    """A 4-connected grid map. ``obstacles[r, c]`` is True for a blocked cell."""

    obstacles: np.ndarray
    name: str = "grid"
    # Derived, filled in __post_init__.
    neighbors: np.ndarray = field(init=False, repr=False)
    component: np.ndarray = field(init=False, repr=False)
    component_size: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        obs = np.ascontiguousarray(self.obstacles, dtype=bool)
        if obs.ndim != 2 or obs.shape[0] < 1 or obs.shape[1] < 1:
            raise MapError(f"{self.name}: a map must be a non-empty 2-D grid")
        self.obstacles = obs
        self.neighbors = _neighbor_table(obs)
        self.component, self.component_size = _components(obs, self.neighbors)

    @property
    def height(self) -> int:
        return int(self.obstacles.shape[0])

    @property
    def width(self) -> int:
        return int(self.obstacles.shape[1])

    @property
    def size(self) -> int:
        return self.height * self.width

    @property
    def free_cells(self) -> np.ndarray:
        return np.flatnonzero(~self.obstacles.ravel())

    @property
    def num_free(self) -> int:
        return int((~self.obstacles).sum())

    def cell(self, row: int, col: int) -> int:
        return int(row) * self.width + int(col)

    def rc(self, cells: np.ndarray) -> np.ndarray:
        """Flat indices -> (k, 2) array of [row, col]."""
        cells = np.asarray(cells, dtype=np.int64)
        return np.stack([cells // self.width, cells % self.width], axis=-1)

    def is_free(self, row: int, col: int) -> bool:
        return 0 <= row < self.height and 0 <= col < self.width and not self.obstacles[row, col]


def _neighbor_table(obs: np.ndarray) -> np.ndarray:
    """(H*W, 5) table: the cell reached by each action, or -1 (outside / obstacle).

    Column 0 (stay) is the cell itself for free cells. Precomputing this turns the
    kernel, arbitration and BFS into gathers with no bounds checks.
    """
    h, w = obs.shape
    rows, cols = np.divmod(np.arange(h * w), w)
    table = np.full((h * w, 5), -1, dtype=np.int64)
    for a in range(5):
        r = rows + DELTAS[a, 0]
        c = cols + DELTAS[a, 1]
        ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        idx = np.where(ok, r * w + c, 0)
        ok &= ~obs.ravel()[idx]
        table[:, a] = np.where(ok, idx, -1)
    table[obs.ravel()] = -1
    return table


def _components(obs: np.ndarray, nbr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """4-connected components in pure NumPy (min-label hooking + pointer jumping), so the edge
    runtime needs neither scipy nor a JIT. Labels are numbered in order of their smallest cell."""
    size = nbr.shape[0]
    free = ~obs.ravel()
    lab = np.where(free, np.arange(size), -1).astype(np.int64)
    src = np.repeat(np.arange(size), 4)
    dst = nbr[:, 1:].ravel()
    keep = dst >= 0
    src, dst = src[keep], dst[keep]
    while True:
        m = np.minimum(lab[src], lab[dst])
        new = lab.copy()
        np.minimum.at(new, src, m)
        np.minimum.at(new, lab[src], m)  # hook the root, not just the cell
        fcells = np.flatnonzero(free)
        while True:  # pointer jumping to the roots
            jumped = new[new[fcells]]
            if np.array_equal(jumped, new[fcells]):
                break
            new[fcells] = jumped
        if np.array_equal(new, lab):
            break
        lab = new
    roots, dense = np.unique(lab[free], return_inverse=True)
    out = np.full(size, -1, np.int64)
    out[free] = dense
    sizes = np.bincount(dense, minlength=len(roots)).astype(np.int64)
    return out, sizes
