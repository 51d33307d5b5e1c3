"""Event-aware downlink allocation and conflict gating (the paper's "Downlink allocation" and
"Conflict gating"; issue 13, part 5). Pure components: scores in, grants out (NumPy; the gating's
inner loop is compiled with numba, as the context's kernels are).

**Score** (:func:`dl_scores`), per agent i:
``s_i = φ(κ_i) · p_DL_i · (Σ_e ω_e ρ_{i,e} σ_{i,e}) · ΔD_i`` with

- ``ΔD_i = KL(softmax(masked ℓ_i) ‖ softmax(masked (ℓ_i + Δℓ_i)))`` (:func:`refinement_kl`): the
  local distribution against the refined one, both the edge's masked softmax over legal actions
  (illegal actions carry no mass in either, so they do not count). Exactly 0 when the residual is
  zero, or constant over the legal actions (values below ``KL_ROUNDOFF`` = 1e-12 are float round-off
  and are set to 0): such an agent's DL would change nothing, its score is 0.
- ``ω`` (:data:`DEFAULT_OMEGA`, order ``EVENTS`` = vertex, edge, wall, wait) = (1, 1, 0.25, 0.25):
  conflicts between agents weigh four times a wall bounce or a wait, as the paper suggests
  ("vertex and edge conflicts can be given higher weights than wall hits or waits"); a wall hit or
  a wait costs one step, a conflict costs both parties and may chain.
- ``ρ`` (risk head), ``σ`` (relief head) in [0, 1] (sigmoid outputs; anything else is refused),
  ``p_DL`` in [0, 1] the predicted DL success probability.
- ``φ``: **priority down-weighting** ``φ(κ) = 1 / (1 + q)``, ``q = (N - 1 - κ) / (N - 1)`` the
  agent's priority fraction (1 for the highest priority κ = 0, 0 for the lowest κ = N - 1): the
  highest-priority agent's score is halved, the lowest's kept. The paper calls φ "decreasing" in κ
  while also numbering higher priority with smaller κ (κ_j < κ_i) and stating the intent, "lower-
  priority agents are more likely to receive downlink refinements"; the intent decides: φ
  decreases with *priority*. Rationale: higher-priority agents already have right of way (the
  others treat their footprints as obstacles), so refinements matter most further down.
  ``kappa=None``: φ = 1.

**Grant rule** (:func:`services.radio.grant.grant`: one copy, the channel enforces the same rule
with the cloud's scores): candidates are the agents whose UL was
delivered this step (``eligible``); they are ranked by key descending, ties by agent id ascending
(a stable sort), NaN keys last; walking the ranking, an agent is granted when fewer than ``C_DL``
are granted and its ``m_i`` RBs still fit the budget; one that does not fit is skipped and the walk
goes on (a later, smaller DL may still fit). So neither ``C_DL`` nor the RB budget is ever exceeded,
and the result is a deterministic function of the inputs. Zero-score agents stay candidates but
rank after every positive one (``positive_only=True`` drops them: their DL would change nothing).

**Allocators** (:data:`DL_ALLOCATORS`): :class:`ScoreDl` (the paper's score) and :class:`SnrDl`
(rank by ``p_DL`` alone: for equal message sizes that is the SNR ranking), one signature
``allocate(inputs: DlInputs, c_dl, rb_budget) -> DlGrant``, so a controller selects by name.

**Priorities** (:class:`Priorities`): every ``period`` steps (the paper's H; the first call always)
a total order is drawn by sampling without replacement with probability proportional to each
agent's weight — a Plackett–Luce draw, done exactly by sorting ``E_i / w_i`` ascending with
``E_i ~ Exp(1)`` (N draws per resample whatever the weights, from one seeded generator). The
weight is the event score ``Σ_e ω_e ρ σ`` (eq. 7), not the DL score, which contains φ(κ) itself.
Agents with weight 0 come after all positive ones, by id. κ_i is the agent's place in the order
(0 = highest priority: the most urgent agent most likely first). A total order restricted to a
conflict cluster is a consistent order in the cluster, so no per-cluster step is needed.

**Conflict gating** (:func:`gate_crops`): in agent i's fused crop, the predicted footprint of each
higher-priority agent j (κ_j < κ_i) — the cells where j's belief window
(``Rollout.belief[:, j]``, t .. t+H) exceeds ``tau`` at any step (default 0.1, which leaves out the
kernel's ε-slip fringe) — becomes a hard obstacle: those crop cells are set exactly as the context
sets obstacle cells (obstacle 1, heuristic 0, per 1, others 0, self 0). Agent i's own cell (the
crop centre) is never gated: it stands there. Lower-priority agents' footprints are ignored: their
mass is subtracted from the ``others_t`` channels (``ignore_lower=True``; clipped at 0). Agents
without a rank (``kappa`` < 0) are left as they are in the belief.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba as nb
import numpy as np

from services.radio.grant import DlGrant, grant

from .events import EVENTS

if TYPE_CHECKING:  # context imports torch; gating needs only its arrays
    from .context import Rollout

DEFAULT_OMEGA = (1.0, 1.0, 0.25, 0.25)  # vertex, edge, wall, wait
KL_ROUNDOFF = 1e-12  # ΔD below this is float round-off (e.g. a residual constant over the legal actions): 0


# ---------------------------------------------------------------------------- score parts
def _log_softmax_masked(z: np.ndarray, mask: np.ndarray) -> np.ndarray:
    z = np.where(mask, np.asarray(z, np.float64), -np.inf)
    z = z - z.max(axis=1, keepdims=True)
    return z - np.log(np.exp(z).sum(axis=1, keepdims=True))


def refinement_kl(local: np.ndarray, residual: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """ΔD (N,): ``KL(softmax(masked local) ‖ softmax(masked local + residual))``, float64, >= 0."""
    local = np.asarray(local, np.float64)
    mask = np.asarray(mask, bool)
    if local.shape != np.shape(residual) or local.shape != mask.shape or local.ndim != 2:
        raise ValueError(f"local, residual, mask: three (N, 5) arrays, got {local.shape}, "
                         f"{np.shape(residual)}, {mask.shape}")
    if not mask.any(axis=1).all():
        raise ValueError("mask: every row needs a legal action (stay always is)")
    lp = _log_softmax_masked(local, mask)
    lq = _log_softmax_masked(local + np.asarray(residual, np.float64), mask)
    p = np.exp(lp)
    kl = np.where(mask, p * (np.where(mask, lp, 0.0) - np.where(mask, lq, 0.0)), 0.0).sum(axis=1)
    return np.where(kl > KL_ROUNDOFF, kl, 0.0)


def phi(kappa: np.ndarray | None, n: int) -> np.ndarray:
    """φ(κ) = 1 / (1 + (N - 1 - κ) / (N - 1)) (module doc); 1 for ``kappa=None`` or N = 1."""
    if kappa is None or n <= 1:
        return np.ones(n)
    k = np.asarray(kappa, np.float64)
    if k.shape != (n,) or (k < 0).any() or (k > n - 1).any():
        raise ValueError(f"kappa: ({n},) ranks in 0..{n - 1}")
    return 1.0 / (1.0 + (n - 1 - k) / (n - 1))


def event_score(rho: np.ndarray, sigma: np.ndarray, omega=DEFAULT_OMEGA) -> np.ndarray:
    """Eq. (7): ``Σ_e ω_e ρ_e σ_e`` (N,)."""
    rho, sigma, om = (np.asarray(a, np.float64) for a in (rho, sigma, omega))
    if rho.shape != sigma.shape or rho.ndim != 2 or rho.shape[1] != len(EVENTS):
        raise ValueError(f"rho, sigma: two (N, {len(EVENTS)}) arrays, got {rho.shape} and {sigma.shape}")
    for name, a in (("rho", rho), ("sigma", sigma)):
        if np.isnan(a).any() or (a < 0).any() or (a > 1).any():
            raise ValueError(f"{name}: values must lie in [0, 1]")
    if om.shape != (len(EVENTS),) or (om < 0).any():
        raise ValueError(f"omega: {len(EVENTS)} non-negative weights, got {om}")
    return (rho * sigma) @ om


# ---------------------------------------------------------------------------- inputs and grants
@dataclass
class DlInputs:
    """Everything an allocator may read, per agent (rows = global agent ids 0..N-1)."""

    p_dl: np.ndarray  # (N,) predicted DL success probability
    eligible: np.ndarray  # (N,) bool: UL delivered this step (the cloud may answer)
    rbs: np.ndarray  # (N,) int >= 1: RBs agent i's DL needs (m_i)
    rho: np.ndarray | None = None  # (N, 4) risk
    sigma: np.ndarray | None = None  # (N, 4) relief
    local: np.ndarray | None = None  # (N, 5) local logits (unmasked)
    residual: np.ndarray | None = None  # (N, 5) Δℓ
    mask: np.ndarray | None = None  # (N, 5) legality
    kappa: np.ndarray | None = None  # (N,) priority ranks (0 = highest), or None

    def validate(self) -> "DlInputs":
        p = np.asarray(self.p_dl, np.float64)
        n = p.shape[0] if p.ndim == 1 else -1
        if n < 0 or np.isnan(p).any() or (p < 0).any() or (p > 1).any():
            raise ValueError("p_dl: (N,) probabilities in [0, 1]")
        if np.shape(self.eligible) != (n,):
            raise ValueError(f"eligible: expected ({n},), got {np.shape(self.eligible)}")
        r = np.asarray(self.rbs)
        if r.shape != (n,) or not np.issubdtype(r.dtype, np.integer) or (r < 1).any():
            raise ValueError(f"rbs: ({n},) integers >= 1")
        return self


class ScoreDl:
    """The paper's event-aware allocator: key = :func:`dl_scores`."""

    name = "score"

    def __init__(self, omega=DEFAULT_OMEGA, positive_only: bool = False):
        self.omega = tuple(float(w) for w in omega)
        self.positive_only = bool(positive_only)

    def scores(self, inp: DlInputs) -> np.ndarray:
        return dl_scores(inp, self.omega)

    def allocate(self, inp: DlInputs, c_dl: int, rb_budget: int) -> DlGrant:
        inp.validate()
        return grant(self.scores(inp), inp.eligible, inp.rbs, c_dl, rb_budget, self.positive_only)


