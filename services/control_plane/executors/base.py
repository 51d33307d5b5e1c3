"""The one interface every executor implements, and what the pool and Ray executors share.

An :class:`Executor` starts one experiment (``start(eid, cfg, attempt)``) and hands back its
:class:`ExperimentTask`: the handle the dispatcher (:mod:`services.control_plane.dispatcher`)
polls, stops, kills and reaps, without knowing where the run happens. Both executors run
:func:`services.control_plane.worker.execute` for the experiment, send its output to
``<data-dir>/<id>/worker.log`` (:func:`worker_log_path`) and give every process of the run the
environment marker ``<store key>:<id>`` (:func:`run_marker`), by which the dispatcher finds what
a run left behind.
"""
from __future__ import annotations

import hashlib
import os
from abc import ABC, abstractmethod
from pathlib import Path

from ..settings import Settings


def store_key(settings: Settings) -> str:
    """A short name of the store (its URL hashed: the URL may carry a password), the prefix of
    every run marker of a control plane on that store."""
    return hashlib.sha256(settings.db_url.encode()).hexdigest()[:16]


def run_marker(key: str, eid: str) -> str:
    """The value of ``worker.ENV_MARKER`` in every process of experiment ``eid``'s run."""
    return f"{key}:{eid}"


def worker_log_path(settings: Settings, eid: str) -> Path:
    """Where an experiment's worker output goes, on either executor."""
    return settings.data_dir / eid / "worker.log"


def last_log_line(path: str, n: int = 600) -> str:
    """The last non-blank line among a log's last ``n`` bytes ("" when there is none): what a
    failed experiment's error shows."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - n))
            lines = [ln for ln in f.read().decode(errors="replace").strip().splitlines() if ln.strip()]
            return lines[-1] if lines else ""
    except OSError:
        return ""


class ExperimentTask(ABC):
    """The dispatcher's handle on one experiment started by an executor.

    Attributes every task has: ``eid``, ``attempt`` (1, or 2 on the retry after a death),
    ``pid`` (0 when the run records its process itself), ``started`` (monotonic), ``log_path``,
    ``stop_deadline`` (monotonic; set by the dispatcher when a stop is asked) and ``adopted``
    (True for a worker a dead control plane started and this one re-adopted)."""
    adopted = False

    eid: str
    attempt: int
    pid: int
    started: float
    log_path: str
    stop_deadline: float | None

    @abstractmethod
    def alive(self) -> bool:
        """The run has not ended."""

    @abstractmethod
    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for the run to end; True if it did."""

    @abstractmethod
    def returncode(self) -> int | None:
        """The worker's exit code once it ended; negative: killed by that signal; None: unknown."""

    @abstractmethod
    def death(self) -> str | None:
        """Why the run died under its executor (a lost node, a killed task), when that calls for
        one retry; None otherwise."""

    @abstractmethod
    def request_stop(self) -> None:
        """The API asked for a stop (the store's flag is already set): let the worker end its
        loop and write its summary."""

    @abstractmethod
    def signal(self, sig: int) -> None:
        """Deliver ``sig`` (SIGTERM: end now, SIGKILL: die) to the run, if it is still ours."""

    @abstractmethod
    def kill_all(self) -> None:
        """End the run and whatever it started, at once."""

    def error_line(self) -> str:
        """One line for a failed run's error: the last line of its worker log."""
        return last_log_line(self.log_path)


class Executor(ABC):
    """Where experiments run: ``start`` one, and the dispatcher keeps its task."""
    name: str  # "pool" or "ray", as ``--backend`` names it

    def __init__(self, settings: Settings):
        self.settings = settings
        self.key = store_key(settings)

    @abstractmethod
    def start(self, eid: str, cfg: dict, attempt: int = 1) -> ExperimentTask:
        """Start experiment ``eid`` (``cfg``: its stored config) and return its task."""

    @abstractmethod
    def cpus(self) -> int:
        """How many experiments can run at once (the default ``max_parallel``)."""

    def describe(self) -> dict:
        """What a sweep's result reports as its backend."""
        return {"backend": self.name}

    def close(self) -> None:
        """Release what the executor holds (a Ray connection); the dispatcher calls it last."""
