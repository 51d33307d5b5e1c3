"""``local-gru``: the paper's on-board CNN-GRU policy, run with NumPy (``gru_net.GruNet``).

Each hosted robot carries its GRU hidden state across steps (``hidden``, (n, d_h), rows in the
order of the agents the controller was reset with); a robot that restarts (its edge process
restarts, so the controller is reset) starts again from zeros. After :meth:`act`, ``hidden``
holds h_t, which the UL packet carries int8-quantized (``services/bus/packets.py``) and which
FOV peers hear over d2d (``edge_agent.core.d2d_hidden``).

Actions are sampled from the masked softmax (``sample = True``): with greedy actions two
robots facing each other in a corridor make the same choice forever (measured: TNCT falls by a
third on maze-32-32-4), while sampling breaks the symmetry.

``local-gru-noil`` is the same network trained by actor-critic from scratch (the paper's
"no imitation" ablation); ``local-gru-ff`` and the other ablations load their own weights
the same way. ``CDC_LOCAL_GRU_WEIGHTS`` (a path) overrides the shipped ``local-gru`` weights, so a
freshly trained checkpoint runs without being copied into the package.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from services.mapf.controller import Observation
from services.mapf.grid import Grid
from services.mapf.fields import FieldCache

from .gru_net import GruNet

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"


class LocalGru:
    name = "local-gru"
    sample = True
    weights = "local-gru.npz"
    env_override = "CDC_LOCAL_GRU_WEIGHTS"

    def __init__(self, path: str | Path | None = None):
        if path is None:
            path = os.environ.get(self.env_override) or (WEIGHTS_DIR / self.weights)
        self.net = GruNet(path)
        self.hidden_dim = self.net.d_h
        self.hidden: np.ndarray | None = None

    def reset(self, grid: Grid, agent_ids: np.ndarray, cache: FieldCache, seed: int) -> None:
        if self.net.fov % 2 == 0:
            raise ValueError(f"{self.net.path}: field 'fov' must be odd")
        self.agent_ids = np.asarray(agent_ids, np.int64)
        self.hidden = self.net.zero_state(len(self.agent_ids))
        self._row_of = None

    def _rows(self, ids: np.ndarray) -> np.ndarray | None:
        """Rows of ``hidden`` for the observed agents (None: the same agents in the same order)."""
        if len(ids) == len(self.agent_ids) and np.array_equal(ids, self.agent_ids):
            return None
        if self._row_of is None:
            self._row_of = {int(a): k for k, a in enumerate(self.agent_ids)}
        try:
            return np.array([self._row_of[int(a)] for a in ids], np.int64)
        except KeyError as e:
            raise ValueError(f"agent_ids: agent {e.args[0]} is not hosted by this controller") from None

    def act(self, obs: Observation) -> np.ndarray:
        return self._step(obs.fov, obs)

    def _step(self, fov: np.ndarray, obs: Observation) -> np.ndarray:
        """One step of the network on ``fov`` (the observation's, or one built from it)."""
        rows = self._rows(obs.agent_ids)
        h = self.hidden if rows is None else self.hidden[rows]
        logits, _, h_new = self.net.step(fov, obs.goal_vec, obs.coords, h)
        if rows is None:
            self.hidden = h_new
        else:
            self.hidden = self.hidden.copy()
            self.hidden[rows] = h_new
        return logits

    def hidden_of_rows(self, obs: Observation) -> np.ndarray:
        """h_t of the observed agents, in ``obs`` row order (what their UL packets carry)."""
        rows = self._rows(obs.agent_ids)
        return self.hidden if rows is None else self.hidden[rows]


class LocalGruNoIL(LocalGru):
    name = "local-gru-noil"
    weights = "local-gru-noil.npz"
    env_override = "CDC_LOCAL_GRU_NOIL_WEIGHTS"
