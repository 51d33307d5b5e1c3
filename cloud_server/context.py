"""The fused context per agent (the paper's "Fused context and encoders", (i) and (ii)).

Built from a :class:`~services.mapf.controller.CloudView` only — the positions, report steps and
hidden states that delivered UL packets brought, and the goals the task manager assigned — plus
static knowledge: the map, distance fields, and the radio *model* (the large-scale SNR field of the
map, :class:`services.radio.snr_field.SnrField`, and the FBL formula). Never ground truth.

For each agent the cloud answers (default: ``view.answer`` among the agents whose position it
knows) :meth:`ContextBuilder.build` returns an egocentric ``k x k`` crop (``crop``, odd, default 7)
centred on the agent's believed position (its last reported cell), float32, channels
(:func:`channel_names`):

0. ``obstacle``: 1 on obstacles and outside the map.
1. ``heuristic``: ``(d(x̂) - d(cell)) / (k - 1)`` of the agent's distance field to its goal, the
   normalisation of the FOV's guide channel (0 on obstacles, unreachable cells and outside).
2. ``per``: the UL packet-error map: the FBL loss probability of a UL of the agent's own packet
   size sent from each cell of the crop (1 on obstacles and outside: no link from there). The
   packet size is the real encoded size (``services.radio.messages.ul_bits``) for the agent's FOV
   peers as the cloud believes them (peers among the agents it knows) and the mirror's d_h. The
   loss is ``fbl_loss`` at the cell's large-scale UL SNR on ``ul_rbs`` RBs (default 1), averaged
   over Rayleigh fading when the radio config fades (the cloud cannot know the next step's fading):
   computed once per packet size on a 0.1 dB grid of SNR and interpolated per cell
   (:class:`PerMap`; lazy, ~25 ms per new packet size, :meth:`PerMap.warm` precomputes).
3. ``others_0 .. others_H``: the belief map: expected number of *other* agents in each cell at
   t, t+1, .., t+H (``horizon`` H, default 3).
4. ``self_1 .. self_H``: the agent's own predicted occupancy at t+1 .. t+H (at t it is the centre).

plus (d) the mirrored local logits ``logits`` (A, 5) (unmasked, as the edge computes them) and the
legality ``mask`` (A, 5) at the believed position.

**The rollout** (:meth:`ContextBuilder.rollout`, the belief map's source). The approximation,
decided here: *independent per-agent occupancy distributions driven by one representative
trajectory per agent* (a mean field).

- Every agent whose position the cloud knows is rolled (one per cell: where stale reports put two
  agents in one cell only the most recent is kept, ``believed_unique``; those dropped and those
  never heard of carry no mass — the map's mass is the number rolled).
- An agent last seen ``s = t - last_seen`` steps ago starts from its reported cell and its
  reported hidden state ĥ and is first rolled ``c = min(s, max_catchup)`` steps to reach "now",
  then H steps further. So a stale report gives a broader distribution (its age adds c steps of
  spread); beyond ``max_catchup`` (default 2) the age is clipped, which bounds the cost.
  All agents run on one clock: an agent with catch-up c starts at rollout step ``Kc - c``
  (``Kc`` the largest catch-up this step), so at every step the active agents stand at the same
  time and see each other.
- Per rollout step, each active agent's action distribution is the edge's masked softmax of the
  mirrored logits at its representative state: at its first step the policy head of ĥ (exactly
  the logits the edge acted on at the report), afterwards the mirrored GRU stepped on an
  observation the cloud builds at the representative positions of all rolled agents
  (:class:`~cloud_server.mirror.CloudObserver`). The intent distribution goes through the
  stochastic kernel (``eps`` = stay, side, back; default 0.05/0.05/0 as the world: stay w.p.
  ``eps_stay``, each side ``eps_side/2``, back ``eps_back``, a stay intent deterministic) to a
  realised-move distribution, and that moves the agent's *whole* occupancy distribution, cell by
  cell, with bounce-to-stay where a move hits a wall or leaves the map. The same move
  distribution is used at every cell of an agent's support (the one computed at its
  representative cell): the mean-field simplification, exact for a corridor or open floor and
  for the first step of a fresh report.
- The representative trajectory (which produces the GRU's next observations) follows the most
  probable intent with a noise-free kernel and the product's arbitration
  (``services.mapf.kernel.kernel_step``; vertex contests won by the lower id), so representatives
  never share a cell. Deterministic: no randomness anywhere.
- Agents do not interact in the occupancy (no arbitration on the distributions): where two
  agents' masses overlap a conflict is likely, which is what the event estimator reads. An agent
  that reaches its goal stays (its mask allows only stay; the next goal is not known yet).

- Only agents whose mass can reach an answered agent's crop (anchor within Chebyshev distance
  ``k // 2 + R`` of an answered agent's anchor) are steered by the GRU; the others keep the
  policy of their report (the head of ĥ, no GRU step) through the whole rollout. Their mass and
  their representatives (which the steered agents see) still count; nothing the crops read
  changes, and at r_ch < 1 this skips most of the GRU work.

Each agent's distribution lives in a ``(2R+1)^2`` window around its reported cell,
``R = Kc + H``, so no mass can leave it; the windows (``Rollout.belief``, (H+1, M, 2R+1, 2R+1))
are kept for later consumers (conflict gating reads individual footprints). Cost: one batched
GRU step per rollout step over the steered agents active in it, ``sum_i (c_i + H - 1)`` agent-steps,
plus compiled (numba) propagation, scatter and cropping; ``cdc bench`` numbers are in
``docs/cloud_policy.md``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np
import torch

from services.mapf.conflicts import believed_unique
from services.mapf.controller import CloudView
from services.mapf.fields import FieldCache
from services.mapf.grid import BACK, SIDES, Grid
from services.mapf.kernel import kernel_step
from services.radio.snr_field import SnrField

from .mirror import CloudObserver, Mirror, masked_softmax
from .per_map import PerMap

N_ACTIONS = 5


@dataclass(frozen=True)
class ContextConfig:
    crop: int = 7  # k: crop side (odd)
    horizon: int = 3  # H: belief steps ahead (>= 1)
    max_catchup: int = 2  # steps a stale report is rolled to reach now, at most
    eps: tuple[float, float, float] = (0.05, 0.05, 0.0)  # the kernel's (stay, side, back)
    ul_rbs: int = 1  # RBs the PER map assumes for a UL
    fading: bool | None = None  # average the PER over Rayleigh fading; None: as the radio config

    def validate(self) -> "ContextConfig":
        if not isinstance(self.crop, (int, np.integer)) or self.crop < 1 or self.crop % 2 == 0:
            raise ValueError(f"crop: must be a positive odd integer, got {self.crop!r}")
        if not isinstance(self.horizon, (int, np.integer)) or self.horizon < 1:
            raise ValueError(f"horizon: must be an integer >= 1, got {self.horizon!r}")
        if not isinstance(self.max_catchup, (int, np.integer)) or self.max_catchup < 0:
            raise ValueError(f"max_catchup: must be an integer >= 0, got {self.max_catchup!r}")
        if len(self.eps) != 3 or any(not 0.0 <= float(e) <= 1.0 for e in self.eps) or sum(self.eps) > 1 + 1e-12:
            raise ValueError(f"eps: three probabilities (stay, side, back) summing to at most 1, got {self.eps!r}")
        if not isinstance(self.ul_rbs, (int, np.integer)) or self.ul_rbs < 1:
            raise ValueError(f"ul_rbs: must be a positive integer, got {self.ul_rbs!r}")
        return self


def channel_names(horizon: int = 3) -> tuple[str, ...]:
    return (("obstacle", "heuristic", "per") + tuple(f"others_{t}" for t in range(horizon + 1))
            + tuple(f"self_{t}" for t in range(1, horizon + 1)))


def kernel_matrix(eps_stay: float, eps_side: float, eps_back: float) -> np.ndarray:
    """(5, 5) ``K[a, r]``: probability that intent ``a`` is executed as move ``r`` (before walls)."""
    k = np.zeros((N_ACTIONS, N_ACTIONS))
    k[0, 0] = 1.0
    for a in range(1, N_ACTIONS):
        k[a, a] += 1.0 - eps_stay - eps_side - eps_back
        k[a, 0] += eps_stay
        k[a, SIDES[a, 0]] += eps_side / 2.0
        k[a, SIDES[a, 1]] += eps_side / 2.0
        k[a, BACK[a]] += eps_back
    return k


# ---------------------------------------------------------------------------- PER map
# ---------------------------------------------------------------------------- compiled kernels
_DY = np.array([0, -1, 1, 0, 0], np.int64)
_DX = np.array([0, 0, 0, -1, 1], np.int64)


@nb.njit(cache=True, nogil=True, boundscheck=False)
def _propagate(dist, active, done, q, anchors, nbr, w, big_r, tmp, dy, dx):
    """One kernel step of each active agent's occupancy window (in place). ``done[i]``: steps the
    agent has already been propagated (its support radius); ``q`` (M, 5) realised-move probs."""
    m = dist.shape[0]
    for i in range(m):
        if not active[i]:
            continue
        r = min(done[i], big_r)
        r1 = min(r + 1, big_r)
        for y in range(big_r - r1, big_r + r1 + 1):
            for x in range(big_r - r1, big_r + r1 + 1):
                tmp[y, x] = 0.0
        ar = anchors[i] // w
        ac = anchors[i] - ar * w
        for y in range(big_r - r, big_r + r + 1):
            for x in range(big_r - r, big_r + r + 1):
                pm = dist[i, y, x]
                if pm == 0.0:
                    continue
                cell = (ar - big_r + y) * w + (ac - big_r + x)
                stay = q[i, 0]
                for mv in range(1, 5):
                    qm = q[i, mv]
                    if qm == 0.0:
                        continue
                    if nbr[cell, mv] < 0:
                        stay += qm  # bounce-to-stay: walls and the map's edge
                    else:
                        tmp[y + dy[mv], x + dx[mv]] += pm * qm
                tmp[y, x] += pm * stay
        for y in range(big_r - r1, big_r + r1 + 1):
            for x in range(big_r - r1, big_r + r1 + 1):
                dist[i, y, x] = tmp[y, x]


@nb.njit(cache=True, nogil=True, boundscheck=False)
def _scatter(snaps, anchors, h, w, big_r, out):
    """Sum every agent's windows into global maps ``out`` (T, H*W)."""
    t_len, m = snaps.shape[0], snaps.shape[1]
    size = 2 * big_r + 1
    for i in range(m):
        ar = anchors[i] // w
        ac = anchors[i] - ar * w
        for y in range(size):
            rr = ar - big_r + y
            if rr < 0 or rr >= h:
                continue
            for x in range(size):
                cc = ac - big_r + x
                if cc < 0 or cc >= w:
                    continue
                cell = rr * w + cc
                for t in range(t_len):
                    v = snaps[t, i, y, x]
                    if v != 0.0:
                        out[t, cell] += v


