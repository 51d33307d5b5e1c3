"""The pool executor: each experiment in a worker child process of this host.

``python -m services.control_plane.worker`` starts in a new session, so the worker and whatever
it starts form one process group; SIGKILL to the group ends all of it. The store URL reaches the
worker through its environment, never argv. A worker does not depend on its control plane: when
that dies, the worker runs on, and a restarted control plane re-adopts it
(:meth:`WorkerProcess.adopt`).
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field

from services.runner.threads import one_thread_env

from ..worker import ENV_DB_URL, ENV_MARKER
from .base import Executor, ExperimentTask, run_marker, worker_log_path

WORKER_MODULE = "services.control_plane.worker"


@dataclass
class WorkerProcess(ExperimentTask):
    """A worker: one this control plane started (``proc``), or one it re-adopted (``proc`` None)."""
    eid: str
    proc: subprocess.Popen | None
    pid: int = 0
    started: float = field(default_factory=time.monotonic)
    stop_deadline: float | None = None
    log_path: str = ""
    started_at: float | None = None  # the experiment's claim time (wall clock), to tell a recycled pid
    attempt: int = 1

    def __post_init__(self) -> None:
        if self.proc is not None:
            self.pid = self.proc.pid

    @classmethod
    def adopt(cls, eid: str, pid: int | None, started_at: float | None, log_path: str) -> WorkerProcess | None:
        """The worker a dead control plane started for ``eid``, when it still runs and is really
        ours (see :func:`is_our_worker`); None otherwise. Whatever executor this control plane uses:
        a pool worker of an earlier one on the same store runs on all the same."""
        if not pid or not is_our_worker(pid, eid, started_at):
            return None
        return cls(eid, None, pid=pid, started_at=started_at, log_path=log_path)

    @property
    def adopted(self) -> bool:
        return self.proc is None

    def alive(self) -> bool:
        if self.proc is not None:
            return self.proc.poll() is None
        return is_our_worker(self.pid, self.eid, self.started_at)

    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.returncode

    def request_stop(self) -> None:
        """SIGTERM, on which the worker ends its loop and writes its summary."""
        self.signal(signal.SIGTERM)

    def death(self) -> str | None:
        """Never for a pool worker: a killed worker ends ``interrupted``, not retried."""
        return None

    def kill_all(self) -> None:
        """SIGKILL the worker and whatever it left in its process group (not a re-adopted worker's
        group once it is gone: its pid may be recycled)."""
        if self.proc is not None or self.alive():
            _kill_group(self.pid)

    def wait(self, timeout: float) -> bool:
        if self.proc is not None:
            try:
                self.proc.wait(timeout=max(0.1, timeout))
            except subprocess.TimeoutExpired:
                return False
            return True
        deadline = time.monotonic() + timeout
        while self.alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        return not self.alive()

    def signal(self, sig: int) -> None:
        try:
            if self.proc is not None:
                self.proc.send_signal(sig)
            elif is_our_worker(self.pid, self.eid, self.started_at):
                os.kill(self.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass


def is_our_worker(pid: int, eid: str, not_before: float | None = None) -> bool:
    """``pid`` is a live (not zombie) worker process of experiment ``eid`` and, when ``not_before``
    (the experiment's claim time) is given, started after it: so a recycled pid is never taken for it."""
    import psutil

    try:
        p = psutil.Process(pid)
        if p.status() == psutil.STATUS_ZOMBIE:
            return False
        cmd = p.cmdline()
        created = p.create_time()
    except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
        return False
    if not_before is not None and created < not_before - 2.0:
        return False
    return any(WORKER_MODULE in c for c in cmd) and eid in cmd


def _kill_group(pid: int, sig: int = signal.SIGKILL) -> None:
    """Signal the process group a worker leads (workers start their own session, so pgid == pid)."""
    try:
        os.killpg(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


class PoolExecutor(Executor):
    """Each experiment in a worker child process of this host (``python -m services.control_plane.worker``)."""
    name = "pool"

    def start(self, eid: str, cfg: dict, attempt: int = 1) -> WorkerProcess:
        s = self.settings
        log_path = worker_log_path(s, eid)
        log_path.parent.mkdir(parents=True, exist_ok=True)
        # Batch runs are logical-time (their results do not depend on timing): they yield the CPU to
        # the API and to service-mode runs, whose deadlines are real.
        nice = 10 if cfg.get("mode", "batch") == "batch" else 0
        # The store URL goes through the environment, not argv: a database URL may carry a password,
        # and every user can read a process's command line.
        cmd = [sys.executable, "-m", WORKER_MODULE, "--id", eid, "--data-dir", str(s.data_dir), "--nice", str(nice)]
        if s.maps_dir:
            cmd += ["--maps-dir", s.maps_dir]
        env = dict(os.environ)
        env[ENV_DB_URL] = s.db_url
        env[ENV_MARKER] = run_marker(self.key, eid)
        env.setdefault("PYTHONUNBUFFERED", "1")
        one_thread_env(env)  # a batch episode is one core's work (services/runner/threads.py)
        with open(log_path, "ab") as logf:
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=logf, stderr=subprocess.STDOUT, env=env,
                                    start_new_session=True, close_fds=True)
        return WorkerProcess(eid, proc, log_path=str(log_path), attempt=attempt)

    def cpus(self) -> int:
        return os.cpu_count() or 1
