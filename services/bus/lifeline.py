"""A role process ends with the launcher that started it.

The launcher stops its children cleanly (``quit``, SIGTERM, SIGKILL); but a launcher that is itself
killed (a test's timeout, SIGKILL, an OOM kill) cannot, and its world, channel, cloud and edges
would wait on a dead run for ever. So the launcher names itself in ``CDC_LAUNCHER_PID`` when it
starts a child on this host, and the child watches that process: once it is gone, the child exits
(status :data:`EXIT_ORPHANED`). A process started by hand, or through a wrapper of ``deploy/``
(which sets no such variable), is not watched.
"""
from __future__ import annotations

import os
import threading
import time

ENV = "CDC_LAUNCHER_PID"
EXIT_ORPHANED = 75
POLL_S = 1.0


def launcher_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, as another user's
        return True
    return True


def follow_launcher(environ: dict | None = None, poll_s: float = POLL_S) -> threading.Thread | None:
    """Start the watch when the environment names a launcher; the watching thread, else None."""
    value = (environ if environ is not None else os.environ).get(ENV, "")
    if not value.strip():
        return None
    pid = int(value)

    def watch() -> None:
        while launcher_alive(pid):
            time.sleep(poll_s)
        os._exit(EXIT_ORPHANED)  # nothing is left to report to: the launcher held the recording

    t = threading.Thread(target=watch, name="lifeline", daemon=True)
    t.start()
    return t
