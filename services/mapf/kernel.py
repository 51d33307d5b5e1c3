"""Execution kernel and safety arbitration, compiled (numba) and vectorized over all agents.

One step, as DESIGN.md fixes it: intent -> kernel sample (stay intent is deterministic) ->
bounce-to-stay for walls / outside -> arbitration (edge swap -> both stay; vertex conflict ->
one uniformly random winner; moves into a cell whose occupant ends up staying are blocked,
resolved to a fixed point: followers move when their leader moves, rotation cycles of
length >= 3 move) -> position update.

All randomness arrives as arrays of uniforms drawn by the caller in a fixed amount per step,
so a seed fixes the whole trajectory whatever the outcomes.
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


@nb.njit(cache=True, nogil=True)
def kernel_step(pos, intents, goals, u_kernel, u_side, u_prio, nbr, eps_stay, eps_side, eps_back,
                occ, scratch, new_pos, events, wait):
    """Advance every agent one step.

    pos, intents, goals: (N,) int64; u_*: (N,) float64 uniforms in [0, 1);
    nbr: (H*W, 5) neighbour table (-1 = wall/outside); occ: (H*W,) int64 occupancy
    (agent id or -1), updated in place; scratch: (H*W,) int64 of -1; outputs new_pos (N,), events (N,) uint8, wait (N,) uint8.
    """
    n = pos.shape[0]
    tgt = np.empty(n, np.int64)
    moving = np.zeros(n, np.bool_)
    for i in range(n):
        events[i] = 0
        wait[i] = 0
        a = intents[i]
        if a == 0:
            tgt[i] = pos[i]
            wait[i] = 2 if pos[i] != goals[i] else 1  # WAIT_INTENT / WAIT_GOAL
            continue
        u = u_kernel[i]
        r = a
        if u < eps_stay:
            r = 0
        elif u < eps_stay + eps_side:
            r = _SIDES[a, 1] if u_side[i] >= 0.5 else _SIDES[a, 0]
        elif u < eps_stay + eps_side + eps_back:
            r = _BACK[a]
        if r != a:
            events[i] |= 16  # EV_SLIP
        if r == 0:
            tgt[i] = pos[i]
            wait[i] = 3  # WAIT_KERNEL
            continue
        c = nbr[pos[i], r]
        if c < 0:
            tgt[i] = pos[i]
            events[i] |= 1  # EV_WALL
            wait[i] = 4  # WAIT_WALL (bounce-to-stay)
            continue
        tgt[i] = c
        moving[i] = True

    # Edge swap: i -> cell of j while j -> cell of i. Both stay.
    for i in range(n):
        if moving[i]:
            j = occ[tgt[i]]
            if j >= 0 and j != i and moving[j] and tgt[j] == pos[i]:
                events[i] |= 4
                events[j] |= 4
    for i in range(n):
        if moving[i] and (events[i] & 4):
            moving[i] = False
            tgt[i] = pos[i]
            wait[i] = 6  # WAIT_EDGE

    # Vertex conflicts: the contender with the smallest uniform priority wins (uniform winner).
    # scratch is an (H*W,) array of -1 owned by the caller; only touched cells are reset.
    for i in range(n):
        if moving[i]:
            c = tgt[i]
            w = scratch[c]
            if w < 0:
                scratch[c] = i
            else:
                events[i] |= 2
                events[w] |= 2
                if u_prio[i] < u_prio[w]:
                    scratch[c] = i
    for i in range(n):
        if moving[i] and (events[i] & 2):
            if scratch[tgt[i]] != i:
                moving[i] = False
                wait[i] = 5  # WAIT_VERTEX
    for i in range(n):
        if events[i] & 2 or moving[i]:
            scratch[tgt[i]] = -1
    for i in range(n):
        if not moving[i]:
            tgt[i] = pos[i]

    # Blocked fixed point. After the vertex pass each cell has at most one incoming mover, so
    # "i waits for the occupant of its target" is a functional graph of paths and cycles.
    # state: 0 unknown, 1 moves, 2 stays, 3 on the current chain.
    state = np.zeros(n, np.int8)
    for i in range(n):
        if not moving[i]:
            state[i] = 2
    chain = np.empty(n, np.int64)
    for i in range(n):
        if state[i] != 0:
            continue
        k = 0
        j = i
        outcome = 1
        while True:
            if state[j] == 1 or state[j] == 2:
                outcome = state[j]
                break
            if state[j] == 3:
                outcome = 1  # a rotation cycle (length >= 3, swaps are gone) moves, and so does its tail
                break
            state[j] = 3
            chain[k] = j
            k += 1
            o = occ[tgt[j]]
            if o < 0:
                outcome = 1
                break
            j = o
        for q in range(k):
            state[chain[q]] = outcome
    for i in range(n):
        if moving[i] and state[i] == 2:
            moving[i] = False
            tgt[i] = pos[i]
            events[i] |= 8
            wait[i] = 7  # WAIT_BLOCKED

    for i in range(n):
        if moving[i]:
            occ[pos[i]] = -1
    for i in range(n):
        new_pos[i] = tgt[i]
        occ[tgt[i]] = i


def kernel_outcome_probs(eps_stay: float, eps_side: float, eps_back: float) -> dict[str, float]:
    """Closed form of K_eps for a move intent with all cells free (for tests and docs)."""
    return {"forward": 1.0 - eps_stay - eps_side - eps_back, "stay": eps_stay,
            "side_each": eps_side / 2.0, "back": eps_back}
