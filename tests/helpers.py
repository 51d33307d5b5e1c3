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
