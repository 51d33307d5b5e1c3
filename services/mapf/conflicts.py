"""Predicted next moves, conflict detection and conflict windows (the cloud's view, vectorized).

The cloud predicts every agent it knows about with the same shortest-path rule the local A*
controller follows (progress first, an equally short move into a free cell preferred, waiting
ranked between progress and retreat); a *detected conflict* is a pair of predicted moves the
arbitration would cancel: two agents entering one cell (vertex), two agents trading cells (edge
swap), or a move into a cell whose occupant is predicted to stay (blocked). With a lookahead
``L > 1`` the individual shortest paths are rolled out ``L`` steps (ignoring each other) and
their vertex and swap conflicts at every step are reported too.
"""
from __future__ import annotations

import numpy as np

from .heuristics import UNREACHABLE

OCCUPIED_PENALTY = 0.25  # as edge_agent.local_astar: prefer an equally short free move
STAY_COST = 0.5


def shortest_moves(neighbors: np.ndarray, dist: np.ndarray, pos: np.ndarray, occupied: np.ndarray | None = None,
                   avoid_occupied: bool = True) -> np.ndarray:
    """(n,) action per agent: its next move along a shortest path.

    dist: (n, H*W) distance rows (one per agent, to its goal); pos: (n,) cells (must be >= 0);
    occupied: (H*W,) bool cells believed occupied (penalized when ``avoid_occupied``).
    """
    n = len(pos)
    if n == 0:
        return np.zeros(0, np.int64)
    nbr = neighbors[pos]  # (n, 5)
    d = dist[np.arange(n)[:, None], np.maximum(nbr, 0)].astype(np.float32)
    d[nbr < 0] = np.float32(UNREACHABLE)
    d[:, 0] += STAY_COST
    if occupied is not None and avoid_occupied:
        occ = occupied[np.maximum(nbr, 0)] & (nbr >= 0)
        occ[:, 0] = False
        d += OCCUPIED_PENALTY * occ
    return np.argmin(d, axis=1).astype(np.int64)


def step_conflicts(pos: np.ndarray, nxt: np.ndarray, size: int, blocked: bool = True) -> np.ndarray:
    """Cells where the joint move pos -> nxt (distinct cells) has a conflict, unique, sorted.

    Vertex conflicts report the contested cell; swaps and blocked moves report both cells.
    """
    n = len(pos)
    if n < 2:
        return np.zeros(0, np.int64)
    out = []
    # vertex
    order = np.argsort(nxt, kind="stable")
    s = nxt[order]
    dup = np.flatnonzero(s[1:] == s[:-1])
    if len(dup):
        out.append(s[dup])
    occ = np.full(size, -1, np.int64)
    occ[pos] = np.arange(n)
    moving = nxt != pos
    j = occ[nxt]
    other = (j >= 0) & moving
    jj = np.where(other, j, 0)
    swap = other & (nxt[jj] == pos)
    if swap.any():
        out.append(pos[swap])
        out.append(nxt[swap])
    if blocked:
        blk = other & (nxt[jj] == pos[jj])
        if blk.any():
            out.append(pos[blk])
            out.append(nxt[blk])
    if not out:
        return np.zeros(0, np.int64)
    return np.unique(np.concatenate(out))


def rollout(neighbors: np.ndarray, dist: np.ndarray, pos: np.ndarray, first: np.ndarray, steps: int) -> np.ndarray:
    """(steps+1, n) cells along each agent's shortest path: row 0 = pos, row 1 = first, then greedy."""
    n = len(pos)
    out = np.empty((steps + 1, n), np.int64)
    out[0] = pos
    if steps == 0:
        return out
    out[1] = first
    rows = np.arange(n)[:, None]
    for t in range(2, steps + 1):
        nbr = neighbors[out[t - 1]]
        d = dist[rows, np.maximum(nbr, 0)].astype(np.int64)
        d[nbr < 0] = 2**40
        a = np.argmin(d, axis=1)
        out[t] = nbr[np.arange(n), a]
    return out


def predicted_conflicts(neighbors: np.ndarray, dist: np.ndarray, pos: np.ndarray, nxt: np.ndarray,
                        lookahead: int = 1) -> np.ndarray:
    """Conflict cells of the predicted next step and, for lookahead > 1, of the rolled-out paths."""
    size = neighbors.shape[0]
    cells = [step_conflicts(pos, nxt, size)]
    if lookahead > 1:
        paths = rollout(neighbors, dist, pos, nxt, lookahead)
        for t in range(2, lookahead + 1):
            cells.append(step_conflicts(paths[t - 1], paths[t], size, blocked=False))
    c = np.concatenate(cells)
    return np.unique(c) if len(c) else c


def in_windows(width: int, centers: np.ndarray, cells: np.ndarray, window: int = 9) -> np.ndarray:
    """(len(cells),) bool: the cell lies in a ``window x window`` square around some centre."""
    if len(centers) == 0 or len(cells) == 0:
        return np.zeros(len(cells), bool)
    half = window // 2
    cr, cc = np.divmod(np.asarray(centers, np.int64), width)
    r, c = np.divmod(np.asarray(cells, np.int64), width)
    hit = (np.abs(r[:, None] - cr[None, :]) <= half) & (np.abs(c[:, None] - cc[None, :]) <= half)
    return hit.any(axis=1)


def believed_unique(pos: np.ndarray, last_seen: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: agents with a known position, keeping, where stale beliefs put two agents in one
    cell, only the most recently reported one (ties: the lowest id)."""
    pos = np.asarray(pos, np.int64)
    known = pos >= 0
    idx = np.flatnonzero(known)
    if len(idx) < 2:
        return known
    seen = np.zeros(len(pos), np.int64) if last_seen is None else np.asarray(last_seen, np.int64)
    order = idx[np.lexsort((idx, -seen[idx]))]
    _, first = np.unique(pos[order], return_index=True)
    out = np.zeros(len(pos), bool)
    out[order[first]] = True
    return out
