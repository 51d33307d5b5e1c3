"""The bounded queue: at most K experiments run at once, each in a worker child process.

A launcher thread claims the oldest queued experiment, starts
``python -m services.control_plane.worker`` for it in a new session (so the worker and whatever
it starts form one process group), records the PID in the store, and reaps the child when it
exits. Stops are asked of the worker with SIGTERM; a worker that does not finish within the
grace period loses its whole process group to SIGKILL.

Recovery on start: every experiment the store still marks ``running`` belonged to a control
plane that died. Its worker, if still alive and really ours (its command line names the worker
module and the experiment), is killed with its process group, as is any other process carrying
the run's environment marker; the experiment is marked ``interrupted``. Queued experiments stay
queued and run.
"""
from __future__ import annotations

import hashlib
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

from .settings import Settings
from .store import Store
from .worker import ENV_DB_URL, ENV_MARKER

log = logging.getLogger("cdc.control_plane")
WORKER_MODULE = "services.control_plane.worker"


def store_key(settings: Settings) -> str:
    return hashlib.sha256(settings.db_url.encode()).hexdigest()[:16]


@dataclass
class _Child:
    eid: str
    proc: subprocess.Popen
    started: float = field(default_factory=time.monotonic)
    stop_deadline: float | None = None
    log_path: str = ""


def _is_our_worker(pid: int, eid: str) -> bool:
    import psutil

    try:
        cmd = psutil.Process(pid).cmdline()
    except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
        return False
    return any(WORKER_MODULE in c for c in cmd) and eid in cmd


def _kill_group(pid: int, sig: int = signal.SIGKILL) -> None:
    """Signal the process group a worker leads (workers start their own session, so pgid == pid)."""
    try:
        os.killpg(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _tail(path: str, n: int = 600) -> str:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - n))
            lines = [ln for ln in f.read().decode(errors="replace").strip().splitlines() if ln.strip()]
            return lines[-1] if lines else ""
    except OSError:
        return ""


