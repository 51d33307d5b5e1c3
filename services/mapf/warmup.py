"""Compile (or load from numba's cache) every kernel before a timed process announces itself,
so step 0 does not pay for JIT compilation against its deadline."""
from __future__ import annotations

import numpy as np


def warmup() -> None:
    from .env import EnvConfig, LifelongEnv
    from .fov import fov_peers
    from .maps import empty_map

    grid = empty_map(4, 4)
    env = LifelongEnv(grid, EnvConfig(agents=2, steps=2, seed=0))
    env.observe()
    env.step(np.array([1, 2]))
    fov_peers(grid, env.pos, 7)
