"""``hybrid``: the paper's cloud residual policy behind the learned local policy (issue 13).

One control step of the cloud, from a :class:`~services.mapf.controller.CloudView` only::

    fused context (mirror GRU belief rollout, heuristic, PER)   -> cloud_server.context
    conflict gating under the priorities κ                      -> cloud_server.dl_alloc.gate_crops
    CloudNet: Δℓ (Enc-1), σ relief (Enc-2), ρ risk (Enc-3)      -> services.learn.cloud_net
    DL score s = φ(κ) p_DL Σ ω ρ σ ΔD, κ resampled every H steps -> cloud_server.dl_alloc

The DL carries Δℓ (``mode = "residual"``): the edge adds it to its own local logits when the DL
arrives before its deadline and acts on its local logits otherwise (``services.mapf.controller.
combine``). With ``dl_alloc = "score"`` the cloud plans for every agent whose UL was delivered
(the DL candidates) and hands the channel one score per agent (:meth:`Hybrid.dl_scores`); the
channel grants the top ``C_DL`` by those scores (``channel_emulator.air.AirInterface.dl_grants``,
the channel's own grant rule, which it enforces) and drops the rest. With ``dl_alloc = "snr"``
the channel grants by instantaneous DL SNR before the cloud plans, as for every other cloud
controller, and the cloud plans only for the granted agents.

``hybrid-noeem`` (the ablation ``eem = False``): the same network trained without the event
estimator and without the belief: the crops keep the present (obstacle, heuristic, PER,
``others_0``) and the belief channels ``others_1..H``, ``self_1..H`` are zero; no risk or relief
(the DL score is ``p_DL ΔD``), no priorities, no gating.

Decisions:

- p_DL is the FBL success of the agent's DL bundle (its believed FOV peers' logits) on one RB at
  the believed cell's large-scale DL SNR, averaged over Rayleigh fading when the radio fades
  (``context.PerMap(link="dl")``): the cloud knows the radio model, never the next draw.
- Priorities are drawn from the event scores of the agents planned this step; agents not planned
  weigh 0 (last in the order, by id). The gating of step t uses the κ drawn at or before t.
- An untrained network (``weights = None`` with ``allow_untrained``) gives Δℓ ≡ 0: exactly
  ``local-gru``'s actions (tested); the shipped controllers refuse to run without a checkpoint.
"""
from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from services.learn import cloud_net
from services.mapf import rng as streams
from services.mapf.controller import CloudView
from services.mapf.fields import FieldCache
from services.mapf.grid import Grid
from services.radio.config import RadioConfig
from services.radio.snr_field import SnrField

from .context import ContextBuilder, ContextConfig, PerMap
from .dl_alloc import DEFAULT_OMEGA, DlInputs, Priorities, dl_scores, event_score, gate_crops, refinement_kl
from .mirror import Mirror

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
# The mirror is the edge's own checkpoint (a file, not an import: cloud and edge share no code).
LOCAL_WEIGHTS = Path(__file__).resolve().parents[1] / "edge_agent" / "weights" / "local-gru.npz"


class CheckpointMissing(ValueError):
    pass


def belief_channels(channels: tuple[str, ...]) -> list[int]:
    """The future belief channels (``others_1..H``, ``self_1..H``) that ``hybrid-noeem`` zeroes."""
    return [i for i, c in enumerate(channels) if (c.startswith("others_") and c != "others_0") or c.startswith("self_")]