@nb.njit(cache=True, nogil=True, boundscheck=False)
def _crops(rows, gids, anchors, snaps, glob, fields, obstacles, per_table, per_row, k, big_r, h, w, out):
    """Fill ``out`` (A, C, k, k) for rolled rows ``rows`` (global ids ``gids``)."""
    t_len = snaps.shape[0]
    kr = k // 2
    size = 2 * big_r + 1
    scale = 1.0 / max(k - 1, 1)
    c_self = 3 + t_len
    for a in range(rows.shape[0]):
        i = rows[a]
        g = gids[a]
        p = anchors[i]
        ar = p // w
        ac = p - ar * w
        d0 = fields[g, p]
        pr = per_row[i]
        for yy in range(k):
            rr = ar + yy - kr
            wy = big_r + yy - kr
            for xx in range(k):
                cc = ac + xx - kr
                wx = big_r + xx - kr
                if rr < 0 or rr >= h or cc < 0 or cc >= w or obstacles[rr * w + cc]:
                    out[a, 0, yy, xx] = 1.0
                    out[a, 1, yy, xx] = 0.0
                    out[a, 2, yy, xx] = 1.0
                    for t in range(t_len):
                        out[a, 3 + t, yy, xx] = 0.0
                        if t >= 1:
                            out[a, c_self + t - 1, yy, xx] = 0.0
                    continue
                cell = rr * w + cc
                out[a, 0, yy, xx] = 0.0
                d = fields[g, cell]
                if d0 >= 1073741824 or d >= 1073741824:  # UNREACHABLE (2**30)
                    out[a, 1, yy, xx] = 0.0
                else:
                    out[a, 1, yy, xx] = np.float32((d0 - d) * scale)
                out[a, 2, yy, xx] = per_table[pr, cell]
                inwin = wy >= 0 and wy < size and wx >= 0 and wx < size
                for t in range(t_len):
                    s = snaps[t, i, wy, wx] if inwin else np.float32(0.0)
                    o = glob[t, cell] - s
                    out[a, 3 + t, yy, xx] = o if o > 0.0 else np.float32(0.0)
                    if t >= 1:
                        out[a, c_self + t - 1, yy, xx] = s


