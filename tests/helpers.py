"""Small helpers shared by the process-level tests."""
from __future__ import annotations

from pathlib import Path

import psutil

# CI clones the repo with shared/ beside it; tests that need the benchmark files skip without them.
SHARED = Path(__file__).resolve().parents[2] / "shared"
MAPS_DIR = SHARED / "maps"


def pids_gone(pids) -> bool:
    """True when none of ``pids`` is a live process (reaped, or at most a zombie)."""
    for pid in pids:
        try:
            if psutil.Process(pid).status() != psutil.STATUS_ZOMBIE:
                return False
        except psutil.NoSuchProcess:
            pass
    return True
