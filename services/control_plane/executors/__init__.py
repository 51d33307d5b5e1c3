"""Where the control plane's experiments run: one interface (:class:`.base.Executor`, whose
``start`` returns an :class:`.base.ExperimentTask`), two executors.

* :mod:`.pool`: each experiment in a worker child process of this host (``--backend pool``, the default);
* :mod:`.ray`: each experiment a Ray task on a cluster (``--backend ray``).

The dispatcher (:mod:`services.control_plane.dispatcher`) drives either one the same way; the
executors share :mod:`.base` (the store key, the run marker, the worker log and its last line)
and never import each other or the dispatcher.
"""
from __future__ import annotations

from ..settings import Settings
from .base import Executor, ExperimentTask, last_log_line, run_marker, store_key, worker_log_path
from .pool import PoolExecutor
from .ray import RayExecutor

__all__ = ["Executor", "ExperimentTask", "PoolExecutor", "RayExecutor", "last_log_line", "make_executor",
           "run_marker", "store_key", "worker_log_path"]


def make_executor(settings: Settings) -> Executor:
    """The settings' backend: ``pool`` (worker processes here) or ``ray`` (Ray tasks; connects, and
    checks that a worker can import the project, before anything runs)."""
    if settings.backend == "ray":
        return RayExecutor(settings)  # (the ``ray`` package itself is imported only here, on construction)
    return PoolExecutor(settings)