# ---------------------------------------------------------------------------- results
@dataclass
class Rollout:
    """The belief rollout of every rolled agent (rows follow ``ids``)."""

    t: int
    ids: np.ndarray  # (M,) global ids of the rolled agents (known position, one per cell), slot order
    anchors: np.ndarray  # (M,) flat cell of each agent's last report (the windows' centre)
    age: np.ndarray  # (M,) steps since that report
    catchup: np.ndarray  # (M,) steps rolled to reach t: min(age, max_catchup)
    radius: int  # R: windows are (2R+1)^2 around the anchors
    belief: np.ndarray  # (H+1, M, 2R+1, 2R+1) float32 occupancy at t .. t+H
    logits: np.ndarray  # (M, 5) mirrored local logits at t (head of ĥ for fresh reports, rolled for stale)
    mask: np.ndarray  # (M, 5) legality at the anchor
    peer_counts: np.ndarray  # (M,) believed FOV peers at the anchor (sizes the UL for the PER map)
    steered: np.ndarray  # (M,) bool: GRU-steered (near a focus agent); else its reported policy is held
    gru_agent_steps: int  # GRU agent-steps this rollout ran


@dataclass
class Context:
    """Fused context of the answered agents (rows follow ``agents``)."""

    t: int
    agents: np.ndarray  # (A,) global ids
    x: np.ndarray  # (A, C, k, k) float32 crops, channels ``channels``
    logits: np.ndarray  # (A, 5) float32 mirrored local logits (unmasked)
    mask: np.ndarray  # (A, 5) bool legality at the believed position
    age: np.ndarray  # (A,) steps since each agent's last report
    channels: tuple[str, ...]
    rollout: Rollout

    def tensor(self) -> torch.Tensor:
        """``x`` as a torch tensor (shares memory)."""
        return torch.from_numpy(self.x)


