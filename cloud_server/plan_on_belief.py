"""``hybrid-plan``'s step: plan on the belief, send a DL only where the plan disagrees with the intent.

A pure function of what reached the cloud (:class:`~services.mapf.controller.CloudView` under
``ul_content="intents"``), the distance rows and the radio model; ``batch`` and ``service`` mode
call the same :func:`plan_on_belief`. The step, as it reads::

    expected[i] = the cell i moves to if no DL reaches it:
                  its reported pre-sampled intent, else the shortest-path prediction      (1)
    C = the DL candidates: agents the cloud may answer whose intent arrived
    q = PIBT over C at their believed cells, every other known agent a moving
        obstacle at expected[.]                                                         (2)
    score[i] = p_DL[i] * (1 + risk[i] + |d_i(expected[i]) - d_i(q[i])|)  where q[i] != expected[i]
               0 elsewhere (a DL equal to the intent changes nothing)                   (3)
    score[i] += lam(density around i) * sum of score[j], j a candidate within
                CLUSTER_RADIUS of i (Chebyshev)                                         (3b)
    D = the top C_DL candidates by score (the channel's own grant rule)                 (4)
    q = PIBT over D only, everyone else (C \\ D included) at expected[.]                (5)
    mask: drop the DL of i in D when q[i] is a cell another agent's expected move or a
          higher-priority planned move claims, or a swap with one; a dropped DL's agent
          does its intent, a claim too: repeat until no sent DL meets a claim           (6)

Why each part:

(1) An edge without a DL executes exactly its pre-sampled intent (same keyed uniforms,
    ``edge_agent.core.local_intents``), so for a reported agent ``expected`` is not a guess. An
    agent whose intent did not arrive (stale, or never heard this step) is predicted with the
    shortest-path rule, a stand-in for the mirror's most probable move that costs no network.
(2)/(5) Two passes: which agents get a DL is known only after the plan (scores), and an agent
    that gets none does its intent, which the first pass may have planned around differently.
    The second pass plans the DL set alone against everyone's known next cells.
(3) ``risk``: the rule-based event estimate, 1 when the agent's intent is in a vertex or swap
    conflict with another agent's expected move (the events the env resolves by blocking), else
    0. ``p_DL``: the cloud's predicted DL success at the believed cell (``PerMap``, link "dl").
(3b) Where the fleet is dense, a DL to one agent boxed in by agents that do their intents can
    rarely move it: PIBT can push a neighbour only if the neighbour is planned too. So in dense
    regions the DLs go to clusters: a candidate's score gains its neighbourhood's scores, by
    ``lam = clip((rho - DENSITY_LO) / (DENSITY_HI - DENSITY_LO), 0, 1)`` with ``rho`` the known
    agents per free cell in its (2 CLUSTER_RADIUS + 1)^2 window; where the fleet is sparse
    (``rho <= DENSITY_LO``) the score is (3) alone. Measured (batch, 128 steps, 2 seeds): without
    it TNCT *fell* from r_ch 0.5 to 1 on random-32-32-20 at N = 256 (395 -> 291: at r_ch 1 the
    top C_DL were scattered over the map, and 2,050 of their 7,276 DLs stopped an agent whose
    intent moved); with it 418 -> 420, and maze-32-32-4 at N = 256, r_ch 1 went 92 -> 180
    (docs/cloud_policy.md, "Clustered DLs").
(4) The C_DL DL RBs bind (``radio.dl_budget``): the cloud hands the channel these scores and the
    channel grants the top C_DL (``allocates``); the cloud ranks with the same rule
    (``services.radio.grant.grant``), so D is what the channel will grant.
(6) PIBT never plans two planned agents into one cell or a swap, and reserves fixed agents'
    cells first; but an agent with no candidate left stays, possibly in a claimed cell. Such a
    DL is not sent (the agent does its intent), so a DL never directs an agent into a claim.
    The masked agent's intent is a new claim, which a DL kept earlier may collide with: the
    mask repeats until no kept DL collides with any claim (a fixpoint).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.mapf.conflicts import believed_unique, shortest_moves
from services.mapf.controller import CloudView
from services.mapf.pibt import Pibt
from services.radio.grant import grant

RISK_WEIGHT = 1.0
CLUSTER_RADIUS = 2  # (3b): the neighbourhood window is 5 x 5
DENSITY_LO, DENSITY_HI = 0.15, 0.30  # (3b): agents per free cell where clustering starts / is full


@dataclass
class BeliefPlan:
    """One step's result. Arrays are (N,)."""

    actions: np.ndarray  # int64: the DL action per agent (the intent where no DL is meant)
    send: np.ndarray  # bool: a DL is meant for the agent (in D, not masked)
    scores: np.ndarray  # float64: the DL score handed to the channel (0: no DL meant)
    expected: np.ndarray  # int64: the cell each known agent moves to without a DL (-1 unknown)
    candidates: np.ndarray  # bool: C
    masked: np.ndarray  # bool: in D, dropped by the action mask (6)
    granted: np.ndarray | None = None  # bool: D, the agents the channel will grant a DL (4)
    weights: np.ndarray | None = None  # float64: the score (3) before the mask (0 outside the candidates)


