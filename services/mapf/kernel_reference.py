"""The execution kernel and the arbitration in plain Python, DESIGN.md's rules one by one.

The reference for the compiled :func:`services.mapf.kernel.kernel_step`: for the same inputs and the
same uniforms it gives the same new positions, event flags and wait causes
(``tests/test_planner_reference.py`` checks it on random instances). The compiled kernel is
written for speed (one select-based sampling pass, compacted mover lists, a functional-graph walk
for the blocked rule); this one follows the rules in the order DESIGN.md gives them:

1. intent -> kernel sample: a stay intent stays; a move intent stays with probability eps_stay,
   slips to a side (which one: ``u_side``) with eps_side, goes back with eps_back, else as intended;
2. bounce-to-stay: a move into a wall or off the map stays;
3. edge swap: two movers trading cells both stay;
4. vertex conflict: of the movers entering one cell, the one with the smallest ``u_prio`` wins
   (a uniformly random winner; equal priorities: the lower id), the others stay;
5. blocked by staying, to a fixed point: a mover whose target cell holds an agent that stays,
   stays too, until nothing changes (so a chain follows its leader, and a rotation cycle of length
   >= 3, where every occupant moves on, moves);
6. position update.

Events (bit flags, recorded on the attempted interaction): slip (the kernel deviated from the
intent), wall, edge, vertex (every contender of a contested cell), blocked. The wait cause of an
agent that did not move is the first rule that stopped it.
"""
from __future__ import annotations

import numpy as np

from .grid import BACK, SIDES, STAY
from .kernel import (EV_BLOCKED, EV_EDGE, EV_SLIP, EV_VERTEX, EV_WALL, WAIT_BLOCKED, WAIT_EDGE, WAIT_GOAL,
                     WAIT_INTENT, WAIT_KERNEL, WAIT_NONE, WAIT_VERTEX, WAIT_WALL)


def realised_action(intent: int, u_kernel: float, u_side: float, eps_stay: float, eps_side: float,
                    eps_back: float) -> int:
    """Rule 1, the kernel K_eps: the action the agent actually takes."""
    if intent == STAY:
        return STAY  # a stay intent is deterministic
    if u_kernel < eps_stay:
        return STAY
    if u_kernel < eps_stay + eps_side:
        return int(SIDES[intent, 1] if u_side >= 0.5 else SIDES[intent, 0])
    if u_kernel < eps_stay + eps_side + eps_back:
        return int(BACK[intent])
    return intent


def kernel_step(pos, intents, goals, u_kernel, u_side, u_prio, nbr, eps_stay: float, eps_side: float,
                eps_back: float) -> tuple[list[int], list[int], list[int]]:
    """One step for every agent; arguments as :func:`services.mapf.kernel.kernel_step` (no
    occupancy or scratch arrays). Returns (new positions, event flags, wait causes) as lists."""
    n = len(pos)
    pos = [int(c) for c in pos]
    nbr = np.asarray(nbr).tolist()
    events = [0] * n
    wait = [WAIT_NONE] * n
    target = list(pos)  # the cell each agent tries to enter (its own: it stays)

    # 1-2: the kernel sample, then bounce-to-stay
    for i in range(n):
        a = int(intents[i])
        r = realised_action(a, u_kernel[i], u_side[i], eps_stay, eps_side, eps_back)
        if r != a:
            events[i] |= EV_SLIP
        if a == STAY:
            wait[i] = WAIT_GOAL if pos[i] == goals[i] else WAIT_INTENT
        elif r == STAY:
            wait[i] = WAIT_KERNEL
        elif nbr[pos[i]][r] < 0:
            events[i] |= EV_WALL
            wait[i] = WAIT_WALL
        else:
            target[i] = int(nbr[pos[i]][r])
    movers = {i for i in range(n) if target[i] != pos[i]}
    standing_on = {pos[i]: i for i in range(n)}

    def stay(i: int, cause: int) -> None:
        movers.discard(i)
        target[i] = pos[i]
        wait[i] = cause

    # 3: edge swaps, all detected at once, then both agents of each stay
    swapping = {i for i in movers
                if standing_on.get(target[i]) in movers and target[standing_on[target[i]]] == pos[i]}
    for i in swapping:
        events[i] |= EV_EDGE
        stay(i, WAIT_EDGE)

    # 4: vertex conflicts among the remaining movers
    entering: dict[int, list[int]] = {}
    for i in sorted(movers):
        entering.setdefault(target[i], []).append(i)
    for contenders in entering.values():
        if len(contenders) < 2:
            continue
        winner = min(contenders, key=lambda i: (u_prio[i], i))
        for i in contenders:
            events[i] |= EV_VERTEX
            if i != winner:
                stay(i, WAIT_VERTEX)

    # 5: blocked by an agent that stays, to a fixed point
    changed = True
    while changed:
        changed = False
        for i in sorted(movers):
            occupant = standing_on.get(target[i])
            if occupant is not None and occupant not in movers:
                events[i] |= EV_BLOCKED
                stay(i, WAIT_BLOCKED)
                changed = True

    # 6: position update
    return target, events, wait
