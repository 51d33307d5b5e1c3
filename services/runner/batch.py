"""Batch mode: one episode in one process, logical time, every component called directly.

The step is the one DESIGN.md draws, without the bus:

    obs(t) -> edge controller (local logits) -> [MAC: UL grants -> UL FBL -> cloud belief ->
    cloud plan -> DL grants -> DL FBL] -> final logits -> masked selection -> env.step

Service mode runs the same components in separate processes; with ``--lockstep`` it must
reproduce this function's results exactly for the same config.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from edge_agent import core as edge_core
from services.mapf.env import EnvConfig, LifelongEnv, StepInfo
from services.mapf.grid import Grid
from services.mapf.heuristics import DistanceCache
from services.mapf.maps import resolve_map
from services.mapf.movingai import read_scen
from services.runner.config import RunConfig
from services.runner.controllers import CONTROLLERS
from services.runner.summary import Metrics


@dataclass
class StepRecord:
    """Everything one step produced, for recorders, live views and metrics."""

    t: int
    info: StepInfo
    positions: np.ndarray  # after the step
    goals: np.ndarray
    completed_total: int
    link: "object | None" = None  # services.runner.link.LinkStep when a channel is modelled
    timings: dict = field(default_factory=dict)
    obs: "object | None" = None  # the step's Observation (before the step), for hooks such as cdc expert
    actions: np.ndarray | None = None  # the actions executed


def build_world(cfg: RunConfig, lean_cache: bool = False) -> tuple[Grid, LifelongEnv]:
    """The map and the environment. ``lean_cache``: the world process keeps distance fields
    for about two goals per agent (the env copies the current ones into its own tables; the
    cache only spares a BFS when a goal comes back), so its memory stays flat over a long run
    instead of filling the 128 MiB default that batch mode shares with the policy."""
    grid = resolve_map(cfg.map, cfg.maps_dir)
    scen = read_scen(cfg.scen, grid) if cfg.scen else None
    cache = DistanceCache(grid, max_bytes=max(8 * 2**20, 2 * cfg.agents * 4 * grid.size)) if lean_cache else None
    env = LifelongEnv(grid, EnvConfig(agents=cfg.agents, steps=cfg.steps, seed=cfg.seed, fov=cfg.fov, eps=cfg.eps),
                      scen, cache)
    return grid, env


class BatchRun:
    """A batch episode that can be stepped (the control plane streams it) or run to the end.

    This is the one episode loop: ``cdc run``, the control plane, ``cdc expert`` and the planner
    benchmarks all drive their episodes through it (the last two with ``on_step`` hooks).
    ``cloud``: a cloud controller instance to put behind the link instead of the registry's (a
    benchmark's variant or reference planner); ``own_cloud_tables``: give the cloud its own
    distance fields, as the cloud process has in service mode (its tables are then its own cost;
    the default shares the env's, which changes no result).
    """

    def __init__(self, cfg: RunConfig, cloud=None, own_cloud_tables: bool = False, edge=None):
        self.cfg = cfg.validate()
        self.grid, self.env = build_world(cfg)
        spec = CONTROLLERS[cfg.controller]
        # --local, else the controller's own; ``edge``: an instance to seat instead (services.envs seats
        # an external policy's stand-in there and drives the step through exchange() and apply())
        self.edge = CONTROLLERS[cfg.edge_controller].make_edge() if edge is None else edge
        self.edge.reset(self.grid, np.arange(cfg.agents), self.env.cache, cfg.seed)
        self.link = None
        if spec.cloud is not None or cloud is not None:
            from services.runner.link import CloudLink

            cache = DistanceCache(self.grid) if own_cloud_tables else self.env.cache
            self.link = CloudLink(cfg, self.grid, cache, cloud=cloud, hidden_dim=edge_core.hidden_dim(self.edge))
        self.metrics = Metrics(cfg, self.grid)
        self.recorder = None
        if cfg.record:
            from services.runner.recording import RunRecorder

            self.recorder = RunRecorder(cfg.record, cfg, self.grid)
            self.recorder.initial(self.env)
        self._t0 = time.perf_counter()

    @property
    def done(self) -> bool:
        return self.env.done

    def step(self) -> StepRecord:
        t0 = time.perf_counter()
        obs = self.env.observe()
        logits = edge_core.local_logits(self.edge, obs)  # checked: a plugin's bad return is one line
        link_step = self.exchange(obs, logits)
        if link_step is not None:
            logits = link_step.final_logits
        actions = edge_core.select(self.cfg.seed, obs, logits, self.edge.sample)  # the edge process's rule
        return self.apply(obs, actions, link_step, t0)

    def exchange(self, obs, logits: np.ndarray):
        """The step's radio and cloud part (UL grants, UL FBL, cloud plan, DL grants, DL FBL) after
        the edge controller's ``logits``: the LinkStep, or None without a cloud side."""
        if self.link is None:
            return None
        intents = None
        if self.cfg.ul_content == "intents":  # drawn before the UL: the action taken when no DL arrives
            intents = edge_core.local_intents(self.cfg.seed, obs, logits, self.edge.sample)
        return self.link.step(obs, logits, hidden=edge_core.d2d_hidden(self.edge, obs), intents=intents)

    def apply(self, obs, actions: np.ndarray, link_step=None, t0: float | None = None) -> StepRecord:
        """Execute ``actions`` (the step's moves, chosen on ``obs``) in the world, then record the step."""
        env = self.env
        info = env.step(actions)
        wall = time.perf_counter() - t0 if t0 is not None else 0.0
        rec = StepRecord(info.t, info, env.pos.copy(), env.goals.copy(), env.episode.completed, link_step,
                         {"step": wall}, obs, actions)
        self.metrics.add(rec)
        if self.recorder is not None:
            self.recorder.step(rec)
        return rec

    def run(self, on_step: Callable[[StepRecord], None] | None = None) -> dict:
        try:
            while not self.done:
                rec = self.step()
                if on_step is not None:
                    on_step(rec)
        finally:
            if self.recorder is not None:
                self.recorder.close()
        return self.summary()

    def summary(self) -> dict:
        return self.metrics.summary(self.env, wall_s=time.perf_counter() - self._t0,
                                    extra=self.link.summary() if self.link is not None else None)


def run_batch(cfg: RunConfig, on_step: Callable[[StepRecord], None] | None = None) -> dict:
    return BatchRun(cfg).run(on_step)
