"""``hybrid-plan``: local-gru on board, a cloud that plans on its belief (``plan_on_belief``).

The edges run ``local-gru`` and pre-sample their intents before the UL; the UL carries positions
and 3-bit intents (``ul_content = "intents"``, the controller's default), no hidden states. The
cloud plans the candidates jointly with PIBT against everyone's expected move, ranks them by how
much the plan disagrees with the intent (weighted by the conflict risk and p_DL), and sends an
action override to the top C_DL (the DL budget, ``radio.dl_budget``). An agent without a DL does
its own intent. ``hybrid-plan`` is the planner alone: nothing in it is learned.

``hybrid-plan-resid``: the same plan with the learned residual on top (``plan_residual``: a
small network that may keep, change or drop each planned DL action, the mask applied to its
final action; weights ``weights/plan-resid.npz``). ``hybrid-plan-noresid``: its ablation, the
planner alone (``hybrid-plan``'s behaviour under its own name). The residual did not beat the
planner alone (docs/cloud_policy.md, "the learned residual"), so ``hybrid-plan`` ships without it.

``hybrid-plan-scatter``: the ablation of clustered DLs (``plan_on_belief`` step 3b off): every
candidate ranked by its own disagreement score alone, as ``hybrid-plan`` did before 3b.

``hybrid-plan-snr`` (the allocation baseline): the channel grants the DL by SNR rank before the
cloud plans, and the cloud plans for the granted agents only (no score).

Decisions:

- The DL carries the receiver's own action only (``dl_peers = False``): its peers' actions in the
  paper's bundle would never be read by an override edge, and a 168-bit DL fails less than a
  bundle of up to 49 actions.
- p_DL is the FBL success of that packet on one RB at the believed cell's large-scale DL SNR
  (``PerMap(link="dl")``, averaged over Rayleigh fading when the radio fades).
"""
from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from services.mapf.controller import CloudView, one_hot_logits
from services.mapf.grid import Grid
from services.mapf.heuristics import DistanceCache
from services.mapf.pibt import Pibt
from services.radio.config import RadioConfig
from services.radio.snr_field import SnrField

from .per_map import PerMap
from .plan_on_belief import BeliefPlan, plan_on_belief
from .plan_residual import ResidualNet, ResidualStep, residual_step

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"


class HybridPlan:
    name = "hybrid-plan"
    mode = "override"
    dl_peers = False  # a DL carries the receiver's action only
    allocates = True  # the channel grants the DL by this controller's scores
    cluster = True  # dense regions get their DLs in clusters (plan_on_belief step 3b)

    def __init__(self, tau_ms: float | None = None, priority: str = "aging-distance", samples: int = 4, **_):
        """``tau_ms`` comes with every cloud controller; PIBT has no search budget."""
        self.priority, self.samples = priority, int(samples)
        self.radio = RadioConfig()
        self.rch = 1.0

    def configure(self, run) -> None:
        """The run's radio model and r_ch (the cloud knows them, never the channel's draws)."""
        self.radio = RadioConfig(**dict(run.radio or {}))
        self.rch = float(run.rch)

    def reset(self, grid: Grid, num_agents: int, cache: DistanceCache, seed: int) -> None:
        self.grid, self.n = grid, int(num_agents)
        self.core = Pibt(grid, self.n, cache, seed, True, self.priority, self.samples)
        _, _, self.c_dl = self.radio.budgets(self.n, self.rch)
        field = SnrField(grid, replace(self.radio, dl_payload="actions"), seed)
        self.p_dl_map = PerMap(field, 0, link="dl", max_peers=0)
        self.p_dl_map.warm()
        self.last: BeliefPlan | None = None
        self._scores = np.zeros(self.n)
        self.plan_s: list[float] = []
        self.counts = {"candidates": 0, "dl_meant": 0, "masked": 0}

    def warm_tables(self) -> None:
        """Nothing left to fill (the one p_DL row is built at reset)."""

    def p_dl(self, positions: np.ndarray) -> np.ndarray:
        p = np.zeros(self.n)
        known = positions >= 0
        p[known] = 1.0 - self.p_dl_map.table[0, positions[known]].astype(np.float64)
        return p

    def answered(self, view: CloudView) -> np.ndarray:
        """The agents whose DL this controller may rank: every one the cloud may answer."""
        return np.asarray(view.answer, bool)

    def plan(self, view: CloudView) -> np.ndarray:
        t0 = time.perf_counter()
        c_dl = self.c_dl if self.allocates else int(np.count_nonzero(view.answer))
        res = plan_on_belief(self.core, view, c_dl, self.p_dl(np.asarray(view.positions, np.int64)),
                             cluster=self.cluster)
        self.last = res
        res = self.refine(view, res)
        self._scores = res.scores
        self.counts["candidates"] += int(res.candidates.sum())
        self.counts["dl_meant"] += int(res.send.sum())
        self.counts["masked"] += int(res.masked.sum())
        self.plan_s.append(time.perf_counter() - t0)
        return one_hot_logits(res.actions)

    def refine(self, view: CloudView, res: BeliefPlan) -> BeliefPlan:
        """The plan as sent (the planner alone: unchanged; ``hybrid-plan-resid`` adds its residual)."""
        return res

    def dl_scores(self) -> np.ndarray | None:
        """(N,) the last plan's DL scores for the channel's grant (None: the channel ranks by SNR)."""
        return self._scores.copy() if self.allocates else None

    def summary(self) -> dict:
        a = np.asarray(self.plan_s) * 1e3
        if not len(a):
            return {"hybrid_plan": {"steps": 0}}
        return {"hybrid_plan": {"steps": len(a), "plan_ms_mean": round(float(a.mean()), 4),
                                "plan_ms_p50": round(float(np.median(a)), 4),
                                "plan_ms_p99": round(float(np.percentile(a, 99)), 4), "c_dl": int(self.c_dl),
                                **self.counts}}


