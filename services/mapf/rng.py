"""Every random stream of a run, named once; and counter-based uniforms keyed by (seed, stream,
step, agent, k).

A stream id keys a generator (``np.random.default_rng([seed, STREAM])``) or keyed uniforms, so two
components never share draws by accident and a new one picks an unused id here.

Per-agent randomness on the edge must not depend on how agents are split over processes, so
it cannot come from one sequential generator. A splitmix64 hash of the key gives independent,
reproducible uniforms for any subset of agents, vectorized.
"""
from __future__ import annotations

import numpy as np

# ------------------------------------------------------------------ the run's streams
ENV_KERNEL = 1  # env: kernel sampling and vertex-conflict priorities (3 uniforms per agent per step)
ENV_GOALS = 2  # env: lifelong goal draws
ENV_STARTS = 3  # env: random starts
EDGE_SELECT = 4  # edge: action sampling from the final logits (keyed by step and agent)
EDGE_ESCAPE = 5  # local-astar: the deadlock escape (keyed by step and agent)
CHANNEL = 6  # channel: schedulers and FBL draws (a fixed number of draws per step)
TRAIN_BC = 7  # training: behaviour cloning's episode and batch draws
TRAIN_AC = 11  # training: actor-critic's episode draws
CLOUD_PRIORITY = 12  # hybrid cloud: the priority draws (Plackett-Luce every H steps)
TRAIN_CLOUD = 13  # training: the cloud stage's episode draws
SHADOWING = 0x5AD0  # radio: the static log-normal shadowing field
PIBT = 0x50494254  # cloud PIBT: priority offsets and tie-breaking
MAP_RANDOM = 0x6D6170  # gen:random maps
MAP_MAZE = 0x6D617A  # gen:maze maps

# Benchmarks' own inputs (not part of a run: may reuse a run's ids).
BENCH_SIM_ACTIONS = 0x62656E  # cdc bench sim: random actions
BENCH_POGEMA_ACTIONS = 0x706F67  # POGEMA reference: random actions
BENCH_RADIO_POSITIONS = 1  # cdc bench radio: agent positions
BENCH_RADIO_DRAWS = 2  # cdc bench radio: the scheduler's generator

RUN_STREAMS = {name: v for name, v in dict(globals()).items()
               if name.isupper() and isinstance(v, int) and not name.startswith(("BENCH_", "_"))}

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
