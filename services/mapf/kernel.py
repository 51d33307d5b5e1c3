"""Execution kernel and safety arbitration, compiled (numba) and vectorized over all agents.

One step, as DESIGN.md fixes it: intent -> kernel sample (stay intent is deterministic) ->
bounce-to-stay for walls / outside -> arbitration (edge swap -> both stay; vertex conflict ->
one uniformly random winner; moves into a cell whose occupant ends up staying are blocked,
resolved to a fixed point: followers move when their leader moves, rotation cycles of
length >= 3 move) -> position update.

All randomness arrives as arrays of uniforms drawn by the caller in a fixed amount per step,
so a seed fixes the whole trajectory whatever the outcomes. ``services/mapf/kernel_reference.py``
applies the same rules one by one in plain Python; tests/test_planner_reference.py holds the two equal.
"""
from __future__ import annotations

import numba as nb
import numpy as np

# Event flags (bit mask per agent per step), recorded on attempted interactions.
EV_WALL, EV_VERTEX, EV_EDGE, EV_BLOCKED, EV_SLIP = 1, 2, 4, 8, 16
EVENT_NAMES = ("wall", "vertex", "edge", "blocked", "slip")
# Why an agent did not move this step (0 = it moved).
WAIT_NONE, WAIT_GOAL, WAIT_INTENT, WAIT_KERNEL, WAIT_WALL, WAIT_VERTEX, WAIT_EDGE, WAIT_BLOCKED = range(8)
WAIT_NAMES = ("moved", "goal", "intent", "kernel", "wall", "vertex", "edge", "blocked")

_SIDES = np.array([[0, 0], [3, 4], [3, 4], [1, 2], [1, 2]], dtype=np.int64)
_BACK = np.array([0, 2, 1, 4, 3], dtype=np.int64)


@nb.njit(cache=True, nogil=True, boundscheck=False)
def kernel_step(pos, intents, goals, u_kernel, u_side, u_prio, nbr, eps_stay, eps_side, eps_back,
                occ, scratch, new_pos, events, wait):
    """Advance every agent one step.

    pos, intents, goals: (N,) int64; u_*: (N,) float64 uniforms in [0, 1);
    nbr: (H*W, 5) neighbour table (-1 = wall/outside); occ: (H*W,) int64 occupancy
    (agent id or -1), updated in place; scratch: (H*W,) int64 of -1; outputs new_pos (N,), events (N,) uint8, wait (N,) uint8.
    """
    # Written for speed with random intents: the sampling pass is select-based (few data-dependent
    # branches) and the later passes walk a compacted list of the agents still moving, in id order,
    # so outcomes are identical to a plain pass over all agents.
    n = pos.shape[0]
    tgt = np.empty(n, np.int64)
    moving = np.zeros(n, np.bool_)
    movers = np.empty(n, np.int64)
    t_side = eps_stay + eps_side
    t_back = t_side + eps_back
    m = 0
    for i in range(n):
        a = intents[i]
        p = pos[i]
        u = u_kernel[i]
        side = _SIDES[a, 1] if u_side[i] >= 0.5 else _SIDES[a, 0]
        r = a
        if u < t_back:
            r = _BACK[a]
        if u < t_side:
            r = side
        if u < eps_stay:
            r = 0
        if a == 0:
            r = 0
        c = nbr[p, r]
        wall = c < 0
        mv = (r != 0) & (not wall)
        ev = np.uint8(16) if r != a else np.uint8(0)  # EV_SLIP: the kernel deviated from the intent
        if wall:
            ev |= np.uint8(1)  # EV_WALL (bounce-to-stay)
        events[i] = ev
        wcode = 0
        if wall:
            wcode = 4  # WAIT_WALL
        if r == 0:
            wcode = 3  # WAIT_KERNEL
        if a == 0:
            wcode = 2 if p != goals[i] else 1  # WAIT_INTENT / WAIT_GOAL
        wait[i] = wcode
        tgt[i] = c if mv else p
        moving[i] = mv
        movers[m] = i
        m += mv

    # Edge swap: i -> cell of j while j -> cell of i. Both stay.
    for q in range(m):
        i = movers[q]
        j = occ[tgt[i]]
        if j >= 0 and j != i and moving[j] and tgt[j] == pos[i]:
            events[i] |= 4
            events[j] |= 4
    k = 0
    for q in range(m):
        i = movers[q]
        if events[i] & 4:
            moving[i] = False
            tgt[i] = pos[i]
            wait[i] = 6  # WAIT_EDGE
        else:
            movers[k] = i
            k += 1
    m = k

    # Vertex conflicts: the contender with the smallest uniform priority wins (a uniform winner;
    # on equal priorities the lower id). scratch is the caller's (H*W,) array of -1.
    for q in range(m):
        i = movers[q]
        c = tgt[i]
        w = scratch[c]
        if w < 0:
            scratch[c] = i
        else:
            events[i] |= 2
            events[w] |= 2
            if u_prio[i] < u_prio[w]:
                scratch[c] = i
    k = 0
    for q in range(m):
        i = movers[q]
        c = tgt[i]
        if scratch[c] != i:
            moving[i] = False
            wait[i] = 5  # WAIT_VERTEX
            tgt[i] = pos[i]
        else:
            movers[k] = i
            k += 1
    for q in range(k):  # every contested or claimed cell has its winner among the survivors
        scratch[tgt[movers[q]]] = -1
    m = k

    # Blocked fixed point over the survivors. Each cell now has at most one incoming mover, so
    # "i waits for the occupant of its target" is a functional graph of paths and cycles.
    # state: 0 unknown, 1 moves, 2 stays, 3 on the current chain.
    state = np.full(n, 2, np.int8)
    for q in range(m):
        state[movers[q]] = 0
    chain = np.empty(n, np.int64)
    for q in range(m):
        i = movers[q]
        if state[i] != 0:
            continue
        kk = 0
        j = i
        outcome = 1
        while True:
            s = state[j]
            if s == 1 or s == 2:
                outcome = s
                break
            if s == 3:
                outcome = 1  # a rotation cycle (length >= 3, swaps are gone) moves, and so does its tail
                break
            state[j] = 3
            chain[kk] = j
            kk += 1
            o = occ[tgt[j]]
            if o < 0:
                outcome = 1
                break
            j = o
        for z in range(kk):
            state[chain[z]] = outcome
    for q in range(m):
        i = movers[q]
        if state[i] == 2:
            moving[i] = False
            tgt[i] = pos[i]
            events[i] |= 8  # EV_BLOCKED
            wait[i] = 7  # WAIT_BLOCKED
        else:
            occ[pos[i]] = -1
    for i in range(n):
        new_pos[i] = tgt[i]
        occ[tgt[i]] = i


