"""The one interface every controller implements: observations in, per-agent action logits out.

Two roles share it:

- an **edge controller** runs on board; it sees only an :class:`Observation` of the agents it
  hosts (its own position, goal, FOV, legality mask) plus the static map, and may carry a
  per-agent recurrent state (``hidden``, shape ``(n, d_h)``) that the UL packet includes;
- a **cloud controller** sees only a :class:`CloudView`: the cloud's belief, built from
  delivered UL packets (stale between deliveries), the goals the task manager assigned, and
  which agents it can answer this step. It returns logits for those agents, applied as an
  *override* (``mode = "override"``: the cloud action replaces the local one when the DL
  arrives) or a *residual* (``mode = "residual"``: added to the local logits).

Logits are float arrays ``(n, 5)`` over :data:`services.mapf.grid.ACTIONS`; illegal actions are
masked to ``-inf`` by :func:`select_actions` (the paper's masked softmax), never by the caller.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from .grid import Grid
from .fields import FieldCache

NEG_INF = np.float32(-np.inf)


@dataclass
class Observation:
    """Egocentric observations of ``n`` agents at step ``t`` (rows follow ``agent_ids``)."""

    t: int
    agent_ids: np.ndarray  # (n,) int64, global agent ids
    positions: np.ndarray  # (n,) int64 flat cells (the robot's own localisation)
    goals: np.ndarray  # (n,) int64 flat cells (the current task)
    fov: np.ndarray  # (n, 3, F, F) float32: obstacles (outside = 1), other agents, guide
    goal_vec: np.ndarray  # (n, 2) float32: (goal - pos) / max(H, W), as (drow, dcol)
    coords: np.ndarray  # (n, 2) float32: pos / (H-1, W-1)
    mask: np.ndarray  # (n, 5) bool legality mask
    # FOV peers: for each hosted agent, the global ids of other agents inside its FOV
    # (CSR layout: peers[peer_ptr[k]:peer_ptr[k+1]] belong to row k). Builds UL packets.
    peer_ptr: np.ndarray = field(default_factory=lambda: np.zeros(1, np.int64))
    peers: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    peer_pos: np.ndarray | None = None  # flat cells of those peers (as sensed in the FOV)

    @property
    def n(self) -> int:
        return int(self.agent_ids.shape[0])

    def slice(self, start: int, stop: int) -> "Observation":
        """Rows ``start:stop`` (a contiguous block, as edge processes host): views, no gathers."""
        a, b = int(self.peer_ptr[start]), int(self.peer_ptr[stop])
        return Observation(self.t, self.agent_ids[start:stop], self.positions[start:stop], self.goals[start:stop],
                           self.fov[start:stop], self.goal_vec[start:stop], self.coords[start:stop],
                           self.mask[start:stop], self.peer_ptr[start:stop + 1] - a, self.peers[a:b],
                           None if self.peer_pos is None else self.peer_pos[a:b])

    def subset(self, rows: np.ndarray) -> "Observation":
        rows = np.asarray(rows, dtype=np.int64)
        starts, ends = self.peer_ptr[rows], self.peer_ptr[rows + 1]
        counts = ends - starts
        ptr = np.zeros(len(rows) + 1, np.int64)
        np.cumsum(counts, out=ptr[1:])
        idx = np.concatenate([np.arange(s, e) for s, e in zip(starts, ends)]).astype(np.int64) \
            if len(rows) else np.zeros(0, np.int64)
        return Observation(self.t, self.agent_ids[rows], self.positions[rows], self.goals[rows], self.fov[rows],
                           self.goal_vec[rows], self.coords[rows], self.mask[rows], ptr, self.peers[idx],
                           None if self.peer_pos is None else self.peer_pos[idx])


@dataclass
class CloudView:
    """What the cloud knows at step ``t``. Never ground truth: positions come from UL packets."""

    t: int
    positions: np.ndarray  # (N,) int64: last reported cell per agent, -1 if never reported
    last_seen: np.ndarray  # (N,) int64: step of that report, -1 if never
    goals: np.ndarray  # (N,) int64: current goals (the cloud is the task manager)
    reported: np.ndarray  # (N,) bool: position refreshed by a UL delivered this step
    answer: np.ndarray  # (N,) bool: agents the cloud may send a DL to this step (DL-granted)
    hidden: np.ndarray | None = None  # (N, d_h) float32 last reported hidden states, if any
    # (N,) int64 pre-sampled local intents reported by this step's intents ULs, -1 where none
    # arrived (None: a view built without a belief); for a planner that treats them as moving obstacles
    intents: np.ndarray | None = None


@runtime_checkable
class EdgeController(Protocol):
    name: str
    sample: bool  # True: actions are sampled from softmax(logits); False: argmax

    def reset(self, grid: Grid, agent_ids: np.ndarray, cache: FieldCache, seed: int) -> None: ...

    def act(self, obs: Observation) -> np.ndarray: ...


@runtime_checkable
class CloudController(Protocol):
    name: str
    mode: str  # "override" | "residual"

    def reset(self, grid: Grid, num_agents: int, cache: FieldCache, seed: int) -> None: ...

    def plan(self, view: CloudView) -> np.ndarray:
        """(N, 5) logits; only rows with ``view.answer`` are used."""
        ...


def masked(logits: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return np.where(mask, logits, NEG_INF).astype(np.float32, copy=False)


def select_actions(logits: np.ndarray, mask: np.ndarray, sample: bool = False,
                   uniforms: np.ndarray | None = None) -> np.ndarray:
    """Masked action selection. Greedy: first maximal legal logit. Sampling: inverse CDF of the
    masked softmax with the given per-agent uniforms (so randomness stays with the caller's
    seeded stream). Stay is always legal, so a row never has zero mass."""
    z = masked(np.asarray(logits, dtype=np.float32), mask)
    if not sample:
        return np.argmax(z, axis=1).astype(np.int64)
    if uniforms is None:
        raise ValueError("sampling needs per-agent uniforms from a seeded stream")
    z = z - z.max(axis=1, keepdims=True)
    p = np.exp(z)
    cdf = np.cumsum(p, axis=1)
    cdf /= cdf[:, -1:]
    return np.minimum((cdf < uniforms[:, None]).sum(axis=1), 4).astype(np.int64)


def combine(local: np.ndarray, cloud: np.ndarray, delivered: np.ndarray, mode: str) -> np.ndarray:
    """Final logits: local where no DL arrived; cloud override or local + residual where it did."""
    if mode == "override":
        return np.where(delivered[:, None], cloud, local)
    if mode == "residual":
        return np.where(delivered[:, None], local + cloud, local)
    raise ValueError(f"unknown cloud controller mode {mode!r}")


def one_hot_logits(actions: np.ndarray, n_actions: int = 5) -> np.ndarray:
    """Logits that make ``select_actions`` return ``actions`` (0 for the action, -1e9 elsewhere)."""
    out = np.full((len(actions), n_actions), -1e9, dtype=np.float32)
    out[np.arange(len(actions)), np.asarray(actions, dtype=np.int64)] = 0.0
    return out
