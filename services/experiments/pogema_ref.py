"""POGEMA 1.4.0 as a speed reference for ``cdc bench sim`` (the optional ``bench`` extra).

POGEMA 1.4.0 is written against pydantic v1 and fails to import under pydantic 2, so it is
imported with ``pydantic.v1`` standing in for ``pydantic`` (and the real module put back at
once). It is run on the same map, agent count, FOV and seed as our environment, lifelong
(``on_target='restart'``), with seeded random actions; only the step loop is timed, and
POGEMA's step computes the observations, as ours does with ``observe()``.
"""
from __future__ import annotations

import sys
import time
from types import ModuleType

import numpy as np

from services.mapf import rng as streams
from services.mapf.grid import Grid

POGEMA_VERSION = "1.4.0"


def load_pogema() -> tuple[ModuleType | None, str | None]:
    """(the pogema module, None), or (None, why it cannot be used)."""
    if "pogema" in sys.modules:
        return sys.modules["pogema"], None
    try:
        import pydantic.v1 as v1
    except ImportError as e:  # pragma: no cover - pydantic is a core dependency
        return None, f"pydantic.v1 is not available ({e})"
    saved = sys.modules.get("pydantic")
    sys.modules["pydantic"] = v1
    try:
        import pogema
    except ImportError as e:
        return None, f"pogema is not installed (make setup installs it without its pins): {e}"
    except Exception as e:  # noqa: BLE001 - a broken optional dependency must not break the bench
        return None, f"pogema failed to import: {type(e).__name__}: {e}"
    finally:
        if saved is not None:
            sys.modules["pydantic"] = saved
        else:
            sys.modules.pop("pydantic", None)
    return pogema, None


def pogema_map(grid: Grid) -> str:
    """The map as POGEMA's string format: one row per line, '.' free, '#' obstacle."""
    return "\n".join("".join("#" if o else "." for o in row) for row in grid.obstacles)


def make_env(pogema: ModuleType, grid: Grid, agents: int, fov: int, seed: int, max_steps: int):
    """A lifelong POGEMA environment on ``grid`` with an ``fov x fov`` window (obs_radius = fov // 2)."""
    cfg = pogema.GridConfig(map=pogema_map(grid), num_agents=int(agents), obs_radius=int(fov) // 2, seed=int(seed),
                            max_episode_steps=int(max_steps), on_target="restart")
    return pogema.pogema_v0(grid_config=cfg)


def time_random_steps(env, agents: int, steps: int, seed: int, warmup: int = 5) -> float:
    """Seconds for ``steps`` calls of ``env.step`` with seeded random actions (after ``warmup``).
    The environment must have been created with ``max_steps >= warmup + steps``."""
    env.reset(seed=int(seed))
    rng = np.random.default_rng([int(seed), streams.BENCH_POGEMA_ACTIONS])
    acts = rng.integers(0, 5, (warmup + steps, agents)).tolist()
    for k in range(warmup):
        env.step(acts[k])
    t0 = time.perf_counter()
    for k in range(warmup, warmup + steps):
        env.step(acts[k])
    return time.perf_counter() - t0