class HybridPlanSnr(HybridPlan):
    """``hybrid-plan`` with the DL granted by SNR rank before the cloud plans (the allocation baseline)."""

    name = "hybrid-plan-snr"
    allocates = False


class HybridPlanScatter(HybridPlan):
    """``hybrid-plan`` without clustered DLs (each candidate ranked by its own score alone: step 3b off)."""

    name = "hybrid-plan-scatter"
    cluster = False


class HybridPlanNoResid(HybridPlan):
    """The planner alone under the ablation's name (``hybrid-plan-resid`` without its residual)."""

    name = "hybrid-plan-noresid"


class HybridPlanResid(HybridPlan):
    """``hybrid-plan`` with the learned residual on top of the plan (``plan_residual``).

    ``weights``: the residual's ``.npz`` (default ``weights/plan-resid.npz``, or
    ``$CDC_PLAN_RESID_WEIGHTS``); ``net``: a :class:`ResidualNet` already loaded (training), or
    ``untrained = True``: Δℓ = 0 (reproduces ``hybrid-plan``). ``sample_rng``: a generator to
    sample the final action instead of its argmax (on-policy training only)."""

    name = "hybrid-plan-resid"
    env_override = "CDC_PLAN_RESID_WEIGHTS"

    def __init__(self, tau_ms: float | None = None, weights: str | Path | None = None, net: ResidualNet | None = None,
                 untrained: bool = False, sample_rng: np.random.Generator | None = None, **kw):
        super().__init__(tau_ms, **kw)
        if net is None and not untrained:
            net = ResidualNet(weights or os.environ.get(self.env_override) or WEIGHTS_DIR / "plan-resid.npz")
        self.net, self.sample_rng = net, sample_rng
        self.last_residual: ResidualStep | None = None

    def refine(self, view: CloudView, res: BeliefPlan) -> BeliefPlan:
        m = int(res.granted.sum()) if res.granted is not None else 0
        u = self.sample_rng.random(m) if self.sample_rng is not None else None
        rs = residual_step(self.core, view, res, self.net, u)
        self.last_residual = rs
        self.counts["residual_changed"] = self.counts.get("residual_changed", 0) + int((rs.chosen != rs.plan).sum())
        return replace(res, actions=rs.actions, send=rs.send, scores=rs.scores)