def expected_next(pibt: Pibt, pos: np.ndarray, known: np.ndarray, intents: np.ndarray) -> np.ndarray:
    """(1): the next cell of every known agent when no DL reaches it (-1 for unknown agents)."""
    nbr = pibt.nbr
    out = np.full(len(pos), -1, np.int64)
    has = known & (intents >= 0)
    idx = np.flatnonzero(has)
    if len(idx):
        c = nbr[pos[idx], intents[idx]]
        out[idx] = np.where(c >= 0, c, pos[idx])  # an illegal intent is a stay (select masks it anyway)
    rest = np.flatnonzero(known & ~has)
    if len(rest):
        occupied = np.zeros(nbr.shape[0], bool)
        occupied[pos[known]] = True
        out[rest] = nbr[pos[rest], shortest_moves(nbr, pibt.dist[rest], pos[rest], occupied)]
    return out


def claim_conflicts(pos: np.ndarray, nxt: np.ndarray, agents: np.ndarray, claims: np.ndarray,
                    size: int) -> np.ndarray:
    """(len(agents),) bool: agent ``agents[k]`` moving to ``nxt[agents[k]]`` collides with another
    agent's next cell in ``claims`` (N,) (-1: no claim): the same cell, or a swap of cells.
    ``size``: the number of cells."""
    count = np.zeros(size, np.int64)
    has = claims >= 0
    np.add.at(count, claims[has], 1)
    own = nxt[agents]
    same = count[own] - (claims[agents] == own)  # claims of others on my next cell
    at = np.full(size, -1, np.int64)
    at[pos[pos >= 0]] = np.flatnonzero(pos >= 0)
    j = at[own]  # who stands on my next cell now
    swap = (j >= 0) & (j != agents) & (claims[np.maximum(j, 0)] == pos[agents]) & (own != pos[agents])
    return (same > 0) | swap


def _window_sums(values: np.ndarray, height: int, width: int, cells: np.ndarray, radius: int) -> np.ndarray:
    """Sum of ``values`` (one per map cell) over the (2 radius + 1)^2 window around each of ``cells``
    (clipped at the map's border), by a summed-area table."""
    sat = np.zeros((height + 1, width + 1))
    sat[1:, 1:] = values.reshape(height, width).cumsum(0).cumsum(1)
    r, c = np.divmod(cells, width)
    r0, r1 = np.clip(r - radius, 0, height), np.clip(r + radius + 1, 0, height)
    c0, c1 = np.clip(c - radius, 0, width), np.clip(c + radius + 1, 0, width)
    return sat[r1, c1] - sat[r0, c1] - sat[r1, c0] + sat[r0, c0]


def cluster_scores(obstacles: np.ndarray, pos: np.ndarray, known: np.ndarray, agents: np.ndarray,
                   w: np.ndarray, radius: int = CLUSTER_RADIUS, lo: float = DENSITY_LO,
                   hi: float = DENSITY_HI) -> np.ndarray:
    """(3b): ``w`` (N,) with each of ``agents``' positive scores raised by ``lam`` times the scores of
    the other ``agents`` in its window; ``lam`` from the known agents' density there. A copy."""
    out = np.asarray(w, np.float64).copy()
    if not len(agents):
        return out
    h, wd = obstacles.shape
    at = pos[agents]
    occupied = np.zeros(h * wd)
    occupied[pos[known]] = 1.0
    free = _window_sums((~obstacles).ravel().astype(np.float64), h, wd, at, radius)
    rho = _window_sums(occupied, h, wd, at, radius) / np.maximum(free, 1.0)
    lam = np.clip((rho - lo) / (hi - lo), 0.0, 1.0)
    score_at = np.zeros(h * wd)
    np.add.at(score_at, at, out[agents])
    others = _window_sums(score_at, h, wd, at, radius) - out[agents]
    out[agents] = np.where(out[agents] > 0, out[agents] + lam * others, 0.0)
    return out


