"""PIBT: priority inheritance with backtracking, one step of lifelong planning, compiled (numba).

Written from the published algorithm: K. Okumura, M. Machida, X. Defago and Y. Tamura,
"Priority inheritance with backtracking for iterative multi-agent path finding", Artificial
Intelligence 310 (2022) (IJCAI 2019).

Agents are taken in decreasing priority. An agent ``i`` tries its candidate cells (its own cell and
its free neighbours) in increasing distance to its goal; among equally short ones a cell nobody
stands on comes first (``avoid_occupied``, the tie-break of the authors' implementation), then
per-step uniforms decide. A cell
already reserved for the next step is skipped, and so is the cell of an agent that already
reserved ``i``'s cell (that would be a swap). If the chosen cell holds an agent ``j`` that has not
moved yet, ``j`` inherits ``i``'s priority and must move away first (recursively); if it cannot,
``i`` backtracks to its next candidate. An agent with no candidate left stays. The recursion is
an explicit stack, so no Python runs per agent; ``services/mapf/pibt_reference.py`` is the same
algorithm as the paper's recursive pseudo-code in plain Python, and tests/test_planner_reference.py
holds the two equal.

The result never has two planned agents in one cell, nor two agents trading cells. Agents that
are not planned here but whose next cell is announced (``fixed_next``) are moving obstacles:
their next cell is reserved first and they never inherit a priority; a planned agent moves into
the cell of one only if that one announced it leaves.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from . import rng as streams
from .conflicts import believed_unique, shortest_moves
from .controller import CloudView


# The one-step reservation tables PIBT and reserve-astar (cloud_server/reservation.py) share. Numba's
# cache keys a compiled function on its own file only: after editing these two, touch
# cloud_server/reservation.py too (or clear its __pycache__), or reserve_step keeps the old code.
@nb.njit(cache=True, nogil=True)
def open_tables(pos, fixed_next, occ_now, occ_next, q_to):
    """Start a step: q_to all -1, occ_now[cell] = the agent standing there, and the announced next
    cells of the agents not planned (moving obstacles) reserved first, in q_to and occ_next."""
    n = pos.shape[0]
    for i in range(n):
        q_to[i] = -1
        if pos[i] >= 0:
            occ_now[pos[i]] = i
    for i in range(n):
        if pos[i] >= 0 and fixed_next[i] >= 0:
            q_to[i] = fixed_next[i]
            occ_next[fixed_next[i]] = i


@nb.njit(cache=True, nogil=True)
def close_tables(pos, q_to, occ_now, occ_next):
    """End a step: the scratch tables back to all -1 (only the cells the step wrote)."""
    for i in range(pos.shape[0]):
        if pos[i] >= 0:
            occ_now[pos[i]] = -1
        if q_to[i] >= 0:
            occ_next[q_to[i]] = -1


@nb.njit(cache=True, nogil=True)
def pibt_step(nbr, dist, pos, order, fixed_next, tie, avoid_occupied, occ_now, occ_next, q_to):
    """One PIBT step.

    nbr: (H*W, 5) int64 neighbour table (-1 = wall); dist: (n, H*W) int32 distance rows;
    pos: (n,) int64 current cells (-1 = absent, ignored); order: (m,) int64 agents to plan,
    highest priority first; fixed_next: (n,) int64 announced next cells of agents not planned
    (-1 = none); tie: (n, 5) float64 uniforms for tie-breaking; avoid_occupied: among equally
    short candidates prefer a cell nobody stands on; occ_now, occ_next: (H*W,) int64 scratch
    arrays of -1 (left as -1); q_to: (n,) int64 output, next cell per agent (-1 for agents neither
    planned nor fixed).
    """
    n = pos.shape[0]
    open_tables(pos, fixed_next, occ_now, occ_next, q_to)
    m = order.shape[0]
    st_agent = np.empty(n, np.int64)
    st_ci = np.empty(n, np.int64)
    cand = np.empty((n, 5), np.int64)
    ncand = np.empty(n, np.int64)
    key = np.empty(5, np.float64)
    for k in range(m):
        i0 = order[k]
        if q_to[i0] != -1 or pos[i0] < 0:
            continue
        depth = 0
        # push i0
        st_agent[0] = i0
        st_ci[0] = 0
        _candidates(nbr, dist, pos, tie, avoid_occupied, occ_now, i0, cand, ncand, 0, key)
        depth = 1
        returning = False
        result = False
        while depth > 0:
            d = depth - 1
            i = st_agent[d]
            if returning:
                returning = False
                if result:
                    depth -= 1
                    returning = True
                    continue
            pushed = False
            done = False
            while st_ci[d] < ncand[d]:
                v = cand[d, st_ci[d]]
                st_ci[d] += 1
                if occ_next[v] != -1:
                    continue
                j = occ_now[v]
                if j != -1 and j != i and q_to[j] == pos[i]:
                    continue  # j already moves into our cell: going to v would be a swap
                q_to[i] = v
                occ_next[v] = i
                if j != -1 and j != i and q_to[j] == -1:
                    st_agent[depth] = j
                    st_ci[depth] = 0
                    _candidates(nbr, dist, pos, tie, avoid_occupied, occ_now, j, cand, ncand, depth, key)
                    depth += 1
                    pushed = True
                    break
                done = True
                break
            if pushed:
                continue
            if done:
                depth -= 1
                returning = True
                result = True
                continue
            # no candidate left: stay
            q_to[i] = pos[i]
            occ_next[pos[i]] = i
            depth -= 1
            returning = True
            result = False
    close_tables(pos, q_to, occ_now, occ_next)


@nb.njit(cache=True, nogil=True, inline="always")
def _candidates(nbr, dist, pos, tie, avoid_occupied, occ_now, i, cand, ncand, slot, key):
    c0 = pos[i]
    cnt = 0
    for a in range(5):
        c = nbr[c0, a]
        if c < 0:
            continue
        kv = np.float64(dist[i, c]) + 0.25 * tie[i, a]
        if avoid_occupied and a != 0 and occ_now[c] != -1:
            kv += 0.5
        # insertion sort
        p = cnt
        while p > 0 and key[p - 1] > kv:
            key[p] = key[p - 1]
            cand[slot, p] = cand[slot, p - 1]
            p -= 1
        key[p] = kv
        cand[slot, p] = c
        cnt += 1
    ncand[slot] = cnt


@nb.njit(cache=True, nogil=True)
def pibt_best_of(nbr, dist, pos, order, fixed_next, ties, avoid_occupied, occ_now, occ_next, q_to, scratch):
    """``pibt_step`` once per tie-break sample (ties: (K, n, 5)); keeps in q_to the configuration with
    the least total distance to the goals over the planned agents (``order``). Returns that total."""
    best = -1
    for k in range(ties.shape[0]):
        pibt_step(nbr, dist, pos, order, fixed_next, ties[k], avoid_occupied, occ_now, occ_next, scratch)
        total = 0
        for q in range(order.shape[0]):
            i = order[q]
            total += dist[i, scratch[i]]
        if best < 0 or total < best:
            best = total
            for i in range(pos.shape[0]):
                q_to[i] = scratch[i]
    return best


PRIORITIES = ("aging-distance", "elapsed")


class Pibt:
    """Lifelong PIBT over a fixed set of ``n`` agent slots: keeps the distance rows and priorities.

    ``priority``: ``"elapsed"`` is the paper's lifelong rule, the number of steps since the agent's
    current goal was assigned; ``"aging-distance"`` (default) subtracts the agent's remaining
    distance to its goal, so agents close to completing a task go first while waiting still raises
    an agent's priority by one per step (no agent is starved). Both add a fixed per-agent offset in
    [0, 1) that breaks ties. ``samples``: PIBT is run with that many independent tie-break draws
    and the configuration with the least total remaining distance is kept (every sample is a
    conflict-free PIBT configuration; 1 = plain PIBT).
    """

    def __init__(self, grid, n: int, cache, seed: int = 0, avoid_occupied: bool = True,
                 priority: str = "aging-distance", samples: int = 4):
        if priority not in PRIORITIES:
            raise ValueError(f"priority: must be one of {', '.join(PRIORITIES)}, got {priority!r}")
        if int(samples) < 1:
            raise ValueError(f"samples: must be >= 1, got {samples}")
        self.grid = grid
        self.cache = cache
        self.n = int(n)
        self.nbr = np.ascontiguousarray(grid.neighbors, dtype=np.int64)
        self.dist = np.empty((self.n, grid.size), np.int32)
        self.goals = np.full(self.n, -1, np.int64)
        self.rng = np.random.default_rng([int(seed), streams.PIBT])
        self.offset = self.rng.random(self.n)
        self.assigned_t = np.zeros(self.n, np.int64)  # step at which the current goal was first seen
        self.avoid_occupied = bool(avoid_occupied)
        self.priority = priority
        self.samples = int(samples)
        self._occ_now = np.full(grid.size, -1, np.int64)
        self._occ_next = np.full(grid.size, -1, np.int64)
        self._scratch = np.full(self.n, -1, np.int64)
        self.q_to = np.full(self.n, -1, np.int64)
        self.tables_s = 0.0  # time spent building distance rows (benchmarks)

    def refresh(self, goals: np.ndarray, t: int = 0) -> np.ndarray:
        """Install distance rows for changed goals (seen at step t); returns the agents whose goal changed."""
        import time

        changed = np.flatnonzero(goals != self.goals)
        if len(changed):
            t0 = time.perf_counter()
            for k in changed:
                self.dist[k] = self.cache.field(goals[k])
            self.goals[changed] = goals[changed]
            self.assigned_t[changed] = t
            self.tables_s += time.perf_counter() - t0
        return changed

    def priorities(self, t: int, pos: np.ndarray | None = None) -> np.ndarray:
        p = (t - self.assigned_t) + self.offset
        if self.priority == "aging-distance" and pos is not None:
            known = pos >= 0
            d = self.dist[np.arange(self.n), np.maximum(pos, 0)]
            p = p - np.where(known, d, 0)
        return p

    def order(self, agents: np.ndarray, t: int, pos: np.ndarray | None = None) -> np.ndarray:
        """The given agents, highest priority first."""
        return agents[np.argsort(-self.priorities(t, pos)[agents], kind="stable")]

    def view_inputs(self, view: CloudView) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The cloud controllers' step prologue (``pibt`` and ``reserve-astar``): (pos, goals, planned,
        fixed_next) from the cloud's view, distance rows refreshed for step ``view.t``.

        pos keeps only the agents believed in a cell of their own (-1 for the rest, who are ignored);
        planned: those of them the cloud can answer; the other known agents run their local A*, so
        their next cell is predicted with its shortest-path rule and announced (``fixed_next``).
        """
        pos = np.asarray(view.positions, np.int64)
        goals = np.asarray(view.goals, np.int64)
        known = believed_unique(pos, view.last_seen)
        pos = np.where(known, pos, -1)
        planned = np.asarray(view.answer, bool) & known
        fixed = np.full(self.n, -1, np.int64)
        others = np.flatnonzero(known & ~planned)
        self.refresh(goals, int(view.t))
        if len(others):
            occupied = np.zeros(self.grid.size, bool)
            occupied[pos[known]] = True
            a = shortest_moves(self.nbr, self.dist[others], pos[others], occupied)
            fixed[others] = self.nbr[pos[others], a]
        return pos, goals, planned, fixed

    def step(self, pos: np.ndarray, goals: np.ndarray, planned: np.ndarray, fixed_next: np.ndarray | None = None,
             t: int = 0) -> np.ndarray:
        """Next cell per agent at step t. pos (n,) (-1 unknown), goals (n,), planned (n,) bool;
        fixed_next (n,) announced next cells of agents not planned (-1 none) or None."""
        self.refresh(goals, t)
        pl = np.flatnonzero(planned & (pos >= 0))
        order = self.order(pl, t, pos)
        if fixed_next is None:
            fixed_next = np.full(self.n, -1, np.int64)
        if self.samples == 1:
            tie = self.rng.random((self.n, 5))
            pibt_step(self.nbr, self.dist, pos, order, fixed_next, tie, self.avoid_occupied, self._occ_now,
                      self._occ_next, self.q_to)
        else:
            ties = self.rng.random((self.samples, self.n, 5))
            pibt_best_of(self.nbr, self.dist, pos, order, fixed_next, ties, self.avoid_occupied, self._occ_now,
                         self._occ_next, self.q_to, self._scratch)
        return self.q_to

    def actions(self, pos: np.ndarray, nxt: np.ndarray, agents: np.ndarray) -> np.ndarray:
        """Action index taking pos -> nxt for the given agents (stay where nxt is not a neighbour)."""
        hit = self.nbr[pos[agents]] == nxt[agents][:, None]
        return np.argmax(hit, axis=1).astype(np.int64)