class SnrDl:
    """Baseline: rank by ``p_DL`` (the SNR ranking for equal message sizes), same grant rule."""

    name = "snr"

    def allocate(self, inp: DlInputs, c_dl: int, rb_budget: int) -> DlGrant:
        inp.validate()
        return grant(np.asarray(inp.p_dl, np.float64), inp.eligible, inp.rbs, c_dl, rb_budget)


DL_ALLOCATORS: dict[str, type] = {"score": ScoreDl, "snr": SnrDl}


def make_dl_allocator(name: str = "score", **kw):
    try:
        return DL_ALLOCATORS[name](**kw)
    except KeyError:
        raise ValueError(f"dl_allocator: unknown allocator {name!r} ({', '.join(DL_ALLOCATORS)})") from None


def dl_scores(inp: DlInputs, omega=DEFAULT_OMEGA) -> np.ndarray:
    """``s_i = φ(κ_i) p_DL_i (Σ_e ω_e ρ σ) ΔD_i`` (N,), float64 (module doc)."""
    inp.validate()
    if inp.rho is None or inp.sigma is None or inp.local is None or inp.residual is None or inp.mask is None:
        raise ValueError("dl_scores: needs rho, sigma, local, residual and mask")
    n = len(inp.p_dl)
    es = event_score(inp.rho, inp.sigma, omega)
    dd = refinement_kl(inp.local, inp.residual, inp.mask)
    if es.shape != (n,) or dd.shape != (n,):
        raise ValueError(f"rho, sigma, local, residual, mask: rows must match the {n} agents")
    return phi(inp.kappa, n) * np.asarray(inp.p_dl, np.float64) * es * dd