def plan_on_belief(pibt: Pibt, view: CloudView, c_dl: int, p_dl: np.ndarray,
                   risk_weight: float = RISK_WEIGHT, cluster: bool = True) -> BeliefPlan:
    """The step of the module doc. ``pibt``: the cloud's PIBT core (its distance rows, priorities
    and seeded tie-breaks); ``c_dl``: the DL budget C_DL; ``p_dl`` (N,) predicted DL success;
    ``cluster`` False: the score is (3) alone (``hybrid-plan-scatter``, the ablation of (3b))."""
    n = len(view.positions)
    pos = np.asarray(view.positions, np.int64)
    goals = np.asarray(view.goals, np.int64)
    t = int(view.t)
    intents = np.full(n, -1, np.int64) if view.intents is None else np.asarray(view.intents, np.int64)
    known = believed_unique(pos, view.last_seen)
    pos = np.where(known, pos, -1)
    pibt.refresh(goals, t)
    size = pibt.nbr.shape[0]
    expected = expected_next(pibt, pos, known, intents)
    cand = np.asarray(view.answer, bool) & known & (intents >= 0)
    actions = np.where(cand, np.maximum(intents, 0), 0).astype(np.int64)
    empty = np.zeros(n, bool)
    if not cand.any():
        return BeliefPlan(actions, empty, np.zeros(n), expected, cand, empty.copy(), empty.copy(), np.zeros(n))

    # (2) every candidate planned, everyone else fixed at its expected cell
    q = pibt.step(pos, goals, cand, np.where(known & ~cand, expected, -1), t).copy()
    ci = np.flatnonzero(cand)
    rows = np.arange(n)
    # (3) the score: disagreement x (1 + risk + distance change) x p_DL
    disagree = np.zeros(n, bool)
    disagree[ci] = q[ci] != expected[ci]
    risk = np.zeros(n)
    risk[ci] = claim_conflicts(pos, expected, ci, np.where(known, expected, -1), size)
    gain = np.abs(pibt.dist[rows[ci], expected[ci]].astype(np.float64) - pibt.dist[rows[ci], q[ci]])
    w = np.zeros(n)
    w[ci] = np.where(disagree[ci], (1.0 + risk_weight * risk[ci] + gain) * np.asarray(p_dl, np.float64)[ci], 0.0)
    if cluster:  # (3b)
        w = cluster_scores(pibt.grid.obstacles, pos, known, ci, w)
    # (4) D: the channel's grant rule on these scores, 1 RB per DL
    dset = grant(w, cand, np.ones(n, np.int64), int(c_dl), int(c_dl), positive_only=True).granted
    if not dset.any():
        return BeliefPlan(actions, empty, np.zeros(n), expected, cand, empty.copy(), dset, w)
    # (5) D alone against everyone's expected move
    fixed = np.where(known & ~dset, expected, -1)
    q = pibt.step(pos, goals, dset, fixed, t)
    di = np.flatnonzero(dset)
    # (6) the action mask: claims of the fixed agents, and of the higher-priority agents of D
    masked = np.zeros(n, bool)
    claims = fixed.copy()
    claims[di] = q[di]
    if claim_conflicts(pos, q, di, claims, size).any():  # rare (a PIBT stay in a claimed cell): in priority order
        claims = fixed.copy()
        for i in pibt.order(di, t, pos).tolist():  # at most C_DL agents
            masked[i] = bool(claim_conflicts(pos, q, np.array([i]), claims, size)[0])
            claims[i] = expected[i] if masked[i] else q[i]  # a masked agent does its intent
        # A masked agent's intent can claim the cell (or the swap) of a higher-priority DL that was
        # kept before it was masked: mask to a fixpoint (the masked set only grows, so it ends).
        while True:
            live = di[~masked[di]]
            bad = claim_conflicts(pos, q, live, claims, size)
            if not bad.any():
                break
            masked[live[bad]] = True
            claims[live[bad]] = expected[live[bad]]
    send = dset & ~masked & (q != expected)
    hit = pibt.nbr[pos[di]] == q[di][:, None]
    planned_action = np.argmax(hit, axis=1)
    actions[di] = np.where(send[di], planned_action, actions[di])
    scores = np.where(send, w, 0.0)
    return BeliefPlan(actions, send, scores, expected, cand, masked, dset, w)