# ---------------------------------------------------------------------------- the builder
class ContextBuilder:
    """Builds :class:`Context` from a :class:`CloudView` (see the module doc for every choice).

    ``field`` is the radio model of the run (``SnrField(grid, radio_config, seed)``: static map
    knowledge, the same the channel uses), ``cache`` the cloud's distance-field cache."""

    def __init__(self, grid: Grid, mirror: Mirror, cache: FieldCache, field: SnrField,
                 config: ContextConfig = ContextConfig()):
        self.config = config.validate()
        self.grid, self.mirror = grid, mirror
        self.observer = CloudObserver(grid, cache, mirror.fov)
        self.per = PerMap(field, mirror.d_h, config.ul_rbs, config.fading, max_peers=mirror.fov ** 2 - 1)
        self.kmat = kernel_matrix(*(float(e) for e in config.eps))
        self.channels = channel_names(config.horizon)
        self._nbr = grid.neighbors
        self._obst = grid.obstacles.ravel().copy()
        self._occ = np.full(grid.size, -1, np.int64)
        self._scratch = np.full(grid.size, -1, np.int64)

    # ------------------------------------------------------------------ rollout
    def rollout(self, view: CloudView, focus: np.ndarray | None = None) -> Rollout:
        """Roll every agent the cloud knows (module doc). ``focus``: global ids whose crops will be
        built (default: all); only agents whose mass can reach a focus agent's crop are steered by
        the GRU, the others keep their reported policy (no GRU step; their mass still counts)."""
        if view.hidden is None:
            raise ValueError("view.hidden: the belief map needs the uploaded hidden states (a recurrent on-board controller)")
        if view.hidden.shape[1] != self.mirror.d_h:
            raise ValueError(f"view.hidden: d_h {view.hidden.shape[1]} does not match the mirror's {self.mirror.d_h}")
        cfg = self.config
        hz = int(cfg.horizon)
        obsr = self.observer
        obsr.refresh(view.goals)
        ids, gp = obsr.rows_for(np.flatnonzero(believed_unique(view.positions, view.last_seen)))
        m = len(ids)
        anchors = np.asarray(view.positions, np.int64)[ids]
        age = np.maximum(int(view.t) - np.asarray(view.last_seen, np.int64)[ids], 0)
        catch = np.minimum(age, int(cfg.max_catchup))
        kc = int(catch.max()) if m else 0
        big_r = kc + hz
        size = 2 * big_r + 1
        k0 = kc - catch
        steer = self._relevant(anchors, ids, focus, int(cfg.crop) // 2 + big_r)
        dist = np.zeros((m, size, size), np.float32)
        dist[:, big_r, big_r] = 1.0
        snaps = np.zeros((hz + 1, m, size, size), np.float32)
        h = np.ascontiguousarray(view.hidden[ids], np.float32)
        logits = self.mirror.head(h) if m else np.zeros((0, N_ACTIONS), np.float32)
        goals = obsr.goals[ids]
        rep = anchors.copy()
        occ, scratch = self._occ, self._scratch
        occ[rep] = np.arange(m)
        u_prio = (ids + 0.5) / max(len(view.positions), 1)  # the lower id wins a vertex contest
        zeros = np.zeros(m)
        tmp = np.zeros((size, size), np.float32)
        logits_t = mask0 = peer_counts = None
        gru_steps = 0
        try:
            for k in range(kc + hz):
                obs = obsr.observe(ids, rep, int(view.t), goal_pad=gp)
                if k == 0:
                    mask0 = obs.mask.copy()
                    peer_counts = np.diff(obs.peer_ptr)
                active = k >= k0
                gru = active & (k > k0) & steer
                if gru.any():
                    lg, _, hn = self.mirror.step(obs.fov[gru], obs.goal_vec[gru], obs.coords[gru], h[gru])
                    h[gru] = hn
                    logits[gru] = lg
                    gru_steps += int(gru.sum())
                if k == kc:
                    logits_t = logits.copy()
                    snaps[0] = dist
                pi = masked_softmax(logits, obs.mask)
                pi[~active] = 0.0
                pi[~active, 0] = 1.0
                q = pi @ self.kmat
                _propagate(dist, active, k - k0, q, anchors, self._nbr, self.grid.width, big_r, tmp, _DY, _DX)
                if k >= kc:
                    snaps[k + 1 - kc] = dist
                intents = np.where(active, np.argmax(pi, axis=1), 0).astype(np.int64)
                new_pos = np.empty(m, np.int64)
                ev = np.empty(m, np.uint8)
                wt = np.empty(m, np.uint8)
                kernel_step(rep, intents, goals, zeros, zeros, u_prio, self._nbr, 0.0, 0.0, 0.0, occ, scratch,
                            new_pos, ev, wt)
                rep = new_pos
        finally:
            occ[rep] = -1
        if logits_t is None:  # no agent known
            logits_t, mask0, peer_counts = logits, np.zeros((0, N_ACTIONS), bool), np.zeros(0, np.int64)
        return Rollout(int(view.t), ids, anchors, age, catch, big_r, snaps, logits_t.astype(np.float32),
                       mask0, peer_counts, steer, gru_steps)

    def _relevant(self, anchors: np.ndarray, ids: np.ndarray, focus: np.ndarray | None, reach: int) -> np.ndarray:
        """(M,) bool: rolled agents within Chebyshev distance ``reach`` of a focus agent's anchor
        (their windows can overlap its crop), from a summed-area table of the focus anchors."""
        m = len(ids)
        if focus is None:
            return np.ones(m, bool)
        fa = anchors[np.isin(ids, np.asarray(focus, np.int64))]
        if not len(fa):
            return np.zeros(m, bool)
        h, w = self.grid.height, self.grid.width
        cnt = np.zeros((h + 1, w + 1), np.int64)
        np.add.at(cnt, (fa // w + 1, fa % w + 1), 1)
        sat = cnt.cumsum(0).cumsum(1)
        r, c = anchors // w, anchors % w
        r0, r1 = np.clip(r - reach, 0, h), np.clip(r + reach + 1, 0, h)
        c0, c1 = np.clip(c - reach, 0, w), np.clip(c + reach + 1, 0, w)
        return (sat[r1, c1] - sat[r0, c1] - sat[r1, c0] + sat[r0, c0]) > 0

    # ------------------------------------------------------------------ crops
    def build(self, view: CloudView, agents: np.ndarray | None = None) -> Context:
        """The fused context of ``agents`` (global ids; default ``view.answer``). Agents whose
        position the cloud does not know (never reported, or contradicted by a newer report of
        another agent in their cell) are left out: ``Context.agents`` lists the rows."""
        want = np.flatnonzero(view.answer) if agents is None else np.unique(np.asarray(agents, np.int64))
        ro = self.rollout(view, want)
        row_of = np.full(len(view.positions), -1, np.int64)
        row_of[ro.ids] = np.arange(len(ro.ids))
        want = want[(want >= 0) & (want < len(row_of))]
        rows = row_of[want]
        keep = rows >= 0
        want, rows = want[keep], rows[keep]
        k = int(self.config.crop)
        g = self.grid
        per_row = self.per.ensure(ro.peer_counts[rows])
        per_of = np.zeros(len(ro.ids), np.int64)
        per_of[rows] = per_row
        glob = np.zeros((ro.belief.shape[0], g.size), np.float32)
        _scatter(ro.belief, ro.anchors, g.height, g.width, ro.radius, glob)
        x = np.empty((len(rows), len(self.channels), k, k), np.float32)
        _crops(rows, want, ro.anchors, ro.belief, glob, self.observer.fields, self._obst, self.per.table, per_of,
               k, ro.radius, g.height, g.width, x)
        return Context(ro.t, want, x, ro.logits[rows], ro.mask[rows], ro.age[rows], self.channels, ro)
