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
from typing import Callable, Protocol, runtime_checkable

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
    """An on-board controller: the policy every robot runs on its own observation.

    **Receives** an :class:`Observation` of the agents one edge hosts (in batch mode every
    agent; in service mode the contiguous block of one edge process): their ids, own cells,
    goals, egocentric FOV tensors, goal vectors, coordinates, legality masks and the ids and
    cells of the peers inside each FOV. Never the other agents' goals, never the cloud's view:
    what the cloud sends comes back only as the DL, which the edge applies to these logits
    after :meth:`act` (``combine``: replaced in ``override`` mode, added in ``residual`` mode).

    **Returns** from :meth:`act` float logits ``(obs.n, 5)`` over :data:`~services.mapf.grid.ACTIONS`
    (stay, up, down, left, right), one row per row of ``obs``; finite or ``-inf`` (never NaN or
    ``+inf``). Illegal moves need not be masked: :func:`select_actions` masks them, then takes
    the argmax (``sample = False``) or samples the masked softmax with seeded uniforms keyed by
    (seed, step, agent) (``sample = True``), so the result does not depend on how agents are
    split over processes. A controller that decides actions directly returns
    :func:`one_hot_logits` of them. A wrong-shaped, non-numeric or NaN return, or an exception,
    ends the run with a one-line :class:`ControllerError` naming the controller.

    **State.** :meth:`reset` is called once per episode (and again when an edge process
    restarts) with the map, the global ids of the agents this instance hosts (in row order),
    a distance-field cache and the run's seed. A recurrent controller also sets
    ``hidden_dim = d_h`` and offers ``hidden_of_rows(obs) -> (obs.n, d_h) float32`` (its h_t
    after :meth:`act`): that is the UL payload beside positions (int8 on the air, so each
    granted UL grows by ``d_h`` bytes per agent it reports) and what FOV peers hear over d2d.
    Without ``hidden_dim`` (or 0) the UL carries positions only. Optional ``hidden`` (a
    property, ``(n, d_h)``) lets recorders see the state; nothing else is read.
    """

    name: str
    sample: bool  # True: actions are sampled from softmax(logits); False: argmax

    def reset(self, grid: Grid, agent_ids: np.ndarray, cache: FieldCache, seed: int) -> None:
        """Start an episode on ``grid`` for the agents ``agent_ids`` (the rows :meth:`act` gets)."""
        ...

    def act(self, obs: Observation) -> np.ndarray:
        """``(obs.n, 5)`` float logits for the rows of ``obs`` (see the class docstring)."""
        ...


@runtime_checkable
class CloudController(Protocol):
    """The cloud side: plans for the whole fleet from what reached it over the UL.

    **Receives** a :class:`CloudView` per step: the last reported cell of every agent (``-1``
    never reported) and the step of that report (``last_seen``: stale between UL deliveries;
    a sender reports itself and its FOV peers), which agents were refreshed this step
    (``reported``), every agent's current goal (the cloud is the task manager), the last
    uploaded hidden states when the edge controller has them (``hidden``, ``(N, d_h)``), and
    ``answer``: the agents the channel granted a DL this step. Never ground truth.

    **Returns** from :meth:`plan` float logits ``(N, 5)``, one row per agent; only the rows with
    ``view.answer`` are sent, one DL packet per answered agent carrying its own row and those of
    the peers it reported. With ``mode = "override"`` the DL carries actions (the row's argmax,
    one byte per agent) that replace the local choice; with ``mode = "residual"`` it carries the
    row as logits (shifted so the row's maximum is 0, floored at -32, int8 per action plus a
    float32 scale per row: 72 bit per agent) added to the edge's local logits. A DL that
    misses its deadline, or is lost, leaves the local logits alone. Returned rows must be finite
    or ``-inf`` (a residual: finite); a wrong shape, NaN or an exception ends the run with a
    one-line :class:`ControllerError` naming the controller.

    **Options** a class may add: ``allocates = True`` with ``dl_scores() -> (N,)`` (the channel
    then grants the DL to the top-scored candidates instead of by SNR); ``configure(run)`` to
    read the run's radio settings; ``hidden_dim`` to size the belief's hidden states;
    ``warm_tables()`` for per-map tables built before step 0; ``summary() -> dict`` for the
    run's final report. The constructor takes keyword ``tau_ms`` (the DL deadline).
    """

    name: str
    mode: str  # "override" | "residual"

    def reset(self, grid: Grid, num_agents: int, cache: FieldCache, seed: int) -> None:
        """Start an episode on ``grid`` with agents ``0 .. num_agents - 1``."""
        ...

    def plan(self, view: CloudView) -> np.ndarray:
        """(N, 5) logits; only rows with ``view.answer`` are used."""
        ...


class ControllerError(ValueError):
    """A controller failed at run time (raised, or returned something that is not its logits):
    one line naming the controller and what was wrong."""


def controller_name(ctl) -> str:
    """``'name' (module:Class)``: how errors name a controller instance."""
    cls = type(ctl)
    return f"{getattr(ctl, 'name', cls.__name__)!r} ({cls.__module__}:{cls.__qualname__})"


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0]}" if text else type(e).__name__


def _who(who) -> str:
    return who() if callable(who) else who


def checked_logits(out, rows: int, who: "str | Callable[[], str]", rows_used: np.ndarray | None = None) -> np.ndarray:
    """``out`` as float32 ``(rows, 5)`` logits, or :class:`ControllerError` saying what is wrong
    with it (``who`` names the controller and the call; a function giving the name is called only
for an error, so the check costs a few microseconds a step). ``rows_used``: a bool mask of the rows
    that are read (the cloud's answered agents); only they are checked for NaN / ``+inf``."""
    try:
        arr = np.asarray(out)
    except Exception as e:  # noqa: BLE001 - anything the plugin returned
        raise ControllerError(f"{_who(who)}: returned {type(out).__name__}, not an array ({_first_line(e)})") from None
    if arr.shape == (rows,) and rows != 5:
        raise ControllerError(f"{_who(who)}: returned shape {arr.shape} (actions?), expected ({rows}, 5) logits "
                              f"over the 5 actions (one_hot_logits(actions) turns actions into logits)")
    if arr.shape != (rows, 5):
        raise ControllerError(f"{_who(who)}: returned shape {arr.shape}, expected ({rows}, 5) logits "
                              f"over the 5 actions")
    if arr.dtype.kind not in "fiu":
        raise ControllerError(f"{_who(who)}: returned dtype {arr.dtype}, expected float logits")
    arr = arr.astype(np.float32, copy=False)
    used = arr if rows_used is None else arr[rows_used]
    total = float(used.sum())  # NaN or +inf iff an entry is NaN or +inf (-inf + inf is NaN): one pass
    if total != total or total == np.inf:
        bad = np.isnan(used) | (used == np.inf)
        if not bad.any():  # huge finite logits whose sum overflowed: nothing wrong
            return arr
        r = int(np.flatnonzero(bad.any(axis=1))[0])
        kind = "NaN" if np.isnan(used).any() else "+inf"
        raise ControllerError(f"{_who(who)}: returned {kind} logits ({int(bad.sum())} entries, first in row {r})")
    return arr


def call_checked(fn, arg, who: "str | Callable[[], str]"):
    """``fn(arg)``, an exception in it re-raised as one line :class:`ControllerError` (``who``)."""
    try:
        return fn(arg)
    except ControllerError:
        raise
    except Exception as e:  # noqa: BLE001 - a plugin may raise anything
        raise ControllerError(f"{_who(who)}: raised {_first_line(e)}") from None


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
