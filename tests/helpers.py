"""Small helpers shared by the process-level tests."""
from __future__ import annotations

import psutil

from services.mapf.maps import SHARED_MAPS

# CI clones the repo with shared/ beside it; tests that need the benchmark files skip without them.
MAPS_DIR = SHARED_MAPS
SHARED = SHARED_MAPS.parent


def pids_gone(pids) -> bool:
    """True when none of ``pids`` is a live process (reaped, or at most a zombie)."""
    for pid in pids:
        try:
            if psutil.Process(pid).status() != psutil.STATUS_ZOMBIE:
                return False
        except psutil.NoSuchProcess:
            pass
    return True


def random_cloud_context(n: int = 30, seed: int = 0):
    """A fused cloud context (``cloud_server.context``) on a generated 24x24 map: ``n`` agents at
    random free cells, reports up to 2 steps stale, random hidden states, the shipped mirror.
    Returns (grid, mirror, view, ctx, rng): the generator, for draws that continue its stream."""
    import numpy as np

    from cloud_server.context import ContextBuilder, ContextConfig
    from cloud_server.mirror import Mirror
    from edge_agent.local_gru import WEIGHTS_DIR  # the shipped weights' folder (tests may import the edge)
    from services.mapf.controller import CloudView
    from services.mapf.heuristics import DistanceCache
    from services.mapf.maps import resolve_map
    from services.radio.config import RadioConfig
    from services.radio.snr_field import SnrField

    grid = resolve_map("gen:random:24x24:0.15:seed=3")
    mirror = Mirror(WEIGHTS_DIR / "local-gru.npz", threads=1)
    builder = ContextBuilder(grid, mirror, DistanceCache(grid), SnrField(grid, RadioConfig(), 0), ContextConfig())
    rng = np.random.default_rng(seed)
    free = np.flatnonzero(grid.component == np.argmax(grid.component_size))
    pos = rng.choice(free, n, replace=False)
    goals = rng.choice(free, n)
    goals = np.where(goals == pos, np.roll(pos, 1), goals)
    t = 5
    last = t - rng.integers(0, 3, n)
    view = CloudView(t, pos, last, goals, last == t, np.ones(n, bool),
                     rng.normal(0, 0.3, (n, mirror.d_h)).astype(np.float32))
    return grid, mirror, view, builder.build(view), rng