# ---------------------------------------------------------------------------- priorities
class Priorities:
    """κ, resampled every ``period`` steps in proportion to the weights (module doc)."""

    def __init__(self, n: int, period: int, rng: np.random.Generator | int):
        if n < 1 or period < 1:
            raise ValueError(f"n, period: must be >= 1, got {n} and {period}")
        self.n, self.period = int(n), int(period)
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(int(rng))
        self.kappa = np.arange(self.n, dtype=np.int64)  # until the first draw: by id
        self.drawn_at: int | None = None

    def due(self, t: int) -> bool:
        return self.drawn_at is None or int(t) - self.drawn_at >= self.period

    def update(self, t: int, weights: np.ndarray) -> bool:
        """Resample at step ``t`` if due; returns whether it did. ``weights`` (N,) >= 0."""
        if not self.due(t):
            return False
        w = np.asarray(weights, np.float64)
        if w.shape != (self.n,) or np.isnan(w).any() or (w < 0).any():
            raise ValueError(f"weights: ({self.n},) non-negative numbers")
        e = self.rng.standard_exponential(self.n)
        with np.errstate(divide="ignore"):
            key = np.where(w > 0, e / np.where(w > 0, w, 1.0), np.inf)
        order = np.lexsort((np.arange(self.n), key))
        self.kappa = np.empty(self.n, np.int64)
        self.kappa[order] = np.arange(self.n)
        self.drawn_at = int(t)
        return True


# ---------------------------------------------------------------------------- conflict gating
def footprints(rollout: "Rollout", tau: float = 0.1) -> np.ndarray:
    """(M, 2R+1, 2R+1) bool: cells where each rolled agent's belief exceeds ``tau`` at some step."""
    return (np.asarray(rollout.belief) > tau).any(axis=0)


