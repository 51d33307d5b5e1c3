"""The mirror network: the frozen on-board CNN-GRU on the server, and the cloud's observations.

**Same weights as the edge.** :class:`Mirror` loads the very ``.npz`` the edge runs
(``services.learn.local_net.load_npz``; the edge reads it with ``edge_agent.gru_net.GruNet``), so
the two cannot drift. It runs in torch, batched over agents, without gradients and on an explicit
number of threads (``threads``, default 1: this is a shared 2-core machine, and two OpenMP threads
spinning against other jobs made a GRU step 70x slower, see ``docs/local_policy.md``).
``torch.set_num_threads`` is process-wide: the last mirror built sets it.

**What the mirror reconstructs.** On board, step t computes ``h_t = GRU(enc(obs_t), h_{t-1})`` and
the local logits ``l_t = W_pi h_t + b_pi`` (the policy head; unmasked, masking happens at
selection). The UL of step t carries h_t, int8-quantized per row (``q = round(h / s)``,
``s = max|h| / 127``; ``services/bus/packets.py``), and ``packets.decode_ul`` dequantizes it to
``ĥ_t = q s``. The mirror applies the policy head to ĥ_t: ``l̂_t = W_pi ĥ_t + b_pi``
(:meth:`Mirror.head`, :meth:`Mirror.logits_from_ul`). That is the paper's
"reconstruct the local action logits from h_t^i through the mirrored policy head": no
observation is needed for the logits of the step a report was made in, and the only difference
from the edge's logits is the quantization of h_t. Each component of ĥ_t is off by at most s/2,
so ``|l̂_a - l_a| <= (s/2) ||W_pi[a]||_1`` exactly (:meth:`Mirror.quantization_bound`); on a real
episode of the shipped checkpoint the largest error is 9e-3, at most 0.21 of that bound (measured
in ``tests/test_cloud_context.py``, reported in ``docs/cloud_policy.md``).

**Rolling forward** (the belief map, ``cloud_server/context.py``) needs observations the cloud
never received. :class:`CloudObserver` builds them from the cloud's belief only — the believed
positions of the agents it knows (``CloudView.positions``), the static map and the goals the task
manager assigned — with the product's own observation kernel (``services.mapf.observe.observe_all``:
the same FOV channels, guide, goal vector, coordinates and legality mask the world gives an edge).
Where stale reports put two agents in one cell, only the most recent report is kept
(``services.mapf.conflicts.believed_unique``); agents never heard of are absent. Given the true
positions of every agent it equals the world's observation exactly (tested).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from services.bus import packets
from services.learn.local_net import N_ACTIONS, frozen_convs, load_npz
from services.mapf.conflicts import believed_unique
from services.mapf.controller import CloudView, Observation
from services.mapf.fields import FieldCache
from services.mapf.grid import Grid
from services.mapf.observe import PaddedMaps, observe_all


def _f32(x) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))


class Mirror:
    """The frozen local network (torch, no grad), loaded from the edge's exported ``.npz``."""

    def __init__(self, path: str | Path, threads: int = 1):
        if isinstance(threads, bool) or int(threads) < 1:
            raise ValueError(f"threads: must be a positive integer, got {threads!r}")
        self.threads = int(threads)
        torch.set_num_threads(self.threads)
        self.path = str(path)
        self.net = load_npz(self.path)
        self.net.eval()
        self.net.requires_grad_(False)
        cfg = self.net.cfg
        self.d_h, self.fov, self.recurrent = int(cfg.d_h), int(cfg.fov), bool(cfg.recurrent)
        self._w_pi_l1 = self.net.pi.weight.abs().sum(dim=1).numpy().astype(np.float64)  # (5,)
        # The convolutions frozen for inference (the same bits, ~2x faster at 200+ agents: the
        # rollout's largest cost, local_net.frozen_convs); the mirror's weights never change.
        self._convs = frozen_convs((self.net.conv1, self.net.conv2, self.net.conv3), 3, self.fov)

    # ------------------------------------------------------------------ heads
    def head(self, h: np.ndarray) -> np.ndarray:
        """Policy-head logits ``W_pi h + b_pi`` (n, 5) float32 of hidden states ``h`` (n, d_h)."""
        h = np.asarray(h, np.float32)
        if h.ndim != 2 or h.shape[1] != self.d_h:
            raise ValueError(f"hidden: expected (n, {self.d_h}), got {h.shape}")
        with torch.inference_mode():
            return self.net.pi(_f32(h)).numpy()

    def value(self, h: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return self.net.v(_f32(h)).squeeze(-1).numpy()

    def logits_from_ul(self, data: bytes) -> tuple[np.ndarray, np.ndarray]:
        """(ids (k,), logits (k, 5)) of every agent a UL packet reports (sender first), from the
        int8 hidden states exactly as sent (``packets.decode_ul`` dequantizes them)."""
        msg = packets.decode_ul(data)
        if msg.hidden is None:
            raise ValueError("UL packet carries no hidden states (sent by a non-recurrent controller)")
        return msg.ids, self.head(msg.hidden)

    def quantization_bound(self, h: np.ndarray) -> np.ndarray:
        """(n, 5) exact bound on ``|head(dequant(quant(h))) - head(h)|``: ``(s/2) ||W_pi[a]||_1`` with
        ``s = max|h| / 127`` per row (each component is rounded to the nearest multiple of s)."""
        h = np.asarray(h, np.float32)
        s = np.abs(h).max(axis=1).astype(np.float64) / 127.0
        return 0.5 * s[:, None] * self._w_pi_l1[None, :]

    # ------------------------------------------------------------------ one step
    def step(self, fov, goal_vec, coords, h) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One GRU step for a batch, as the edge runs it: (fov (n,3,F,F), goal_vec (n,2),
        coords (n,2), h (n,d_h)) -> (logits (n,5), value (n,), h_t (n,d_h)), NumPy float32."""
        fov = np.asarray(fov, np.float32)
        if fov.ndim != 4 or fov.shape[1:] != (3, self.fov, self.fov):
            raise ValueError(f"fov: the checkpoint {self.path} expects (n, 3, {self.fov}, {self.fov}), got {fov.shape}")
        with torch.inference_mode():
            lg, v, hn = self.net.step(_f32(fov), _f32(goal_vec), _f32(coords), _f32(h), convs=self._convs)
        return lg.numpy(), v.numpy(), hn.numpy()


class CloudObserver:
    """Egocentric observations built from the cloud's belief (never ground truth).

    Keeps each agent's distance field to its current goal (``goal_pad``, padded for the
    observation kernel, and ``fields``, plain (N, H*W) rows for other crops), refreshed only for
    agents whose goal changed since the last call.
    """

    def __init__(self, grid: Grid, cache: FieldCache, fov: int = 7):
        if fov < 1 or fov % 2 == 0:
            raise ValueError(f"fov: must be a positive odd integer, got {fov}")
        self.grid, self.cache, self.fov = grid, cache, int(fov)
        self.pad = PaddedMaps(grid.obstacles, self.fov // 2)
        self._nbr = grid.neighbors
        self.n = 0
        self.goals = np.zeros(0, np.int64)
        self.goal_pad = self.pad.empty_fields(0)
        self.fields = np.zeros((0, grid.size), np.int32)
        self._work = self.pad.empty_fields(0)  # padded rows in the slot order of the last rows_for()
        self._work_ids = np.zeros(0, np.int64)
        self._work_stale = np.zeros(0, bool)

    def refresh(self, goals: np.ndarray) -> None:
        """Bring the distance fields up to date with ``goals`` (N,) (one BFS per new goal, cached)."""
        goals = np.asarray(goals, np.int64)
        if goals.shape[0] != self.n:
            self.n = goals.shape[0]
            self.goals = np.full(self.n, -1, np.int64)
            self.goal_pad = self.pad.empty_fields(self.n)
            self.fields = np.zeros((self.n, self.grid.size), np.int32)
            self._work = self.pad.empty_fields(self.n)
            self._work_ids = np.full(self.n, -1, np.int64)
            self._work_stale = np.ones(self.n, bool)
        for i in np.flatnonzero(goals != self.goals):
            f = self.cache.field(int(goals[i]))
            self.fields[i] = f
            self.pad.set_field(self.goal_pad[i], f)
            self._work_stale[i] = True
        self.goals = goals.copy()

    def rows_for(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(order, goal_pad rows) for a subset ``ids`` of the agents, without gathering every row:
        ``order`` is ``ids`` in slot order, almost the identity (slot j holds agent j where j is
        in the subset; the slots of left-out agents go to the subset's agents beyond them), and
        the rows are a persistent working copy in which only slots whose agent or goal changed
        since the last call are rewritten (a full gather of 256 padded 64x64 rows costs ~1 ms)."""
        ids = np.asarray(ids, np.int64)
        m = len(ids)
        inset = np.zeros(self.n, bool)
        inset[ids] = True
        order = np.arange(m, dtype=np.int64)
        holes = np.flatnonzero(~inset[:m])
        order[holes] = np.flatnonzero(inset[m:]) + m
        changed = np.flatnonzero((order != self._work_ids[:m]) | self._work_stale[order])
        for j in changed:
            self._work[j] = self.goal_pad[order[j]]
        self._work_ids[:m] = order
        self._work_ids[m:] = -1
        self._work_stale[order] = False
        return order, self._work[:m]

    def observe(self, ids: np.ndarray, positions: np.ndarray, t: int = 0,
                goal_pad: np.ndarray | None = None) -> Observation:
        """The :class:`Observation` of agents ``ids`` standing at ``positions`` (flat cells,
        distinct), each seeing only the others in ``ids``. Call :meth:`refresh` first.
        ``goal_pad``: ``self.goal_pad[ids]`` when the caller already has it (saves the gather)."""
        ids = np.asarray(ids, np.int64)
        pos = np.asarray(positions, np.int64)
        if goal_pad is not None:
            gp = goal_pad
        elif len(ids) == self.n and np.array_equal(ids, np.arange(self.n)):
            gp = self.goal_pad
        else:
            gp = self.goal_pad[ids]
        g = self.grid
        fov, mask, goal_vec, coords, ptr, peers, peer_pos, pos_c, goals = observe_all(
            pos, self.goals[ids], gp, self.pad.obs, self.pad.occ, g.height, g.width, self.fov, self._nbr)
        return Observation(int(t), ids.copy(), pos_c, goals, fov, goal_vec, coords, mask, ptr, ids[peers], peer_pos)

    def observe_view(self, view: CloudView) -> Observation:
        """Observations of every agent the cloud believes it knows where it is, at the believed
        positions (rows: agents with a known position, one per cell, most recent report first)."""
        self.refresh(view.goals)
        ids = np.flatnonzero(believed_unique(view.positions, view.last_seen))
        return self.observe(ids, view.positions[ids], view.t)


def masked_softmax(logits: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The edge's action distribution: softmax over legal actions (eq. 3), float64 rows."""
    z = np.where(mask, np.asarray(logits, np.float64), -np.inf)
    z -= z.max(axis=1, keepdims=True)
    p = np.exp(z)
    p /= p.sum(axis=1, keepdims=True)
    return p


__all__ = ["Mirror", "CloudObserver", "masked_softmax", "N_ACTIONS"]
