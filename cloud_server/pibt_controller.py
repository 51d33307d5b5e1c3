"""``pibt``: a strong centralized reference, priority inheritance with backtracking, under the channel.

Each step the cloud plans one PIBT step (``services.mapf.pibt``) for the agents it can answer
(``view.answer``) whose position it knows. The agents it cannot answer run their local A*; the
cloud predicts their next cell with the same shortest-path rule (``conflicts.shortest_moves``) and
treats it as a moving obstacle (reserved first, never pushed). Agents whose position the cloud
never heard of are ignored. The answer is an action override (one-hot logits).

Defaults (``services.mapf.pibt.Pibt``): priority "aging-distance" (steps since the goal was
assigned minus the remaining distance), the tie-break preferring free cells, and the best of 4
tie-break samples; ``priority="elapsed", samples=1`` is plain lifelong PIBT.
"""
from __future__ import annotations

import time

import numpy as np

from services.mapf.controller import CloudView, one_hot_logits
from services.mapf.grid import Grid
from services.mapf.heuristics import DistanceCache
from services.mapf.pibt import Pibt


class PibtController:
    name = "pibt"
    mode = "override"

    def __init__(self, tau_ms: float = 20.0, avoid_occupied: bool = True, priority: str = "aging-distance",
                 samples: int = 4, **_):
        self.avoid_occupied = bool(avoid_occupied)
        self.priority = priority
        self.samples = int(samples)

    def reset(self, grid: Grid, num_agents: int, cache: DistanceCache, seed: int) -> None:
        self.grid = grid
        self.n = int(num_agents)
        self.core = Pibt(grid, self.n, cache, seed, self.avoid_occupied, self.priority, self.samples)
        self.plan_s: list[float] = []  # whole plan() call per step, distance tables included
        self.tables_step_s: list[float] = []  # of which building distance rows for new goals

    def plan(self, view: CloudView) -> np.ndarray:
        t0 = time.perf_counter()
        tab0 = self.core.tables_s
        core = self.core
        pos, goals, planned, fixed = core.view_inputs(view)
        nxt = core.step(pos, goals, planned, fixed, int(view.t))
        actions = np.zeros(self.n, np.int64)
        pl = np.flatnonzero(planned)
        if len(pl):
            actions[pl] = core.actions(pos, nxt, pl)
        out = one_hot_logits(actions)
        self.plan_s.append(time.perf_counter() - t0)
        self.tables_step_s.append(self.core.tables_s - tab0)
        return out

    def summary(self) -> dict:
        a = np.asarray(self.plan_s) * 1e3
        if not len(a):
            return {"pibt": {"steps": 0}}
        b = a - np.asarray(self.tables_step_s) * 1e3  # planning alone
        return {"pibt": {"steps": len(a), "plan_ms_mean": round(float(b.mean()), 4),
                         "plan_ms_p99": round(float(np.percentile(b, 99)), 4),
                         "run_s": round(float(a.sum()) / 1e3, 4), "tables_s": round(self.core.tables_s, 4)}}