def gate_crops(x: np.ndarray, agents: np.ndarray, rollout: "Rollout", kappa: np.ndarray, width: int,
               channels: tuple[str, ...], tau: float = 0.1, ignore_lower: bool = True) -> np.ndarray:
    """Gated copy of the crops ``x`` (A, C, k, k) of ``agents`` (A,) (``Context.x``, ``.agents``,
    ``.rollout``, ``.channels``; ``width`` the map's width), under global priority ranks ``kappa``
    (N,) (module doc). ``x`` is not modified."""
    x = np.asarray(x)
    out = x.copy()
    if x.ndim != 4 or x.shape[2] != x.shape[3] or x.shape[2] % 2 == 0 or x.shape[1] != len(channels):
        raise ValueError(f"x: (A, {len(channels)}, k, k) crops with k odd, got {x.shape}")
    a_n, _, k, _ = x.shape
    if np.shape(agents) != (a_n,):
        raise ValueError(f"agents: expected ({a_n},) ids, one per crop, got {np.shape(agents)}")
    kr = k // 2
    big_r = int(rollout.radius)
    ch = {c: i for i, c in enumerate(channels)}
    others = [ch[c] for c in channels if c.startswith("others_")]
    selfs = [ch[c] for c in channels if c.startswith("self_")]
    ids = np.asarray(rollout.ids, np.int64)
    anchors = np.asarray(rollout.anchors, np.int64)
    kap = np.asarray(kappa, np.int64)
    need = max(int(ids.max(initial=-1)), int(np.max(agents, initial=-1))) + 1
    if kap.ndim != 1 or len(kap) < need:
        raise ValueError(f"kappa: one rank per agent id (at least {need}), got shape {kap.shape}")
    row_of = np.full(need, -1, np.int64)
    row_of[ids] = np.arange(len(ids))
    rows = row_of[np.asarray(agents, np.int64)]
    belief = np.ascontiguousarray(rollout.belief, np.float32)
    fp = footprints(rollout, tau)
    if out.dtype != np.float32:
        out = out.astype(np.float32)
    _gate(np.ascontiguousarray(x, np.float32), out, rows, anchors // width, anchors % width, kap[ids], belief, fp,
          kr, big_r, bool(ignore_lower), ch["obstacle"], ch["heuristic"], ch["per"], np.array(others, np.int64),
          np.array(selfs, np.int64), np.zeros((k, k), np.bool_))
    return out


@nb.njit(cache=True, nogil=True, boundscheck=False)
def _gate(x, out, rows, ar_all, ac_all, kap, belief, fp, kr, big_r, ignore_lower, c_obst, c_heu, c_per, others,
          selfs, gate):
    """Compiled body of :func:`gate_crops`: ``rows`` (A,) the rollout row of each crop (-1: not
    rolled), ``kap`` (M,) the rolled agents' ranks."""
    a_n, k, m = x.shape[0], x.shape[2], ar_all.shape[0]
    size = 2 * big_r + 1
    reach = kr + big_r
    for a in range(a_n):
        ri = rows[a]
        if ri < 0:
            continue
        ki = kap[ri]
        ar, ac = ar_all[ri], ac_all[ri]
        gate[:, :] = False
        for j in range(m):
            if j == ri or abs(ar_all[j] - ar) > reach or abs(ac_all[j] - ac) > reach:
                continue
            kj = kap[j]
            if kj < 0 or ki < 0:
                continue
            # crop (yy, xx) <-> global (ar - kr + yy, ac - kr + xx) <-> j's window (yy + oy, xx + ox)
            oy = ar - kr - (ar_all[j] - big_r)
            ox = ac - kr - (ac_all[j] - big_r)
            y0, y1 = max(0, -oy), min(k, size - oy)
            x0, x1 = max(0, -ox), min(k, size - ox)
            if kj < ki:
                for yy in range(y0, y1):
                    for xx in range(x0, x1):
                        if fp[j, yy + oy, xx + ox]:
                            gate[yy, xx] = True
            elif ignore_lower:
                for t in range(others.shape[0]):
                    c = others[t]
                    for yy in range(y0, y1):
                        for xx in range(x0, x1):
                            out[a, c, yy, xx] -= belief[t, j, yy + oy, xx + ox]
        if ignore_lower:
            for t in range(others.shape[0]):
                c = others[t]
                for yy in range(k):
                    for xx in range(k):
                        if out[a, c, yy, xx] < 0.0:
                            out[a, c, yy, xx] = 0.0
        gate[kr, kr] = False  # the agent's own cell
        for yy in range(k):
            for xx in range(k):
                if not gate[yy, xx] or x[a, c_obst, yy, xx] != 0.0:  # real obstacles stay as they are
                    continue
                out[a, c_obst, yy, xx] = 1.0
                out[a, c_heu, yy, xx] = 0.0
                out[a, c_per, yy, xx] = 1.0
                for t in range(others.shape[0]):
                    out[a, others[t], yy, xx] = 0.0
                for t in range(selfs.shape[0]):
                    out[a, selfs[t], yy, xx] = 0.0


__all__ = ["DEFAULT_OMEGA", "refinement_kl", "phi", "event_score", "dl_scores", "DlInputs", "DlGrant", "grant",
           "ScoreDl", "SnrDl", "DL_ALLOCATORS", "make_dl_allocator", "Priorities", "footprints", "gate_crops"]