class Hybrid:
    name = "hybrid"
    mode = "residual"
    eem = True
    weights = "hybrid.npz"
    env_override = "CDC_HYBRID_WEIGHTS"

    dl_alloc = "score"  # "score": the paper's allocation (the channel defers its grant); "snr": SNR rank
    allocates = True

    def __init__(self, tau_ms: float | None = None, weights: str | Path | None = None, threads: int = 1,
                 allow_untrained: bool = False, net: "cloud_net.CloudNet | None" = None,
                 gate_tau: float = 0.1, omega=DEFAULT_OMEGA):
        """``tau_ms`` comes with every cloud controller from the registry; the hybrid has no search
        budget (one forward pass per step) and ignores it. ``net``: a network to use as it is (training)."""
        self.threads = int(threads)
        self.gate_tau, self.omega = float(gate_tau), tuple(omega)
        self.net = net
        self.weights_path = None
        if self.net is None:
            path = weights or os.environ.get(self.env_override) or (WEIGHTS_DIR / self.weights)
            if Path(path).exists():
                self.net = cloud_net.load_npz(str(path))
                self.weights_path = str(path)
            elif allow_untrained:
                self.net, self.weights_path = None, None
            else:
                raise CheckpointMissing(f"{self.name}: cloud checkpoint {path} not found (cdc train cloud makes one)")
        self.local_path = os.environ.get("CDC_LOCAL_GRU_WEIGHTS") or str(LOCAL_WEIGHTS)
        self.radio = RadioConfig()
        self.last: dict | None = None  # the last plan's arrays (training reads them)
        self._convs, self._frozen_for = None, None  # CloudNet's frozen convolutions (reset)
        self.times: list[tuple[float, float, float]] = []

    # ------------------------------------------------------------------ set-up
    def configure(self, run) -> None:
        """The run's radio model (the cloud knows it; it never sees the channel's draws)."""
        over = dict(run.radio or {})
        self.radio = RadioConfig(**over)

    def reset(self, grid: Grid, num_agents: int, cache: FieldCache, seed: int) -> None:
        torch.set_num_threads(self.threads)
        self.grid, self.n = grid, int(num_agents)
        self.mirror = Mirror(self.local_path, self.threads)
        self.hidden_dim = self.mirror.d_h
        radio = replace(self.radio, hidden_dim=self.mirror.d_h)
        field = SnrField(grid, radio, seed)
        self.builder = ContextBuilder(grid, self.mirror, cache, field, ContextConfig(eps=(0.05, 0.05, 0.0)))
        self.p_dl_map = PerMap(field, self.mirror.d_h, link="dl", max_peers=self.mirror.fov ** 2 - 1)
        if self.net is None:
            self.net = cloud_net.CloudNet(cloud_net.CloudNetConfig.for_channels(self.builder.channels))
        self.net.eval()
        if self.net.cfg.in_channels != len(self.builder.channels):
            raise ValueError(f"{self.name}: the checkpoint expects {self.net.cfg.in_channels} context channels, "
                             f"the context has {len(self.builder.channels)}")
        # A checkpoint loaded here never trains: its convolutions run frozen (the same bits, ~2x
        # faster); a network handed in (training) runs as it is, its weights may change.
        if self.weights_path is not None and self._frozen_for is not self.net:
            self._convs, self._frozen_for = self.net.frozen_convs(), self.net
        self.priorities = Priorities(self.n, self.builder.config.horizon,
                                     np.random.default_rng([int(seed), streams.CLOUD_PRIORITY]))
        self._zero = belief_channels(self.builder.channels)
        self._scores = np.zeros(self.n)
        self.times = []

    def warm_tables(self) -> None:
        """Fill the PER and p_DL tables for every FOV peer count now (~1.4 s) instead of ~25 ms per
        new packet size during the run: the cloud process calls it before step 0, so the first
        steps' DLs are not lost to the cloud deadline. Batch mode fills them lazily."""
        self.builder.per.warm()
        self.p_dl_map.warm()

    # ------------------------------------------------------------------ the step
    def context(self, view: CloudView):
        """The fused, gated crops of the agents planned at this step: (Context, x)."""
        ctx = self.builder.build(view)
        x = ctx.x
        if self.eem:
            x = gate_crops(x, ctx.agents, ctx.rollout, self.priorities.kappa, self.grid.width, ctx.channels,
                           self.gate_tau)
        else:
            x = x.copy()
            x[:, self._zero] = 0.0
        return ctx, x

    def p_dl(self, ctx) -> np.ndarray:
        row_of = np.full(self.n, -1, np.int64)
        row_of[ctx.rollout.ids] = np.arange(len(ctx.rollout.ids))
        rows = row_of[ctx.agents]
        p = self.p_dl_map.ensure(ctx.rollout.peer_counts[rows])
        cells = ctx.rollout.anchors[rows]
        return 1.0 - self.p_dl_map.table[p, cells].astype(np.float64)

    def plan(self, view: CloudView) -> np.ndarray:
        t0 = time.perf_counter()
        ctx, x = self.context(view)
        t1 = time.perf_counter()
        with torch.inference_mode():
            out = self.net(torch.from_numpy(np.ascontiguousarray(x)), torch.from_numpy(ctx.logits), convs=self._convs)
        delta = out.delta.numpy()
        t2 = time.perf_counter()
        res = np.zeros((self.n, 5), np.float32)
        res[ctx.agents] = delta
        a = ctx.agents
        p = self.p_dl(ctx)
        scores = np.zeros(self.n)
        weights = np.zeros(self.n)
        rho, sigma = out.risk.numpy(), out.relief.numpy()
        if self.eem:
            weights[a] = event_score(rho, sigma, self.omega)
            inp = DlInputs(_full(self.n, a, p), np.isin(np.arange(self.n), a), np.ones(self.n, np.int64),
                           _full(self.n, a, rho, 4), _full(self.n, a, sigma, 4), _full(self.n, a, ctx.logits, 5),
                           res.astype(np.float64), _full(self.n, a, ctx.mask, 5, True), self.priorities.kappa)
            scores = dl_scores(inp, self.omega)
            self.priorities.update(int(view.t), weights)
        else:
            scores[a] = p * refinement_kl(ctx.logits, delta, ctx.mask)
        self._scores = scores
        self.last = {"t": int(view.t), "agents": a, "x": x, "logits": ctx.logits, "mask": ctx.mask, "delta": delta,
                     "value": out.value.numpy(), "rho": rho, "sigma": sigma, "p_dl": p, "scores": scores[a]}
        self.times.append((t1 - t0, t2 - t1, time.perf_counter() - t2))
        return res

    def dl_scores(self) -> np.ndarray | None:
        """(N,) the last plan's DL scores for the channel's grant (None: the channel ranks by SNR)."""
        return self._scores.copy() if self.allocates else None

    def summary(self) -> dict:
        if not self.times:
            return {}
        t = np.asarray(self.times) * 1e3
        tot = t.sum(axis=1)
        return {"plan_ms_mean": round(float(tot.mean()), 3), "plan_ms_p50": round(float(np.median(tot)), 3),
                "plan_ms_p99": round(float(np.percentile(tot, 99)), 3),
                "context_ms_mean": round(float(t[:, 0].mean()), 3), "net_ms_mean": round(float(t[:, 1].mean()), 3),
                "weights": self.weights_path, "dl_alloc": self.dl_alloc}


class HybridNoEem(Hybrid):
    name = "hybrid-noeem"
    eem = False
    weights = "hybrid-noeem.npz"
    env_override = "CDC_HYBRID_NOEEM_WEIGHTS"


class HybridSnr(Hybrid):
    """``hybrid`` with the DL granted by SNR rank (the allocation baseline), same checkpoint."""

    name = "hybrid-snr"
    dl_alloc = "snr"
    allocates = False


def _full(n: int, rows: np.ndarray, values: np.ndarray, width: int | None = None, fill=0.0) -> np.ndarray:
    shape = (n,) if width is None else (n, width)
    out = np.full(shape, fill, dtype=bool if isinstance(fill, bool) else np.float64)
    out[rows] = values
    return out
