"""The learned residual on top of ``hybrid-plan``'s plan (issue 22, item 3): NumPy inference.

For every agent of D (the agents the channel will grant a DL, :class:`BeliefPlan.granted`) a
small network reads a crop of the cloud's belief around the agent and the planner's proposal,
and may keep, change or drop the planned DL action::

    x_i   = crop k x k around i's believed cell, 4 channels:
              obstacle (outside the map = 1), heuristic (d_i(cell) - d_i(own cell), clipped
              to [-3, 3] / 3), other agents' believed cells now, other agents' next cells as
              the planner sees them (expected[.] outside D, the planned cell inside D)
            ++ one-hot(planned action a_i) ++ one-hot(reported intent)
    h     = ReLU(fc2 ReLU(fc1 x_i))
    Δℓ_i  = delta(h)                      (5,)   zero-initialised (weight and bias)
    g_i   = sigmoid(strength(h))          in (0, 1), weight zero-initialised, bias STRENGTH_BIAS
    z_i   = g_i * PLAN_SCALE * one-hot(a_i) + Δℓ_i
    final = argmax of z_i over the allowed actions: legal, not into a cell claimed by an agent
            outside D (its expected move) or by a higher-priority agent of D (its final move),
            not a swap with one (plan_on_belief's mask (6), applied to the final action);
            the intent is always allowed (choosing it means "no DL": the edge does it anyway)
    DL    = sent where final != intent, with the planner's score (BeliefPlan.weights); then a
            sent DL whose cell another agent's final move claims, or a swap with it, is dropped
            (an agent of D that keeps its intent was checked by no higher-priority agent), except
            a planner's own DL, unchanged, that conflicts under the planner's own final moves
            (plan_on_belief sends a few such DLs in dense worlds; they are its output, and
            dropping them would make the untrained residual differ from hybrid-plan)

Why so:

- ``g`` scales the plan's own logit, so the network can weaken the plan until Δℓ overrides it
  (``g -> 0``: the residual decides alone) rather than nudging by a capped amount.
- Zero-initialised ``delta`` and ``strength`` weights give Δℓ = 0 and the same ``g`` for every
  input: ``z``'s argmax is the planned action, which passes the mask (plan_on_belief's mask is
  the same check against a superset of these claims), so the untrained residual is
  ``hybrid-plan`` action for action (tested).
- The DL score is not multiplied by ``g``: D is already the grant (at most C_DL agents), so a
  reordering inside it changes nothing the channel does; an agent whose final action is its
  intent gets score 0 (no DL: nothing to send).
- ``PLAN_SCALE = 4`` with ``g = sigmoid(2) = 0.88`` at initialisation puts ~0.89 of the
  training policy's mass on the planned action: exploration for the policy gradient while the
  deployed argmax is the plan. An MLP, not a conv trunk: the crop is 7 x 7 x 4, a few thousand
  multiply-adds per agent, < 0.1 ms for C_DL agents on one core.

The network's ``.npz`` (format ``cdc-plan-resid/1``) is written by the training stage
(``services/train/plan_resid.py``, torch); this module reads it with NumPy alone.
"""
from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.mapf.conflicts import believed_unique
from services.mapf.controller import CloudView
from services.mapf.pibt import Pibt

from .plan_on_belief import BeliefPlan, claim_conflicts

FORMAT = "cdc-plan-resid/1"
N_ACTIONS = 5
CHANNELS = ("obstacle", "heuristic", "others_now", "others_next")
PLAN_SCALE = 4.0
STRENGTH_BIAS = 2.0
HEURISTIC_CLIP = 3.0


class ResidualCheckpointError(ValueError):
    """A residual checkpoint that cannot be used (one line naming the file and what is wrong)."""


def input_size(crop: int) -> int:
    return len(CHANNELS) * crop * crop + 2 * N_ACTIONS


