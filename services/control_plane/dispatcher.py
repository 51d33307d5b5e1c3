"""The experiment dispatcher: at most K experiments run at once, each on the executor.

A dispatcher thread claims the oldest queued experiment, starts it on the executor
(:mod:`.executors`: a worker child process of this host, ``python -m services.control_plane.worker``
in a new session so the worker and whatever it starts form one process group; or a Ray task),
records the PID in the store, and reaps the task when it ends. Stops are asked of the task
(a pool worker gets SIGTERM; a Ray task reads the store's flag); one that does not finish within
the grace period is killed with all it started (:meth:`.executors.ExperimentTask.kill_all`).

Recovery on start: every experiment the store still marks ``running`` belonged to a control
plane that died. Workers do not depend on their control plane (they run on, bounded by their step
count, and write to the store as before), so a worker that is still alive and really ours (its
command line names the worker module and the experiment, and it started after the experiment was
claimed) is **re-adopted**: it counts against the queue bound, the API stops it like any other,
and when it exits its status stands as it wrote it. Only an experiment whose worker is gone is
marked ``interrupted``, and whatever of its run is left (service-mode role processes carry the
run's environment marker) is killed. Queued experiments stay queued and run.

A worker that dies under a live control plane leaves its experiment ``interrupted`` when a signal
killed it (what it recorded up to then stays), ``failed`` with its exit code otherwise.
"""
from __future__ import annotations

import logging
import os
import signal
import threading
import time

from .executors import Executor, ExperimentTask, PoolExecutor, store_key, worker_log_path
from .executors.pool import WorkerProcess
from .settings import Settings
from .store import Store
from .worker import ENV_MARKER

log = logging.getLogger("cdc.control_plane")