class Launcher:
    def __init__(self, settings: Settings, store: Store):
        self.settings = settings
        self.store = store
        self.key = store_key(settings)
        self.children: dict[str, _Child] = {}
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._quit = threading.Event()
        self._thread: threading.Thread | None = None

    # -- life cycle ----------------------------------------------------------------------------
    def start(self) -> None:
        self.recover()
        self._thread = threading.Thread(target=self._loop, name="launcher", daemon=True)
        self._thread.start()

    def wake(self) -> None:
        self._wake.set()

    def shutdown(self, grace_s: float = 5.0) -> None:
        """Stop launching; ask running workers to stop (they end ``interrupted``) and reap them."""
        self._quit.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        with self._lock:
            kids = list(self.children.values())
        for ch in kids:
            try:
                ch.proc.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + grace_s
        for ch in kids:
            try:
                ch.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _kill_group(ch.proc.pid)
                ch.proc.wait(timeout=5)
            _kill_group(ch.proc.pid)  # anything the worker left in its group
            try:
                self._kill_marked(only=ch.eid)
            except Exception:
                pass
            self.store.finish(ch.eid, "interrupted", error="control plane shut down", note="shutdown")
        with self._lock:
            self.children.clear()

    # -- recovery ------------------------------------------------------------------------------
    def recover(self) -> list[str]:
        """Mark experiments left ``running`` by a dead control plane ``interrupted``; kill their processes."""
        orphans = self.store.experiments_with_status(["running"])
        for exp in orphans:
            pid = exp.get("pid")
            if pid and _is_our_worker(pid, exp["id"]):
                log.warning("killing leftover worker %s (pid %s)", exp["id"], pid)
                _kill_group(pid)
            self.store.finish(exp["id"], "interrupted", error="the control plane stopped while this experiment ran",
                              note="recovered on restart")
        self._kill_marked()
        return [e["id"] for e in orphans]

    def _kill_marked(self, only: str | None = None) -> int:
        """Kill leftover processes carrying this store's run marker (all, or experiment ``only``'s);
        service mode starts its role processes in sessions of their own, so the marker, not the
        process group, is what finds them."""
        import psutil

        prefix = self.key + ":"
        killed = 0
        me = os.getpid()
        for p in psutil.process_iter(["pid"]):
            if p.info["pid"] == me:
                continue
            try:
                marker = p.environ().get(ENV_MARKER, "")
            except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess, OSError):
                continue
            if marker.startswith(prefix):
                eid = marker[len(prefix):]
                if only is not None and eid != only:
                    continue
                with self._lock:
                    ch = self.children.get(eid)
                if ch is not None and ch.proc.poll() is None:
                    continue
                log.warning("killing leftover process %s of experiment %s", p.pid, eid)
                try:
                    p.kill()
                    killed += 1
                except psutil.Error:
                    pass
        return killed

    # -- the queue -----------------------------------------------------------------------------
    def _loop(self) -> None:
        while not self._quit.is_set():
            try:
                self._reap()
                self._enforce_stops()
                self._fill()
            except Exception:  # keep the queue alive; the store may be briefly locked
                log.exception("launcher iteration failed")
            self._wake.wait(0.2)
            self._wake.clear()

    def _fill(self) -> None:
        while not self._quit.is_set():
            with self._lock:
                if len(self.children) >= self.settings.max_parallel:
                    return
            eid = self.store.claim_next()
            if eid is None:
                return
            try:
                self._spawn(eid)
            except Exception as e:
                log.exception("cannot start worker for %s", eid)
                self.store.finish(eid, "failed", error=f"cannot start worker: {e}")

    def _spawn(self, eid: str) -> None:
        s = self.settings
        run_dir = s.data_dir / eid
        run_dir.mkdir(parents=True, exist_ok=True)
        log_path = str(run_dir / "worker.log")
        cfg = (self.store.get_experiment(eid) or {}).get("config") or {}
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
        env[ENV_MARKER] = f"{self.key}:{eid}"
        env.setdefault("PYTHONUNBUFFERED", "1")
        with open(log_path, "ab") as logf:
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=logf, stderr=subprocess.STDOUT, env=env,
                                    start_new_session=True, close_fds=True)
        with self._lock:
            self.children[eid] = _Child(eid, proc, log_path=log_path)
        self.store.set_pid(eid, proc.pid)
        log.info("started %s (pid %d)", eid, proc.pid)

    def _reap(self) -> None:
        with self._lock:
            done = [(eid, ch) for eid, ch in self.children.items() if ch.proc.poll() is not None]
        for eid, ch in done:
            rc = ch.proc.returncode
            _kill_group(ch.proc.pid)  # nothing of the run outlives its worker
            try:
                self._kill_marked(only=eid)
            except Exception:
                log.exception("scanning for leftovers of %s failed", eid)
            exp = self.store.get_experiment(eid, config=False)
            if exp is not None and exp["status"] == "running":
                if exp["stop_requested"]:
                    self.store.finish(eid, "stopped", note=f"worker exited ({rc})")
                else:
                    tail = _tail(ch.log_path)
                    self.store.finish(eid, "failed", error=f"worker exited with code {rc}" + (f": {tail}" if tail else ""))
            with self._lock:
                self.children.pop(eid, None)
            self._wake.set()

    def _enforce_stops(self) -> None:
        now = time.monotonic()
        with self._lock:
            kids = list(self.children.values())
        for ch in kids:
            if ch.stop_deadline is not None and now > ch.stop_deadline and ch.proc.poll() is None:
                log.warning("worker %s ignored the stop request; killing its process group", ch.eid)
                _kill_group(ch.proc.pid)

    def stop(self, eid: str) -> None:
        """Signal a running worker (the store already has ``stop_requested``)."""
        with self._lock:
            ch = self.children.get(eid)
        if ch is None:
            return
        if ch.stop_deadline is None:
            ch.stop_deadline = time.monotonic() + self.settings.stop_grace_s
        try:
            ch.proc.send_signal(signal.SIGTERM)
        except ProcessLookupError:
            pass
        self._wake.set()

    def running(self) -> list[str]:
        with self._lock:
            return list(self.children)