class ResidualNet:
    """The exported residual network (NumPy). ``forward(x) -> (Δℓ (m, 5), g (m,))``."""

    LAYERS = ("fc1", "fc2", "delta", "strength")

    def __init__(self, path: str | Path):
        self.path = str(path)
        p = Path(path)
        if not p.is_file():
            raise ResidualCheckpointError(f"{p}: residual weights file not found")
        try:
            with np.load(p, allow_pickle=False) as z:
                info = json.loads(str(z["__info__"]))
                arrays = {k: z[k] for k in z.files if k != "__info__"}
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as e:
            raise ResidualCheckpointError(f"{p}: not a readable residual checkpoint (.npz with __info__): "
                                          f"{str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
        if not isinstance(info, dict) or info.get("format") != FORMAT:
            raise ResidualCheckpointError(f"{p}: field '__info__.format' is not {FORMAT!r}")
        cfg = info.get("config") or {}
        try:
            self.crop, self.hidden = int(cfg["crop"]), int(cfg["hidden"])
        except (KeyError, TypeError, ValueError):
            raise ResidualCheckpointError(f"{p}: field '__info__.config' must hold crop and hidden") from None
        self.config, self.meta = cfg, info.get("meta", {})
        shapes = {"fc1": (self.hidden, input_size(self.crop)), "fc2": (self.hidden, self.hidden),
                  "delta": (N_ACTIONS, self.hidden), "strength": (1, self.hidden)}
        self.w, self.b = {}, {}
        for name in self.LAYERS:
            for part, shape in (("weight", shapes[name]), ("bias", shapes[name][:1])):
                key = f"{name}.{part}"
                a = arrays.get(key)
                if a is None or a.shape != shape or not np.isfinite(a).all():
                    raise ResidualCheckpointError(f"{p}: field {key!r} missing, of the wrong shape or non-finite "
                                                  f"(expected {shape})")
                (self.w if part == "weight" else self.b)[name] = np.ascontiguousarray(
                    a.T if part == "weight" else a, np.float32)

    def forward(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = np.maximum(x @ self.w["fc1"] + self.b["fc1"], 0.0)
        h = np.maximum(h @ self.w["fc2"] + self.b["fc2"], 0.0)
        delta = h @ self.w["delta"] + self.b["delta"]
        s = (h @ self.w["strength"] + self.b["strength"])[:, 0]
        return delta, 0.5 * (np.tanh(0.5 * s) + 1.0)


@dataclass
class ResidualStep:
    """The residual's result for one step: the final DL and, for training, what it chose from."""

    actions: np.ndarray  # (N,) int64: the DL action per agent (the intent where no DL is sent)
    send: np.ndarray  # (N,) bool: a DL is sent
    scores: np.ndarray  # (N,) float64: the DL score handed to the channel
    agents: np.ndarray  # (m,) the agents of D, the rows below
    x: np.ndarray  # (m, input_size) float32 network inputs
    plan: np.ndarray  # (m,) the planner's action
    intent: np.ndarray  # (m,) the reported intent
    allowed: np.ndarray  # (m, 5) bool: the actions the mask allows (the intent always)
    chosen: np.ndarray  # (m,) the final action
    logp: np.ndarray  # (m,) log pi(chosen) under the masked softmax of z (sampled in training)


def belief_positions(view: CloudView) -> np.ndarray:
    """The believed cells plan_on_belief plans on (-1 where not believed in a cell of its own)."""
    pos = np.asarray(view.positions, np.int64)
    return np.where(believed_unique(pos, view.last_seen), pos, -1)


def features(pibt: Pibt, pos: np.ndarray, agents: np.ndarray, next_cells: np.ndarray, plan: np.ndarray,
             intent: np.ndarray, crop: int) -> np.ndarray:
    """(len(agents), input_size(crop)) float32: the module doc's x_i. ``next_cells`` (N,): every
    known agent's next cell as the planner sees it (-1 unknown)."""
    grid = pibt.grid
    h, w = grid.height, grid.width
    r = crop // 2
    m = len(agents)
    out = np.zeros((m, input_size(crop)), np.float32)
    if not m:
        return out
    own = pos[agents]
    dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
    rr = (own // w)[:, None, None] + dy
    cc = (own % w)[:, None, None] + dx
    inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
    flat = np.where(inside, rr * w + cc, 0)
    obstacle = ~inside | grid.obstacles.ravel()[flat]
    d = pibt.dist[agents[:, None, None], flat].astype(np.float32) - \
        pibt.dist[agents, own].astype(np.float32)[:, None, None]
    heur = np.where(obstacle, 0.0, np.clip(d, -HEURISTIC_CLIP, HEURISTIC_CLIP) / HEURISTIC_CLIP)
    now = np.zeros(grid.size, np.float32)
    np.add.at(now, pos[pos >= 0], 1.0)
    nxt = np.zeros(grid.size, np.float32)
    np.add.at(nxt, next_cells[next_cells >= 0], 1.0)
    others_now = np.where(inside, now[flat], 0.0)
    others_now[:, r, r] -= 1.0  # not the agent itself
    own_next = next_cells[agents]
    others_next = np.where(inside, nxt[flat], 0.0) - (inside & (flat == own_next[:, None, None]) & (own_next >= 0)
                                                      [:, None, None])
    k2 = crop * crop
    for c, ch in enumerate((obstacle, heur, others_now, others_next)):
        out[:, c * k2:(c + 1) * k2] = ch.reshape(m, k2)
    base = len(CHANNELS) * k2
    rows = np.arange(m)
    out[rows, base + plan] = 1.0
    out[rows, base + N_ACTIONS + np.clip(intent, 0, N_ACTIONS - 1)] = 1.0
    return out


def residual_step(pibt: Pibt, view: CloudView, res: BeliefPlan, net: ResidualNet | None,
                  uniforms: np.ndarray | None = None) -> ResidualStep:
    """The module doc's step on the plan ``res`` of :func:`plan_on_belief` (same view, same
    ``pibt`` after it). ``net`` None: Δℓ = 0, ``g`` = sigmoid(STRENGTH_BIAS) (the untrained
    network). ``uniforms`` (len(D),): sample the final action from the masked softmax of z
    (training); None: the argmax (deployed)."""
    n = len(view.positions)
    pos = belief_positions(view)
    t = int(view.t)
    intents = np.full(n, -1, np.int64) if view.intents is None else np.asarray(view.intents, np.int64)
    dset = res.granted if res.granted is not None else np.zeros(n, bool)
    di = np.flatnonzero(dset)
    actions, send = res.actions.copy(), np.zeros(n, bool)
    crop = net.crop if net is not None else 7
    empty_f = np.zeros((0, input_size(crop)), np.float32)
    if not len(di):
        e = np.zeros(0, np.int64)
        return ResidualStep(actions, send, np.zeros(n), e, empty_f, e, e, np.zeros((0, 5), bool), e, np.zeros(0))
    nbr, expected = pibt.nbr, res.expected
    known = pos >= 0
    plan = res.actions[di]
    intent = intents[di]
    next_cells = np.where(known, expected, -1)
    planned_cells = nbr[pos[di], plan]
    next_cells[di] = np.where(planned_cells >= 0, planned_cells, pos[di])
    x = features(pibt, pos, di, next_cells, plan, intent, crop)
    if net is None:
        delta = np.zeros((len(di), N_ACTIONS), np.float32)
        g = np.full(len(di), 1.0 / (1.0 + np.exp(-STRENGTH_BIAS)), np.float32)
    else:
        delta, g = net.forward(x)
    z = delta.astype(np.float64)
    z[np.arange(len(di)), plan] += PLAN_SCALE * g
    # the mask (6) on the final action, in priority order
    size = nbr.shape[0]
    claims = np.where(known & ~dset, expected, -1)
    count = np.zeros(size, np.int64)
    np.add.at(count, claims[claims >= 0], 1)
    at = np.full(size, -1, np.int64)
    at[pos[known]] = np.flatnonzero(known)
    row_of = {int(a): k for k, a in enumerate(di)}
    allowed = np.zeros((len(di), N_ACTIONS), bool)
    chosen = np.zeros(len(di), np.int64)
    logp = np.zeros(len(di))
    for i in pibt.order(di, t, pos).tolist():
        k = row_of[i]
        p_i = pos[i]
        cells = nbr[p_i]
        legal = cells >= 0
        c = np.where(legal, cells, p_i)
        j = at[c]
        jj = np.maximum(j, 0)
        swap = (j >= 0) & (j != i) & (claims[jj] == p_i) & (c != p_i)
        taken = count[c] - (claims[i] == c) > 0
        ok = legal & ~taken & ~swap
        ok[intent[k]] = True
        allowed[k] = ok
        zk = np.where(ok, z[k], -np.inf)
        lp = zk - zk.max()
        lp = lp - np.log(np.exp(lp).sum())
        if uniforms is None:
            a = int(np.argmax(zk))
        else:
            a = int(min(np.searchsorted(np.cumsum(np.exp(lp)), uniforms[k]), N_ACTIONS - 1))
            while not ok[a]:  # a rounding edge at the top of the cumulative sum
                a -= 1
        chosen[k], logp[k] = a, lp[a]
        cell = expected[i] if a == intent[k] else int(c[a])
        claims[i] = cell
        count[cell] += 1
    send[di] = chosen != intent
    actions[di] = chosen
    # the last check, on everyone's final move: a sent DL into a cell another agent's final move
    # claims, or a swap with it, is dropped (a lower-priority agent of D that keeps its intent is
    # checked by no one above); dropping one makes its agent do its intent, so repeat. The
    # planner's own DLs pass it (plan_on_belief masks to the same fixpoint), so the untrained
    # residual stays hybrid-plan exactly
    final = np.where(known, expected, -1)
    final[di] = np.where(send[di], nbr[pos[di], np.maximum(chosen, 0)], expected[di])
    while send.any():
        si = np.flatnonzero(send)
        bad = si[claim_conflicts(pos, final, si, final, size)]
        if not len(bad):
            break
        send[bad] = False
        final[bad] = expected[bad]
        actions[bad] = intents[bad]
    weights = res.weights if res.weights is not None else res.scores
    scores = np.where(send, weights, 0.0)
    return ResidualStep(actions, send, scores, di, x, plan, intent, allowed, chosen, logp)
