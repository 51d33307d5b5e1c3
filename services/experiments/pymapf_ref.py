"""pymapf 0.9.0's reference PIBT (``pymapf.algorithms.pibt.pibt_step``) as a cloud controller.

``cdc bench pibt`` compares our compiled PIBT with it. Wrapped in the cloud-controller interface
(``plan(view) -> logits``), it runs through the very episode loop ours runs through (the batch
runner, ``services.runner.batch.BatchRun``, with the cloud link on an ideal channel at r_ch = 1),
so both planners see the same instance, the same view and the same execution.

Priorities as in pymapf's own PIBT solver: steps away from the goal plus a fixed per-agent offset
``i / (N + 1)``, reset when a new goal is seen; distance tables with pymapf's ``distance_table``,
one per new goal, timed apart from planning (``tables_s``); ``plan_s`` times ``pibt_step`` alone.
When ``pibt_step`` finds no solution every agent stays (counted in ``failures``).

pymapf is installed by ``make setup`` (``pip install --no-deps pymapf==0.9.0``: its core has no
dependencies). It is a benchmark reference, not a dependency of the product.
"""
from __future__ import annotations

import random
import time

import numpy as np

from services.mapf.controller import CloudView, one_hot_logits
from services.mapf.grid import Grid

PYMAPF_VERSION = "0.9.0"


class ReferenceMissing(RuntimeError):
    """The benchmark's reference cannot be run (never silently skipped)."""


def load_pymapf():
    """The three pymapf functions the reference needs; ``ReferenceMissing`` when pymapf is absent."""
    try:
        from pymapf.algorithms.pibt import pibt_step
        from pymapf.algorithms.search import distance_table
        from pymapf.core.grid import GridMap
    except ImportError as e:
        raise ReferenceMissing(
            f"reference: pymapf {PYMAPF_VERSION} is not installed ({e}); `make setup` installs it "
            f"(.venv/bin/python -m pip install --no-deps pymapf=={PYMAPF_VERSION}), or pass --no-reference") from None
    return pibt_step, distance_table, GridMap


class PymapfPibt:
    """pymapf's ``pibt_step`` behind the cloud-controller interface (all agents planned)."""

    name = "pymapf-pibt"
    mode = "override"

    def __init__(self, **_):
        self._pibt_step, self._distance_table, self._GridMap = load_pymapf()

    def reset(self, grid: Grid, num_agents: int, cache, seed: int) -> None:
        self.grid = grid
        self.n = int(num_agents)
        self.gm = self._GridMap(grid.obstacles.astype(int).tolist())
        self.names = [f"a{i}" for i in range(self.n)]
        self.base = {nm: i / (self.n + 1) for i, nm in enumerate(self.names)}
        self.prio = dict(self.base)
        self.tables: dict = {}
        self.goals_rc: dict = {}
        self.rng = random.Random(seed)
        self.tables_s = 0.0
        self.plan_s: list[float] = []
        self.failures = 0

    def _distance(self, name, cell):
        return self.tables[name].get(cell, float("inf"))

    def plan(self, view: CloudView) -> np.ndarray:
        w = self.grid.width
        pos = np.asarray(view.positions, np.int64)
        t0 = time.perf_counter()
        for i, nm in enumerate(self.names):
            g = (int(view.goals[i]) // w, int(view.goals[i]) % w)
            if self.goals_rc.get(nm) != g:
                self.goals_rc[nm] = g
                self.tables[nm] = self._distance_table(self.gm, g)
                self.prio[nm] = self.base[nm]
        self.tables_s += time.perf_counter() - t0
        positions = {nm: (int(pos[i]) // w, int(pos[i]) % w) for i, nm in enumerate(self.names)}
        t0 = time.perf_counter()
        nxt = self._pibt_step(self.gm, self.names, positions, self.goals_rc, self.prio, self._distance, rng=self.rng)
        self.plan_s.append(time.perf_counter() - t0)
        actions = np.zeros(self.n, np.int64)
        if nxt is None:
            self.failures += 1
        else:
            cells = np.array([nxt[nm][0] * w + nxt[nm][1] for nm in self.names], np.int64)
            hit = self.grid.neighbors[pos] == cells[:, None]
            actions = np.argmax(hit, axis=1).astype(np.int64)
        for nm in self.names:
            self.prio[nm] += 1  # goals reached are reset above, when the new goal is seen
        return one_hot_logits(actions)

    def summary(self) -> dict:
        return {"pymapf": {"steps": len(self.plan_s), "failures": self.failures, "tables_s": round(self.tables_s, 4)}}
