"""``astar-follow``: Follower's congestion-aware on-board planner alone (no network).

Every step each robot re-plans towards its goal and takes the first move of the plan. A cell's
entering cost is Follower's (Skrynnik et al., AAAI-24, ``follower_cpp/planner.h``):

- **static**: ``max_avg / avg(cell)`` with ``avg`` the cell's mean BFS distance to every other
  cell (:func:`services.mapf.centrality.static_cost`, once per map): central cells cost more;
- **dynamic**: how many times the robot has seen another agent in that cell (its FOV's agents
  channel, one count per step) since its current goal was assigned; reset on a new goal.

The search is bounded so that it fits the edge's per-step budget, for all hosted robots at
once in whole-array NumPy: cost-to-go is exact under the static cost (one cost-weighted field
per goal, :func:`~services.mapf.centrality.weighted_fields`, its heuristic in Follower's A*);
on top, a lookahead of ``horizon`` moves (value iteration on a ``(2*horizon+1)^2`` window
around the robot) adds the dynamic cost: a plan's cost is the exact static-plus-dynamic cost
of its first ``horizon`` moves plus the static cost-to-go from where they end. Dynamic counts
farther than ``horizon`` moves away are not seen by the plan (Follower's unbounded A* sees them).
With no costs (``use_static_cost`` and ``use_dynamic_cost`` off) every plan is a shortest path.

Only what a robot knows is used: the map, its own position and goal, its FOV.
"""
from __future__ import annotations

import numpy as np

from services.mapf.centrality import static_cost, weighted_fields
from services.mapf.controller import Observation
from services.mapf.fields import FieldCache
from services.mapf.grid import Grid

HORIZON = 8
_BLOCKED = np.float32(1e9)  # the logit floor of a move whose cell cannot reach the goal


