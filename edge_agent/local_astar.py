"""``local-astar``: the paper's purely local A* controller (no communication).

Each robot follows a shortest path to its goal using only what it has on board: the static
map (hence exact BFS distance fields, which are the A* path and heuristic at once), its own
position and goal, its FOV and its own recent history. Among the moves that make progress it
prefers one whose cell is not occupied by an agent it sees. A robot that tried to move and has
not moved for ``STUCK_STEPS`` steps (a head-on deadlock that arbitration keeps cancelling)
sidesteps to a random free cell in view with probability ``ESCAPE_P``, the classic local
deadlock breaker. Randomness comes from uniforms keyed by (seed, step, agent id),
so the result does not depend on how agents are split over edge processes.
"""
from __future__ import annotations

import numpy as np

from services.mapf.grid import Grid
from services.mapf.fields import UNREACHABLE, FieldCache
from services.mapf.controller import Observation
from services.mapf.rng import EDGE_ESCAPE, keyed_uniforms

# Penalty (in path steps) for a progress move into a cell where the FOV shows an agent: enough to
# prefer an equally short free move, too little to prefer waiting or a detour.
OCCUPIED_PENALTY = 0.25
# Waiting is ranked between progress (d-1) and retreat (d+1).
STAY_COST = 0.5
STUCK_STEPS = 2
_STAY_VEC = np.array([STAY_COST, 0, 0, 0, 0], np.float32)
_PENALTY_VEC = np.array([0, OCCUPIED_PENALTY, OCCUPIED_PENALTY, OCCUPIED_PENALTY, OCCUPIED_PENALTY], np.float32)
ESCAPE_P = 0.5


_CROSS: dict[int, np.ndarray] = {}


def _centre_cross(fov: int) -> np.ndarray:
    """Flat indices, in one agent's (channels, F, F) FOV, of the agents channel at the centre
    and its up, down, left, right neighbours (the action order)."""
    idx = _CROSS.get(fov)
    if idx is None:
        f = fov // 2
        rows, cols = np.array([f, f - 1, f + 1, f, f]), np.array([f, f, f, f - 1, f + 1])
        idx = _CROSS[fov] = fov * fov + rows * fov + cols  # channel 1: other agents
    return idx


class LocalAStar:
    name = "local-astar"
    sample = False
    hidden = None
    occupancy_penalty = True  # prefer a free progress cell among equally short ones
    deadlock_escape = True  # sidestep after STUCK_STEPS failed moves

    def reset(self, grid: Grid, agent_ids: np.ndarray, cache: FieldCache, seed: int) -> None:
        self.grid = grid
        self.cache = cache
        self.agent_ids = np.asarray(agent_ids, dtype=np.int64)
        n = len(self.agent_ids)
        self._goals = np.full(n, -1, np.int64)
        # Distances as float32 with one extra "sink" cell at index H*W holding UNREACHABLE:
        # neighbors outside the map or blocked point at the sink, so one gather gives each move's
        # cost (float32 holds every grid distance and 2**30 exactly).
        self._dist = np.full((n, grid.size + 1), UNREACHABLE, np.float32)
        self._moves = np.where(grid.neighbors < 0, grid.size, grid.neighbors)
        self._seed = int(seed)
        self._last_pos = np.full(n, -1, np.int64)
        self._last_move = np.zeros(n, bool)
        self._stuck = np.zeros(n, np.int64)
        self._offs = np.arange(n)[:, None] * (grid.size + 1)  # row starts in the flattened _dist
        self._goals_key = self._goals.tobytes()

    def _refresh(self, goals: np.ndarray) -> None:
        key = goals.tobytes()  # (most steps: no new goal, one compare of a few bytes)
        if key != self._goals_key:
            for k in np.flatnonzero(goals != self._goals):
                self._dist[k, :-1] = self.cache.field(goals[k])
            self._goals = goals.copy()
            self._goals_key = key

    def act(self, obs: Observation) -> np.ndarray:
        # Few, whole-array operations: an edge runs this for a handful of agents per step, so
        # the count of NumPy calls, not their size, is what it costs (each gather below is one
        # flat ``take``, cheaper than a multi-index).
        n = obs.n
        self._refresh(obs.goals)
        moves = self._moves[obs.positions]  # (n, 5): target cell of each action, the sink if blocked
        offs = self._offs if len(self._offs) == n else np.arange(n)[:, None] * self._dist.shape[1]
        d = self._dist.take(moves + offs)  # each move's distance to go (UNREACHABLE if blocked)
        f = obs.fov.shape
        occupied = obs.fov.reshape(n, f[1] * f[2] * f[3]).take(_centre_cross(f[-1]), axis=1) > 0
        d += _STAY_VEC + _PENALTY_VEC * occupied if self.occupancy_penalty else _STAY_VEC  # the centre is never "occupied"
        # Deadlock escape from the robot's own history.
        same = (obs.positions == self._last_pos) & self._last_move
        self._stuck += 1
        self._stuck *= same
        if self.deadlock_escape and self._stuck.max(initial=0) >= STUCK_STEPS:  # (the draw is keyed: skipping it when nobody is stuck changes nothing)
            stuck = self._stuck >= STUCK_STEPS
            u = keyed_uniforms(self._seed, EDGE_ESCAPE, obs.t, obs.agent_ids, 5)
            escape = stuck & (u[:, 0] < ESCAPE_P)
            if escape.any():
                free = (moves[escape] < self.grid.size) & ~occupied[escape]
                free[:, 0] = False
                pick = np.where(free, u[escape], -1.0)
                pick[:, 0] = -1.0
                choice = np.argmax(pick, axis=1)
                has = free.any(axis=1)
                rows_e = np.flatnonzero(escape)[has]
                d[rows_e, choice[has]] = -1e6  # chosen sidestep wins the argmax of -d
        logits = np.negative(d, out=d)
        # The greedy choice (first best legal move) feeds the robot's own history.
        self._last_move = np.where(obs.mask, logits, -np.inf).argmax(axis=1) != 0
        self._last_pos = obs.positions.copy()
        return logits


class AStarPlain(LocalAStar):
    """``astar-plain``: the paper's local A* baseline exactly: the next move along the
    precomputed shortest path (first best move in action order), no occupancy penalty, no
    deadlock escape. ``local-astar`` is the stronger baseline built on it."""

    name = "astar-plain"
    occupancy_penalty = False
    deadlock_escape = False
