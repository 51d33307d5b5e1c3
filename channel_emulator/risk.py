"""Risk centres derived from the map, with weights, for the submodular UL scheduler.

A free cell is a risk centre when it is one of (4-connectivity; outside the map counts as
blocked):

- **corridor**: a cell where exactly two separate passages meet (:func:`passage_arcs`: the
  free arcs of its 8-cell ring), i.e. a width-1 corridor cell or bend, or a diagonal squeeze;
- **door**: a straight corridor cell (left and right, or up and down, blocked) whose two open
  sides both lead to cells that are not straight width-1 passages: a one-cell gap between two
  open areas;
- **intersection**: three or four separate passages meet (a junction, as opposed to open
  floor or a cell along a wall);
- **articulation point**: removing the cell disconnects its component (Tarjan);
- **bottleneck**: normalized betweenness centrality >= 0.25 (the busiest routes).

Betweenness is Brandes' algorithm on the free-cell graph from up to ``max_sources`` source
cells spread evenly over the free cells (deterministic, exact for small maps), normalized by
its maximum. The weight of a centre is::

    w = max(1.0 corridor, 1.5 intersection, 2.0 door, 2.0 articulation, 1.0 bottleneck)
        + 2.0 * betweenness_norm

so every centre weighs between 1 and 4. Weights can be replaced at run time (for example by
observed conflict rates) by passing ``weights`` to the scheduler.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from services.mapf.grid import Grid

CORRIDOR, DOOR, INTERSECTION, ARTICULATION, BOTTLENECK = 1, 2, 4, 8, 16
KIND_NAMES = {CORRIDOR: "corridor", DOOR: "door", INTERSECTION: "intersection",
              ARTICULATION: "articulation", BOTTLENECK: "bottleneck"}
KIND_WEIGHT = {CORRIDOR: 1.0, DOOR: 2.0, INTERSECTION: 1.5, ARTICULATION: 2.0, BOTTLENECK: 1.0}
BETWEENNESS_WEIGHT = 2.0
BOTTLENECK_LEVEL = 0.25


@dataclass(frozen=True)
class RiskCentres:
    cells: np.ndarray  # (U,) int64 flat cells
    weights: np.ndarray  # (U,) float64 > 0
    kinds: np.ndarray  # (U,) int64 bitmask of CORRIDOR | DOOR | ...
    index: np.ndarray  # (H*W,) int32: centre id of a cell, -1 if none
    betweenness: np.ndarray  # (H*W,) float64 normalized to [0, 1]

    @property
    def size(self) -> int:
        return int(self.cells.shape[0])


def passage_arcs(obstacles: np.ndarray) -> np.ndarray:
    """(H*W,) number of separate passages meeting at each cell: the free arcs of its 8-cell ring
    (walked in circular order) that contain an orthogonal neighbour. Open floor or a cell along a
    wall has 1, a corridor cell or bend 2, a junction 3 or 4; a dead end 1, an enclosed cell 0."""
    pad = np.pad(obstacles, 1, constant_values=True)
    h, w = obstacles.shape
    # ring order UL, U, UR, R, DR, D, DL, L (orthogonals at odd positions)
    offs = [(0, 0), (0, 1), (0, 2), (1, 2), (2, 2), (2, 1), (2, 0), (1, 0)]
    ring = np.stack([~pad[r:r + h, c:c + w].ravel() for r, c in offs], axis=1)
    starts = ring & ~np.roll(ring, 1, axis=1)
    runs = starts.sum(axis=1)
    diag = ring[:, 0::2]
    isolated = diag & ~ring[:, 1::2] & ~np.roll(ring[:, 1::2], 1, axis=1)  # diagonal i between orth i-1, i
    arcs = runs - isolated.sum(axis=1)
    arcs = np.where(ring.all(axis=1), 1, arcs)
    return np.where(obstacles.ravel(), 0, arcs).astype(np.int64)


@nb.njit(cache=True, nogil=True)
def _articulation(nbr: np.ndarray, free: np.ndarray) -> np.ndarray:
    """Articulation points of the 4-connected free-cell graph (iterative Tarjan)."""
    n = nbr.shape[0]
    disc = np.full(n, -1, np.int64)
    low = np.zeros(n, np.int64)
    parent = np.full(n, -1, np.int64)
    child_count = np.zeros(n, np.int64)
    it = np.zeros(n, np.int64)  # next neighbour slot (1..4) to visit
    art = np.zeros(n, np.bool_)
    stack = np.empty(n, np.int64)
    timer = 0
    for root in range(n):
        if not free[root] or disc[root] >= 0:
            continue
        top = 0
        stack[0] = root
        disc[root] = timer
        low[root] = timer
        timer += 1
        it[root] = 1
        while top >= 0:
            v = stack[top]
            if it[v] <= 4:
                a = it[v]
                it[v] += 1
                u = nbr[v, a]
                if u < 0:
                    continue
                if disc[u] < 0:
                    parent[u] = v
                    child_count[v] += 1
                    disc[u] = timer
                    low[u] = timer
                    timer += 1
                    it[u] = 1
                    top += 1
                    stack[top] = u
                elif u != parent[v]:
                    if disc[u] < low[v]:
                        low[v] = disc[u]
            else:
                top -= 1
                p = parent[v]
                if p >= 0:
                    if low[v] < low[p]:
                        low[p] = low[v]
                    if parent[p] >= 0 and low[v] >= disc[p]:
                        art[p] = True
        if child_count[root] >= 2:
            art[root] = True
    return art


@nb.njit(cache=True, nogil=True)
def _betweenness(nbr: np.ndarray, sources: np.ndarray) -> np.ndarray:
    n = nbr.shape[0]
    bc = np.zeros(n, np.float64)
    dist = np.empty(n, np.int64)
    sigma = np.empty(n, np.float64)
    delta = np.empty(n, np.float64)
    order = np.empty(n, np.int64)
    for si in range(sources.shape[0]):
        s = sources[si]
        dist[:] = -1
        sigma[:] = 0.0
        delta[:] = 0.0
        dist[s] = 0
        sigma[s] = 1.0
        head = 0
        tail = 1
        order[0] = s
        while head < tail:
            v = order[head]
            head += 1
            for a in range(1, 5):
                u = nbr[v, a]
                if u < 0:
                    continue
                if dist[u] < 0:
                    dist[u] = dist[v] + 1
                    order[tail] = u
                    tail += 1
                if dist[u] == dist[v] + 1:
                    sigma[u] += sigma[v]
        for i in range(tail - 1, 0, -1):
            w = order[i]
            for a in range(1, 5):
                v = nbr[w, a]
                if v >= 0 and dist[v] == dist[w] - 1:
                    delta[v] += sigma[v] / sigma[w] * (1.0 + delta[w])
            bc[w] += delta[w]
    return bc


def risk_centres(grid: Grid, max_sources: int = 128) -> RiskCentres:
    """Risk centres and weights of ``grid`` (see module doc). Deterministic: depends on the map only."""
    obs = grid.obstacles
    h, w = obs.shape
    free = ~obs.ravel()
    nbr = grid.neighbors
    blocked = nbr[:, 1:5] < 0  # up, down, left, right
    up, down, left, right = blocked[:, 0], blocked[:, 1], blocked[:, 2], blocked[:, 3]
    lr = left & right
    ud = up & down
    arcs = passage_arcs(obs)
    corridor = free & (arcs == 2)
    intersection = free & (arcs >= 3)

    straight = free & (lr | ud)  # width-1 straight passage cells

    def open_side(a: int) -> np.ndarray:  # neighbour in direction a is free and not a straight passage
        nb_ = nbr[:, a]
        return (nb_ >= 0) & ~straight[np.maximum(nb_, 0)]

    door = corridor & ((lr & open_side(1) & open_side(2)) | (ud & open_side(3) & open_side(4)))
    art = _articulation(nbr, free)
    free_idx = np.flatnonzero(free)
    if free_idx.size:
        ns = min(int(max_sources), free_idx.size)
        src = free_idx[np.linspace(0, free_idx.size - 1, ns).round().astype(np.int64)]
        bc = _betweenness(nbr, np.unique(src))
        top = bc.max()
        bc = bc / top if top > 0 else bc
    else:
        bc = np.zeros(h * w)
    bottleneck = free & (bc >= BOTTLENECK_LEVEL)
    kinds = (corridor * CORRIDOR) | (door * DOOR) | (intersection * INTERSECTION) | (art * ARTICULATION) \
        | (bottleneck * BOTTLENECK)
    kinds = kinds.astype(np.int64)
    base = np.zeros(h * w)
    for bit, wt in KIND_WEIGHT.items():
        base = np.maximum(base, np.where(kinds & bit, wt, 0.0))
    cells = np.flatnonzero(free & (kinds > 0))
    weights = base[cells] + BETWEENNESS_WEIGHT * bc[cells]
    index = np.full(h * w, -1, dtype=np.int32)
    index[cells] = np.arange(cells.size, dtype=np.int32)
    return RiskCentres(cells.astype(np.int64), weights.astype(np.float64), kinds[cells], index, bc)