@nb.njit(cache=True, nogil=True)
def actions_valid(intents) -> bool:
    for i in range(intents.shape[0]):
        if intents[i] < 0 or intents[i] > 4:
            return False
    return True


@nb.njit(cache=True, nogil=True)
def step_all(pos, intents, goals, u, nbr, eps_stay, eps_side, eps_back, occ, scratch, counts):
    """One environment step on fresh output arrays: :func:`kernel_step` plus the per-step
    bookkeeping (moved / completed flags, event and wait counts), in one compiled call.

    u: (3, N) uniforms (kernel, side, priority); counts: (len(EVENT_NAMES) + len(WAIT_NAMES),)
    int64 running totals, updated in place (events first, then wait causes).
    Returns (new_pos, moved, events, wait, completed, number completed).
    """
    n = pos.shape[0]
    new_pos = np.empty(n, np.int64)
    events = np.empty(n, np.uint8)
    wait = np.empty(n, np.uint8)
    kernel_step(pos, intents, goals, u[0], u[1], u[2], nbr, eps_stay, eps_side, eps_back, occ, scratch,
                new_pos, events, wait)
    moved = np.empty(n, np.bool_)
    completed = np.empty(n, np.bool_)
    nc = 0
    for i in range(n):
        moved[i] = new_pos[i] != pos[i]
        c = new_pos[i] == goals[i]
        completed[i] = c
        nc += c
        ev = events[i]
        for b in range(5):
            counts[b] += (ev >> b) & 1
        counts[5 + wait[i]] += 1
    return new_pos, moved, events, wait, completed, nc


def kernel_outcome_probs(eps_stay: float, eps_side: float, eps_back: float) -> dict[str, float]:
    """Closed form of K_eps for a move intent with all cells free (for tests and docs)."""
    return {"forward": 1.0 - eps_stay - eps_side - eps_back, "stay": eps_stay,
            "side_each": eps_side / 2.0, "back": eps_back}