class AStarFollow:
    name = "astar-follow"
    sample = False
    hidden = None
    horizon = HORIZON
    use_static_cost = True
    use_dynamic_cost = True

    def reset(self, grid: Grid, agent_ids: np.ndarray, cache: FieldCache, seed: int) -> None:
        self.grid = grid
        self.agent_ids = np.asarray(agent_ids, np.int64)
        n, k = len(self.agent_ids), int(self.horizon)
        if k < 1:
            raise ValueError(f"horizon: must be >= 1, got {k}")
        cost = static_cost(grid) if self.use_static_cost else np.where(grid.obstacles.ravel(), np.inf, 1.0)
        self.cost = cost
        # Padded layout (a ``k + 1`` border of blocked cells): a window never leaves the table.
        p = k + 1
        self.pad = p
        self.hp, self.wp = grid.height + 2 * p, grid.width + 2 * p
        size_p = self.hp * self.wp
        rows, cols = np.divmod(np.arange(grid.size), grid.width)
        self._to_pad = (rows + p) * self.wp + cols + p  # map cell -> padded cell
        self._cost_p = np.full(size_p, np.inf, np.float32)
        self._cost_p[self._to_pad] = cost
        self._field = np.full((n, size_p), np.inf, np.float32)  # static cost-to-go, per robot's goal
        self._seen = np.zeros((n, size_p), np.float32)  # dynamic counts since the goal was assigned
        self._goals = np.full(n, -1, np.int64)
        s = 2 * k + 1
        dr, dc = np.divmod(np.arange(s * s), s)
        self._win = (dr - k) * self.wp + (dc - k)  # window offsets around a padded cell
        self._fields: dict[int, np.ndarray] = {}  # goal -> padded static cost-to-go (this process)
        self._fov_offs: dict[int, np.ndarray] = {}

    def _fields_for(self, goals: np.ndarray) -> list[np.ndarray]:
        """Padded static cost-to-go of each goal; those not kept yet in one batched computation.
        The oldest kept fields are dropped past a bound (never one asked for here)."""
        want = np.unique(goals).tolist()
        got = {g: self._fields[g] for g in want if g in self._fields}
        new = [g for g in want if g not in got]
        if new:
            for g, row in zip(new, weighted_fields(self.grid, self.cost, new)):
                f = np.full(self.hp * self.wp, np.inf, np.float32)
                f[self._to_pad] = row
                got[g] = self._fields[g] = f
            while len(self._fields) > max(64, 4 * len(self._goals)):
                self._fields.pop(next(iter(self._fields)))
        return [got[g] for g in goals.tolist()]

    def _observe(self, obs: Observation) -> None:
        """New goals: their fields, counts reset; then this step's sightings counted."""
        changed = np.flatnonzero(obs.goals != self._goals)
        if changed.size:
            self._field[changed] = self._fields_for(obs.goals[changed])
        self._seen[changed] = 0.0
        self._goals = obs.goals.copy()
        if not self.use_dynamic_cost:
            return
        f = obs.fov.shape[-1]
        offs = self._fov_offs.get(f)
        if offs is None:
            dr, dc = np.divmod(np.arange(f * f), f)
            offs = self._fov_offs[f] = (dr - f // 2) * self.wp + (dc - f // 2)
        rows, at = np.nonzero(obs.fov[:, 1].reshape(obs.n, f * f) > 0)  # only in-map cells hold agents
        if rows.size:
            cells = self._to_pad[obs.positions[rows]] + offs[at]
            self._seen.reshape(-1)[rows * self._seen.shape[1] + cells] += 1.0  # (distinct per row)

    def act(self, obs: Observation) -> np.ndarray:
        return self.plan(obs)[0]

    def plan(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        """-> (the moves' logits (n, 5): minus each move's plan cost; ``through`` (n, s+2, s+2):
        the cost of a plan through each cell of the robot's window, an inf ring around it), which
        :func:`plan_path` walks down to draw the plan."""
        n, k = obs.n, int(self.horizon)
        self._observe(obs)
        s = 2 * k + 1
        centre = self._to_pad[obs.positions]
        idx = centre[:, None] + self._win  # (n, s*s) padded cells of each robot's window
        row0 = np.arange(n)[:, None] * self._field.shape[1]
        c = self._cost_p.take(idx)
        if self.use_dynamic_cost:
            c = c + self._seen.take(idx + row0)
        v = self._field.take(idx + row0).reshape(n, s, s)  # depth 0: the static cost-to-go
        c = c.reshape(n, s, s)
        at_goal = (idx == self._to_pad[obs.goals][:, None]).reshape(n, s, s)
        # u: cost of a plan through a cell (enter it, then its cost-to-go); inf ring around the window
        u = np.full((n, s + 2, s + 2), np.inf, np.float32)
        inner = u[:, 1:-1, 1:-1]
        best = np.empty((n, s, s), np.float32)
        for _ in range(k - 1):
            np.add(c, v, out=inner)
            np.minimum(u[:, :-2, 1:-1], u[:, 2:, 1:-1], out=best)
            np.minimum(best, u[:, 1:-1, :-2], out=best)
            np.minimum(best, u[:, 1:-1, 2:], out=best)
            v = np.where(at_goal, np.float32(0.0), best)
        np.add(c, v, out=inner)
        # Moves' plan costs from the window's centre: stay, up, down, left, right (action order).
        q = np.stack([inner[:, k, k], inner[:, k - 1, k], inner[:, k + 1, k], inner[:, k, k - 1],
                      inner[:, k, k + 1]], axis=1)
        return np.negative(np.minimum(q, _BLOCKED)), u


def plan_path(through: np.ndarray, fov: int) -> np.ndarray:
    """The plan drawn in the robot's FOV (n, fov, fov), 1 on the cells it enters: from the
    window's centre, each time the neighbour whose plan through it costs least, for as many moves
    as the window has (``horizon``); a walk stops where no neighbour is cheaper than the cell it is
    on (the goal, or a plan that waits), and cells outside the FOV are not drawn."""
    n, s2 = through.shape[0], through.shape[1]
    k = (s2 - 2) // 2  # the window's centre, in the ringed array's coordinates minus one
    r = np.full(n, k + 1, np.int64)
    c = np.full(n, k + 1, np.int64)
    rows = np.arange(n)
    out = np.zeros((n, fov, fov), np.float32)
    half = fov // 2
    here = through[rows, r, c]
    live = np.ones(n, bool)
    for _ in range(k):
        nb = np.stack([through[rows, r - 1, c], through[rows, r + 1, c], through[rows, r, c - 1],
                       through[rows, r, c + 1]], axis=1)
        best = nb.argmin(1)
        cost = nb[rows, best]
        live &= np.isfinite(cost) & (cost < here)
        if not live.any():
            break
        r = np.where(live, r + np.array([-1, 1, 0, 0])[best], r)
        c = np.where(live, c + np.array([0, 0, -1, 1])[best], c)
        here = np.where(live, cost, here)
        dr, dc = r - (k + 1), c - (k + 1)
        inside = live & (np.abs(dr) <= half) & (np.abs(dc) <= half)
        out[rows[inside], dr[inside] + half, dc[inside] + half] = 1.0
    return out
