"""PIBT as the paper writes it: recursive priority inheritance with backtracking, in plain Python.

The reference for the compiled :func:`services.mapf.pibt.pibt_step` (and for :class:`~services.mapf.pibt.Pibt`
around it): the same algorithm with the same choices (candidate order and its tie-breaks, the
priority order, the draws of the generator), written to be read beside the paper's pseudo-code
(K. Okumura et al., "Priority inheritance with backtracking for iterative multi-agent path finding",
Artificial Intelligence 310, 2022; Algorithm 1) rather than to be fast. ``tests/test_planner_reference.py``
checks that both give the same next cells on random instances.

    PIBT(i):                                   # i has priority: find it a next cell
        C <- [own cell] + neighbours of i, sorted by distance to i's goal (ties: see candidates())
        for v in C:
            if v is reserved for the next step: continue           # vertex conflict
            j <- the agent standing on v now
            if j moves into i's cell: continue                     # swap
            reserve v for i
            if j exists, is not i, and has no next cell yet:
                if not PIBT(j): continue                           # j inherits i's priority; j stuck: next v
            return valid
        reserve i's own cell for i                                 # no candidate left: stay
        return invalid

    one step: reserve the announced next cells (agents not planned: moving obstacles), then
    PIBT(i) for every planned agent i that has no next cell yet, highest priority first.

Plain lists and dicts only; NumPy is used only for the generator (the same draws as the compiled
planner) and the distance rows, which come from the same cache.
"""
from __future__ import annotations

import numpy as np

from . import rng as streams
from .pibt import PRIORITIES

NONE = -1  # "no agent" / "no cell yet"


def candidates(nbr_row, dist_row, tie_row, avoid_occupied: bool, occupied_now: dict) -> list[int]:
    """Agent's next-cell candidates, best first: its own cell (action 0) and its free neighbours
    (actions 1-4), by distance to its goal plus 0.25 x a tie uniform per action, plus 0.5 for a
    neighbour somebody stands on now when ``avoid_occupied``; equal keys keep the action order."""
    keyed = []
    for a in range(5):
        v = nbr_row[a]
        if v < 0:
            continue  # wall or outside
        key = float(dist_row[v]) + 0.25 * tie_row[a]
        if avoid_occupied and a != 0 and v in occupied_now:
            key += 0.5
        keyed.append((key, v))
    keyed.sort(key=lambda kv: kv[0])  # stable
    return [v for _, v in keyed]


def pibt_step(nbr, dist, pos, order, fixed_next, tie, avoid_occupied: bool) -> list[int]:
    """One PIBT step; arguments as :func:`services.mapf.pibt.pibt_step` (no scratch arrays).
    Returns the next cell per agent (-1 for agents neither planned nor announced)."""
    nbr, dist, tie = np.asarray(nbr).tolist(), np.asarray(dist).tolist(), np.asarray(tie).tolist()
    q_from = [int(c) for c in pos]
    n = len(q_from)
    q_to = [NONE] * n
    occupied_now = {q_from[i]: i for i in range(n) if q_from[i] >= 0}
    occupied_next: dict[int, int] = {}

    for i in range(n):  # moving obstacles: their announced next cell is reserved first
        if q_from[i] >= 0 and fixed_next[i] >= 0:
            q_to[i] = int(fixed_next[i])
            occupied_next[q_to[i]] = i

    def pibt(i: int) -> bool:
        for v in candidates(nbr[q_from[i]], dist[i], tie[i], avoid_occupied, occupied_now):
            if v in occupied_next:
                continue  # vertex conflict
            j = occupied_now.get(v, NONE)
            if j != NONE and j != i and q_to[j] == q_from[i]:
                continue  # swap: j already moves into i's cell
            q_to[i] = v
            occupied_next[v] = i
            if j != NONE and j != i and q_to[j] == NONE and not pibt(j):
                continue  # j inherited i's priority and could not leave v: try i's next candidate
            return True
        q_to[i] = q_from[i]  # no candidate left: stay
        occupied_next[q_from[i]] = i
        return False

    for i in (int(k) for k in order):
        if q_from[i] >= 0 and q_to[i] == NONE:
            pibt(i)
    return q_to


def pibt_best_of(nbr, dist, pos, order, fixed_next, ties, avoid_occupied: bool) -> tuple[list[int], int]:
    """:func:`pibt_step` once per tie-break sample (``ties``: (K, n, 5)); the configuration with the
    least total distance to the goals over the planned agents (the first such sample), and that total."""
    best, best_total = None, -1
    for tie in ties:
        q_to = pibt_step(nbr, dist, pos, order, fixed_next, tie, avoid_occupied)
        total = sum(int(dist[i][q_to[i]]) for i in (int(k) for k in order))
        if best is None or total < best_total:
            best, best_total = q_to, total
    return best, best_total


class PibtReference:
    """:class:`services.mapf.pibt.Pibt` in plain Python: lifelong priorities and the generator's draws.

    Priority of agent i at step t: the steps since its current goal was assigned, plus a fixed
    offset in [0, 1) drawn once per agent; ``"aging-distance"`` also subtracts i's remaining
    distance to its goal (agents with an unknown position: nothing). Higher goes first; equal
    priorities keep the agents' order. Each step draws (samples, n, 5) tie uniforms, one block.
    """

    def __init__(self, grid, n: int, cache, seed: int = 0, avoid_occupied: bool = True,
                 priority: str = "aging-distance", samples: int = 4):
        if priority not in PRIORITIES:
            raise ValueError(f"priority: must be one of {', '.join(PRIORITIES)}, got {priority!r}")
        self.nbr = np.asarray(grid.neighbors, np.int64)
        self.cache = cache
        self.n = int(n)
        self.rng = np.random.default_rng([int(seed), streams.PIBT])
        self.offset = self.rng.random(self.n).tolist()
        self.goal = [NONE] * self.n
        self.dist = [None] * self.n  # distance row to the current goal, per agent
        self.assigned_t = [0] * self.n
        self.avoid_occupied = bool(avoid_occupied)
        self.priority = priority
        self.samples = int(samples)

    def refresh(self, goals, t: int) -> None:
        for i in range(self.n):
            if int(goals[i]) != self.goal[i]:
                self.goal[i] = int(goals[i])
                self.dist[i] = self.cache.field(self.goal[i]).tolist()
                self.assigned_t[i] = t

    def priority_of(self, i: int, t: int, pos) -> float:
        p = float(t - self.assigned_t[i]) + self.offset[i]
        if self.priority == "aging-distance" and pos[i] >= 0:
            p -= float(self.dist[i][pos[i]])
        return p

    def step(self, pos, goals, planned, fixed_next=None, t: int = 0) -> list[int]:
        """Next cell per agent at step t (arguments as :meth:`services.mapf.pibt.Pibt.step`)."""
        self.refresh(goals, t)
        pos = [int(c) for c in pos]
        agents = [i for i in range(self.n) if planned[i] and pos[i] >= 0]
        order = sorted(agents, key=lambda i: -self.priority_of(i, t, pos))  # stable
        if fixed_next is None:
            fixed_next = [NONE] * self.n
        ties = self.rng.random((self.samples, self.n, 5))
        return pibt_best_of(self.nbr, self.dist, pos, order, fixed_next, ties, self.avoid_occupied)[0]
