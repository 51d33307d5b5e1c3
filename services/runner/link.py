"""Batch mode's cloud link: the service-mode pipeline with the bus taken out.

    grants(t) from the positions the radio sees -> UL packets of granted agents (real bytes) ->
    UL FBL draws -> cloud belief update -> DL grants -> cloud plan -> DL packets (real bytes) ->
    DL FBL draws -> final logits at the edge

Every call here is the same call the service processes make (channel_emulator.core,
cloud_server.core, edge_agent.core), in the same order with the same seeded streams, which is
why ``--lockstep`` service mode reproduces batch mode exactly.
"""
from __future__ import annotations

import numpy as np

from channel_emulator.core import ChannelCore
from cloud_server.core import Belief, dl_batch
from edge_agent import core as edge
from services.mapf.controller import Observation
from services.mapf.grid import Grid
from services.mapf.heuristics import DistanceCache
from services.runner.config import RunConfig
from services.runner.controllers import CONTROLLERS
from services.runner.summary import empty_packets


class LinkStep:
    def __init__(self, final_logits, connected, ul_granted, ul_ok, dl_granted, dl_ok, counts, record,
                 ul_packets=None, ul_delivered=None):
        self.final_logits = final_logits
        self.ul_packets = ul_packets or {}  # agent -> the UL bytes it sent
        self.ul_delivered = ul_delivered or {}  # agent -> UL bytes the channel delivered to the cloud
        self.connected = connected  # c~_i: UL delivered and DL delivered this step
        self.ul_granted = ul_granted
        self.ul_ok = ul_ok
        self.dl_granted = dl_granted
        self.dl_ok = dl_ok
        self._counts = counts
        self._record = record

    def counts(self) -> dict:
        return self._counts

    def record(self) -> tuple[dict, dict]:
        return self._record


class CloudLink:
    def __init__(self, cfg: RunConfig, grid: Grid, cache: DistanceCache, cloud=None, hidden_dim: int | None = None):
        """``cloud``: a cloud controller instance to use instead of the registry's (benchmarks);
        ``hidden_dim``: the d_h of the edge controller that runs (default: ``cfg``'s edge controller's)."""
        self.cfg = cfg
        self.grid = grid
        if hidden_dim is None:
            hidden_dim = edge.hidden_dim(CONTROLLERS[cfg.edge_controller].make_edge())
        self.hidden_dim = int(hidden_dim)
        self.cloud = CONTROLLERS[cfg.controller].make_cloud(cfg) if cloud is None else cloud
        self.ul_content = getattr(cfg, "ul_content", None) or CONTROLLERS[cfg.controller].default_ul_content
        # Under intents the sender's own h_t rides along only for a cloud that reads it.
        self.sender_hidden = bool(getattr(self.cloud, "reads_sender_hidden", False))
        self.channel = ChannelCore(grid, cfg, hidden_dim=edge.ul_hidden_dim(self.ul_content, self.hidden_dim,
                                                                            self.sender_hidden),
                                   defer_dl=bool(getattr(self.cloud, "allocates", False)))
        self.cloud.reset(grid, cfg.agents, cache, cfg.seed)
        self.belief = Belief(cfg.agents, self.hidden_dim or None)
        self.totals = empty_packets()

    def step(self, obs: Observation, local: np.ndarray, goals: np.ndarray | None = None,
             hidden: np.ndarray | None = None, intents: np.ndarray | None = None) -> LinkStep:
        """``hidden``: h_t of every agent (rows of ``obs``; ``edge_agent.core.d2d_hidden``), or None
        for an edge controller without recurrent state; ``intents``: every agent's pre-sampled
        local intent (``edge_agent.core.local_intents``), needed under ``ul_content="intents"``.
        In batch mode every FOV peer is heard."""
        t, n = obs.t, obs.n
        ch = self.channel
        ul_ids, _ = ch.begin(t, obs.positions)
        granted = np.zeros(n, bool)
        granted[ul_ids] = True
        ul = edge.ul_packets(obs, granted, hidden, self.grid.width, content=self.ul_content, intents=intents,
                             sender_hidden=self.sender_hidden)
        delivered_ul, answer = ch.uplink(t, ul)
        reported, _ = self.belief.update(t, delivered_ul, self.grid.width)
        answer_mask = np.zeros(n, bool)
        answer_mask[answer] = True
        view = self.belief.view(t, obs.goals if goals is None else goals, reported, answer_mask)
        dl, scores = dl_batch(t, self.cloud, view, self.belief.peers)
        delivered_dl = ch.downlink(t, dl, scores=scores)
        answer_mask = np.zeros(n, bool)
        answer_mask[ch.answer] = True  # the DL grants (after the cloud's scores when it allocates)
        cloud_logits, got = edge.dl_logits(obs, delivered_dl, self.cloud.mode)
        final = edge.final_logits(local, cloud_logits, got, self.cloud.mode)
        counts = ch.step_counts()
        for k in self.totals:
            self.totals[k] += counts["exchanges"].get(k, 0)
        ul_ok = np.zeros(n, bool)
        ul_ok[list(delivered_ul)] = True
        row = {"connected": int(got.sum()), "ul_granted": int(granted.sum()), "ul_ok": int(ul_ok.sum()),
               "dl_granted": int(answer_mask.sum()), "dl_ok": int(got.sum())}
        report = getattr(self.cloud, "step_report", None)
        if report is not None and answer_mask.any():
            # The planner's own per-step report (e.g. ODrM*: ran, windows, |V|, timeouts).
            row.update({f"cloud_{k}": v for k, v in report().items() if isinstance(v, (int, float, bool))})
        return LinkStep(final, got, granted, ul_ok, answer_mask, got, row, ch.step_record(), ul, delivered_ul)

    def summary(self) -> dict:
        out = {"packets": dict(self.totals)}
        out["packets"].update(self.channel.link_totals())
        out["packets"]["ul"]["content"] = self.ul_content
        if hasattr(self.cloud, "summary"):
            out["cloud"] = self.cloud.summary()
        return out
