"""Counter-based uniforms keyed by (seed, stream, step, agent, k).

Per-agent randomness on the edge must not depend on how agents are split over processes, so
it cannot come from one sequential generator. A splitmix64 hash of the key gives independent,
reproducible uniforms for any subset of agents, vectorized.
"""
from __future__ import annotations

import numpy as np

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_G = np.uint64(0x9E3779B97F4A7C15)


def _mix(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


def keyed_uniforms(seed: int, stream: int, t: int, ids: np.ndarray, k: int = 1) -> np.ndarray:
    """(len(ids), k) float64 uniforms in [0, 1)."""
    with np.errstate(over="ignore"):
        base = _mix(np.uint64(seed & 0xFFFFFFFFFFFFFFFF) * _G + np.uint64(stream))
        base = _mix(base ^ (np.uint64(t & 0xFFFFFFFFFFFFFFFF) * _G))
        ids = np.asarray(ids, dtype=np.uint64)[:, None]
        ks = np.arange(k, dtype=np.uint64)[None, :]
        z = _mix(base ^ (ids * _G + ks * np.uint64(0xD1B54A32D192ED03)))
    return (z >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)
