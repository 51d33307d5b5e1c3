"""``stay``: every robot stays where it is, and the controller does no work at all.

Not a MAPF method: a measuring stick. A service-mode run with it costs the bus, the codecs, the
step state machine, the world and the recorder, and nothing else, so its overhead is the
emulator's own floor on the machine at hand (``cdc bench service --controller stay``); what a
real controller adds on top is the difference.
"""
from __future__ import annotations

import numpy as np

from services.mapf.controller import Observation, one_hot_logits
from services.mapf.grid import Grid
from services.mapf.fields import FieldCache


class Stay:
    name = "stay"
    sample = False
    hidden = None

    def reset(self, grid: Grid, agent_ids: np.ndarray, cache: FieldCache, seed: int) -> None:
        self._logits = _stay_logits(len(agent_ids))

    def act(self, obs: Observation) -> np.ndarray:
        if len(self._logits) != obs.n:
            self._logits = _stay_logits(obs.n)
        return self._logits  # one read-only array, reused every step


def _stay_logits(n: int) -> np.ndarray:
    logits = one_hot_logits(np.zeros(n, np.int64))  # stay is always legal
    logits.flags.writeable = False
    return logits