class ExperimentDispatcher:
    """Claims queued experiments from the store, starts each on the executor while fewer than
    ``max_parallel`` run, stops them when asked and records how each ended (see the module doc)."""

    def __init__(self, settings: Settings, store: Store, executor: Executor | None = None,
                 sweep_id: str | None = None):
        """``executor``: where experiments run (default :class:`.executors.PoolExecutor`); ``sweep_id``:
        claim only that sweep's experiments (``cdc sweep run``), else every queued one."""
        self.settings = settings
        self.store = store
        self.key = store_key(settings)
        self.executor = executor if executor is not None else PoolExecutor(settings)
        self.sweep_id = sweep_id
        self.children: dict[str, ExperimentTask] = {}
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._quit = threading.Event()
        self._thread: threading.Thread | None = None

    # -- life cycle ----------------------------------------------------------------------------
    def start(self) -> None:
        self.recover()
        self._thread = threading.Thread(target=self._loop, name="dispatcher", daemon=True)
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
            ch.signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for ch in kids:
            if not ch.wait(deadline - time.monotonic()):
                ch.kill_all()
                ch.wait(5)
            ch.kill_all()  # anything the worker left in its group
            try:
                self._kill_marked(only=ch.eid)
            except Exception:
                pass
            self.store.finish(ch.eid, "interrupted", error="control plane shut down", note="shutdown")
        with self._lock:
            self.children.clear()
        self.executor.close()

    # -- recovery ------------------------------------------------------------------------------
    def recover(self) -> tuple[list[str], list[str]]:
        """Experiments left ``running`` by a dead control plane: re-adopt those whose worker still
        runs, mark the others ``interrupted`` and kill what is left of them. Returns (adopted, interrupted)."""
        adopted, lost = [], []
        for exp in self.store.experiments_with_status(["running"]):
            eid, pid = exp["id"], exp.get("pid")
            worker = WorkerProcess.adopt(eid, pid, exp.get("started_at"), str(worker_log_path(self.settings, eid)))
            if worker is not None:
                log.warning("re-adopting worker of %s (pid %s)", eid, pid)
                with self._lock:
                    self.children[eid] = worker
                self.store.note(eid, f"re-adopted by the restarted control plane (worker pid {pid})")
                adopted.append(eid)
                continue
            # The worker may have finished between the read above and now: finish() only moves 'running'.
            if self.store.finish(eid, "interrupted", note="recovered on restart",
                                 error="its worker died while the control plane was down" if pid else
                                 "the control plane died before its worker started"):
                lost.append(eid)
        self._kill_marked()
        return adopted, lost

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
                if ch is not None and ch.alive():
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
                log.exception("dispatcher iteration failed")
            self._wake.wait(0.2)
            self._wake.clear()

    def _fill(self) -> None:
        while not self._quit.is_set():
            with self._lock:
                if len(self.children) >= self.settings.max_parallel:
                    return
            eid = self.store.claim_next(self.sweep_id)
            if eid is None:
                return
            try:
                self._spawn(eid)
            except Exception as e:
                log.exception("cannot start worker for %s", eid)
                self.store.finish(eid, "failed", error=f"cannot start worker: {e}")

    def _spawn(self, eid: str, attempt: int = 1) -> None:
        cfg = (self.store.get_experiment(eid) or {}).get("config") or {}
        ch = self.executor.start(eid, cfg, attempt=attempt)
        with self._lock:
            self.children[eid] = ch
        if ch.pid:
            self.store.set_pid(eid, ch.pid)  # (a Ray task records its worker's pid itself)
        log.info("started %s on %s (pid %s, attempt %d)", eid, self.executor.name, ch.pid or "-", attempt)

    def _reap(self) -> None:
        with self._lock:
            kids = list(self.children.items())
        done = [(eid, ch) for eid, ch in kids if not ch.alive()]
        for eid, ch in done:
            rc = ch.returncode()
            death = ch.death()
            ch.kill_all()  # nothing of the run outlives its worker
            try:
                self._kill_marked(only=eid)
            except Exception:
                log.exception("scanning for leftovers of %s failed", eid)
            exp = self.store.get_experiment(eid, config=False)
            if exp is not None and exp["status"] == "running" and death is not None and not exp["stop_requested"] \
                    and ch.attempt < 2 and not self._quit.is_set():
                # The task died under its executor (a lost node, a killed worker): once more from step 0.
                log.warning("%s: its %s task died (%s); retrying once", eid, self.executor.name, death)
                if self.store.restart_run(eid, note=f"its {self.executor.name} task died ({death}); retried once"):
                    try:
                        self._spawn(eid, attempt=ch.attempt + 1)
                        continue
                    except Exception as e:
                        death = f"{death}; the retry could not start: {e}"
            if exp is not None and exp["status"] == "running":
                if exp["stop_requested"]:
                    self.store.finish(eid, "stopped", note=f"worker exited ({rc})")
                elif death is not None:
                    self.store.finish(eid, "failed", error=f"its {self.executor.name} task died "
                                                           f"{'twice' if ch.attempt > 1 else ''}: {death}".replace("  ", " "))
                elif rc is None or rc < 0:  # killed by a signal (or a re-adopted worker, whose code we cannot know)
                    how = f"killed by {signal.Signals(-rc).name}" if rc is not None and -rc in \
                        signal.valid_signals() else "died"
                    self.store.finish(eid, "interrupted", note="worker died",
                                      error=f"its worker (pid {ch.pid}) {how} during the run; "
                                            f"what it recorded up to then is kept")
                else:
                    tail = ch.error_line()
                    self.store.finish(eid, "failed", error=f"worker exited with code {rc}" + (f": {tail}" if tail else ""))
            with self._lock:
                if self.children.get(eid) is ch:
                    self.children.pop(eid, None)
            self._wake.set()

    def _enforce_stops(self) -> None:
        now = time.monotonic()
        with self._lock:
            kids = list(self.children.values())
        for ch in kids:
            if ch.stop_deadline is not None and now > ch.stop_deadline and ch.alive():
                log.warning("worker %s ignored the stop request; killing its process group", ch.eid)
                ch.kill_all()

    def stop(self, eid: str) -> None:
        """Signal a running worker (the store already has ``stop_requested``)."""
        with self._lock:
            ch = self.children.get(eid)
        if ch is None:
            return
        if ch.stop_deadline is None:
            ch.stop_deadline = time.monotonic() + self.settings.stop_grace_s
        ch.request_stop()
        self._wake.set()

    def running(self) -> list[str]:
        with self._lock:
            return list(self.children)
