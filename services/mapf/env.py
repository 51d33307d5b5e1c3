"""The lifelong MAPF environment: ``reset`` / ``step`` over all agents at once.

Ground truth lives here (the world service wraps this class; batch mode calls it directly).

Decisions recorded here (DESIGN.md leaves them to us):

- **Starts** without a scenario: distinct free cells drawn uniformly (seeded) among cells whose
  connected component has at least two cells, so every agent can be given a goal.
- **Goals** without a scenario: uniform over the agent's connected component minus its own
  cell (one draw per reassignment, seeded). Goals need not be distinct across agents: in a
  lifelong warehouse two orders may be picked at one shelf.
- **Scenario task list** (a MovingAI ``.scen``): agent i starts at entry i's start with entry
  i's goal; later tasks come from one shared queue, entries N, N+1, ... in order of completion
  (agents completing in the same step are served in id order), wrapping around at the end. An
  entry whose goal is the agent's own cell or outside its component is skipped.
- **Randomness**: three seeded streams, drawn in fixed amounts per step whatever happens
  (kernel: 3 uniforms per agent; goals: one uniform per reassignment), so the same seed gives
  the same trajectory in batch and in service mode.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import rng as streams
from .grid import ConfigError, Grid, MapError
from .heuristics import DistanceCache
from .kernel import EVENT_NAMES, WAIT_NAMES, actions_valid, step_all
from .movingai import ScenEntry
from .controller import Observation
from .observe import PaddedMaps, observe_all


@dataclass
class EnvConfig:
    agents: int = 64
    steps: int = 128  # horizon H
    seed: int = 0
    fov: int = 7
    eps: tuple[float, float, float] = (0.05, 0.05, 0.0)  # (stay, side, back)

    def validate(self, grid: Grid | None = None) -> "EnvConfig":
        if not isinstance(self.agents, (int, np.integer)) or self.agents <= 0:
            raise ConfigError(f"agents: must be a positive integer, got {self.agents}")
        if not isinstance(self.steps, (int, np.integer)) or self.steps < 0:
            raise ConfigError(f"steps: must be a non-negative integer, got {self.steps}")
        if self.fov < 1 or self.fov % 2 == 0:
            raise ConfigError(f"fov: must be a positive odd integer, got {self.fov}")
        if len(self.eps) != 3:
            raise ConfigError("eps: needs three values (stay, side, back)")
        for name, v in zip(("eps_stay", "eps_side", "eps_back"), self.eps):
            if not (0.0 <= float(v) <= 1.0) or v != v:
                raise ConfigError(f"{name}: must be in [0, 1], got {v}")
        if sum(self.eps) > 1.0 + 1e-12:
            raise ConfigError(f"eps: stay + side + back must be <= 1, got {sum(self.eps):g}")
        if grid is not None:
            usable = int(grid.component_size[grid.component_size >= 2].sum())
            if self.agents > usable:
                raise ConfigError(f"agents: {self.agents} agents do not fit on map {grid.name} "
                                  f"({usable} usable free cells)")
        return self


@dataclass
class StepInfo:
    """What one step did, per agent (all arrays (N,))."""

    t: int  # the step just executed (0-based)
    actions: np.ndarray  # intents
    moved: np.ndarray  # bool
    events: np.ndarray  # uint8 bit mask (kernel.EV_*)
    wait: np.ndarray  # uint8 wait cause (kernel.WAIT_*)
    completed: np.ndarray  # bool: reached its goal this step (and got a new one)
    new_goals: np.ndarray  # int64 goals after reassignment


@dataclass
class Episode:
    """Running totals (a metrics wrapper composes these from StepInfo).

    ``counts`` holds the event counts (one per ``EVENT_NAMES`` bit) followed by one count per
    ``WAIT_NAMES`` entry; the compiled step updates it in place, and ``event_counts`` /
    ``wait_counts`` read it as dicts.
    """

    completed: int = 0
    counts: np.ndarray = field(default_factory=lambda: np.zeros(len(EVENT_NAMES) + len(WAIT_NAMES), np.int64))

    @property
    def event_counts(self) -> dict:
        return {k: int(self.counts[b]) for b, k in enumerate(EVENT_NAMES)}

    @property
    def wait_counts(self) -> dict:
        off = len(EVENT_NAMES)
        return {k: int(self.counts[off + w]) for w, k in enumerate(WAIT_NAMES) if w > 0}


class LifelongEnv:
    def __init__(self, grid: Grid, config: EnvConfig, scen: list[ScenEntry] | None = None,
                 cache: DistanceCache | None = None):
        self.grid = grid
        self.config = config.validate(grid)
        self.scen = scen
        self.cache = cache if cache is not None else DistanceCache(grid)
        self.n = int(config.agents)
        self._nbr = grid.neighbors
        self._obstacles = grid.obstacles
        # Cells of each component, for O(1) uniform goal draws.
        comp = grid.component
        free = np.flatnonzero(comp >= 0)
        order = free[np.argsort(comp[free], kind="stable")]
        self._comp_cells = order
        self._comp_start = np.concatenate([[0], np.cumsum(grid.component_size)])
        self._rank = np.full(grid.size, -1, np.int64)  # position of a cell inside its component's list
        self._rank[order] = np.arange(len(order)) - self._comp_start[comp[order]]
        if scen is not None and len(scen) < self.n:
            raise ConfigError(f"agents: scenario has {len(scen)} entries, fewer than {self.n} agents")
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> Observation:
        seed = int(self.config.seed)
        self._rng_kernel = np.random.default_rng([seed, streams.ENV_KERNEL])
        self._u_block = np.empty((0, 3, self.n))
        self._u_next = 0
        self._rng_goals = np.random.default_rng([seed, streams.ENV_GOALS])
        self.t = 0
        self.episode = Episode()
        n, g = self.n, self.grid
        if self.scen is None:
            ok = np.flatnonzero((g.component >= 0) & (g.component_size[np.maximum(g.component, 0)] >= 2))
            starts = np.random.default_rng([seed, streams.ENV_STARTS]).choice(ok, size=n, replace=False)
            self.pos = starts.astype(np.int64)
            self.goals = np.empty(n, np.int64)
            self._assign_random_goals(np.arange(n))
            self._next_task = 0
        else:
            self.pos = np.array([g.cell(*e.start) for e in self.scen[:n]], np.int64)
            if len(np.unique(self.pos)) != n:
                raise ConfigError("scen: two agents share a start cell among the first entries")
            self.goals = np.array([g.cell(*e.goal) for e in self.scen[:n]], np.int64)
            same = self.goals == self.pos
            bad = g.component[self.goals] != g.component[self.pos]
            if bad.any():
                raise MapError(f"scen: entry {int(np.flatnonzero(bad)[0])}: goal unreachable from its start")
            self._next_task = n
            if same.any():
                self._assign_scen_goals(np.flatnonzero(same))
        self.occ = np.full(g.size, -1, np.int64)
        self.occ[self.pos] = np.arange(n)
        self._scratch = np.full(g.size, -1, np.int64)
        self._fov_size = int(self.config.fov)
        self._pad = PaddedMaps(self._obstacles, self._fov_size // 2)
        # Each agent's distance field, laid out padded for the observation kernel.
        self._goal_pad = self._pad.empty_fields(n)
        self._refresh_fields(np.arange(n))
        self._eps = tuple(float(e) for e in self.config.eps)
        self._agent_ids = np.arange(n, dtype=np.int64)
        return self.observe()

    def set_state(self, pos, goals, t: int | None = None) -> None:
        """Put the agents at ``pos`` with ``goals`` (flat cells), e.g. the state of another
        simulator that steps them (``services.experiments.pogema``); the distance fields of
        changed goals are refreshed, so :meth:`observe` sees exactly this state."""
        pos = np.asarray(pos, np.int64).reshape(-1)
        goals = np.asarray(goals, np.int64).reshape(-1)
        if pos.shape != (self.n,) or goals.shape != (self.n,):
            raise ValueError(f"set_state: expected {self.n} positions and goals, got {pos.shape} and {goals.shape}")
        if len(np.unique(pos)) != self.n or self._obstacles.ravel()[pos].any() or self._obstacles.ravel()[goals].any():
            raise ValueError("set_state: positions must be distinct free cells, goals free cells")
        changed = np.flatnonzero(goals != self.goals)
        self.pos = pos.copy()
        self.goals = goals.copy()
        self.occ[:] = -1
        self.occ[self.pos] = np.arange(self.n)
        self._refresh_fields(changed)
        if t is not None:
            self.t = int(t)

    def _refresh_fields(self, agents: np.ndarray) -> None:
        for i in agents:
            self._pad.set_field(self._goal_pad[i], self.cache.field(self.goals[i]))

    def _assign_random_goals(self, agents: np.ndarray) -> None:
        u = self._rng_goals.random(len(agents))
        cur = self.pos[agents]
        comp = self.grid.component[cur]
        size = self.grid.component_size[comp]
        idx = np.minimum((u * (size - 1)).astype(np.int64), size - 2)
        idx += idx >= self._rank[cur]  # skip the agent's own cell
        self.goals[agents] = self._comp_cells[self._comp_start[comp] + idx]

    def _assign_scen_goals(self, agents: np.ndarray) -> None:
        g, m = self.grid, len(self.scen)
        for i in agents:  # one agent per completion: rare, not per step
            for _ in range(m):
                e = self.scen[self._next_task % m]
                self._next_task += 1
                c = g.cell(*e.goal)
                if c != self.pos[i] and g.component[c] == g.component[self.pos[i]]:
                    self.goals[i] = c
                    break
            else:
                raise MapError(f"scen: no task in the scenario is reachable for agent {i}")

    # ------------------------------------------------------------------ dynamics
    def step(self, actions: np.ndarray) -> StepInfo:
        actions = np.asarray(actions, dtype=np.int64)
        if actions.shape != (self.n,):
            raise ValueError(f"actions: expected shape ({self.n},), got {actions.shape}")
        if not actions_valid(actions):
            raise ValueError("actions: each action must be in 0..4 (stay, up, down, left, right)")
        u = self._kernel_uniforms()
        e0, e1, e2 = self._eps
        # The compiled step updates occ and the episode counts in place and returns fresh arrays
        # (self.pos is replaced, never written in place).
        self.pos, moved, events, wait, completed, nc = step_all(
            self.pos, actions, self.goals, u, self._nbr, e0, e1, e2, self.occ, self._scratch, self.episode.counts)
        if nc:
            done = np.flatnonzero(completed)
            if self.scen is None:
                self._assign_random_goals(done)
            else:
                self._assign_scen_goals(done)
            self._refresh_fields(done)
            self.episode.completed += int(nc)
        info = StepInfo(self.t, actions, moved, events, wait, completed, self.goals.copy())
        self.t += 1
        return info

    def _kernel_uniforms(self) -> np.ndarray:
        """The (3, N) kernel uniforms of this step. Drawn ahead in blocks of steps: a block of B
        steps is exactly the stream of B per-step draws of (3, N), so the trajectory is unchanged."""
        if self._u_next >= self._u_block.shape[0]:
            b = max(1, min(64, 16384 // max(1, 3 * self.n)))
            self._u_block = self._rng_kernel.random((b, 3, self.n))
            self._u_next = 0
        u = self._u_block[self._u_next]
        self._u_next += 1
        return u

    @property
    def goal_dist(self) -> np.ndarray:
        """(N, H*W) int32: each agent's distance field to its current goal (a copy)."""
        p = self._pad
        return self._goal_pad.reshape(self.n, p.hp, p.wp)[:, p.r:p.r + p.h, p.r:p.r + p.w].reshape(self.n, -1)

    @property
    def done(self) -> bool:
        return self.t >= self.config.steps

    def observe(self, agents: np.ndarray | None = None) -> Observation:
        g = self.grid
        fov, mask, goal_vec, coords, ptr, peers, peer_pos, pos, goals = observe_all(
            self.pos, self.goals, self._goal_pad, self._pad.obs, self._pad.occ, g.height, g.width,
            self._fov_size, self._nbr)
        obs = Observation(self.t, self._agent_ids.copy(), pos, goals, fov, goal_vec, coords, mask, ptr, peers,
                          peer_pos)
        return obs if agents is None else obs.subset(agents)

    @property
    def throughput(self) -> float:
        return self.episode.completed / max(self.t, 1)
