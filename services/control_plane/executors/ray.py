"""The Ray executor: each experiment a Ray task on a cluster, the same worker code as the pool.

``cdc serve --backend ray`` and ``cdc sweep run --backend ray`` hand the dispatcher a
:class:`RayExecutor` instead of the process pool (:class:`.pool.PoolExecutor`). A task runs
:func:`services.control_plane.worker.execute` (what the pool's child process runs) in a Ray
worker process, so a seeded batch-mode cell gives the same result on either backend, and it
writes to the same store as a pool worker would.

What a user needs to know:

* **Connecting.** ``--ray-address HOST:PORT`` joins a running cluster (``ray start --head``); the
  address is checked with a plain TCP connect first, so an unreachable head is a one-line error
  before any cell starts (``ray.init`` would otherwise retry for a minute). ``auto`` joins the
  cluster this host runs; no address starts a private local Ray instance for this process.
  (Ray puts the driver's working directory on its workers' sys.path: a worker on the driver's host
  may import the project from there even where its own Python lacks it.)
  Ray's token authentication stays on: start the head and this process with the same
  ``RAY_AUTH_TOKEN``. Then one probe task imports the project on a worker: a worker that cannot
  (a node whose Python lacks the project) is reported with the worker's own error, not a hang.
* **The store and the files.** Every task opens the store by its URL, so on a cluster of more
  than one host use PostgreSQL (``--db-url``) and a data directory every node mounts at the same
  path; on one host the default SQLite file works. The store URL travels as a task argument.
* **Failures.** A task that dies under Ray (its worker process killed, its node lost) is retried
  once from step 0 (its first attempt's record wiped), then marked ``failed`` with Ray's reason.
  A run that fails on its own (a bad map, an exception) is not retried: the worker records it,
  as on the pool. A stop through the API reaches the task through the store's flag (the
  worker's watchdog polls it each second) and it ends as on the pool, summary written; a task
  that ignores it is cancelled with force after the grace period.
* **Threads.** Tasks ask for one CPU each and run one BLAS thread (the job's environment and
  :func:`services.runner.threads.one_thread`); the dispatcher keeps at most ``max_parallel``
  tasks in flight (default: the cluster's CPUs).
* **Control-plane death.** Ray tasks share their driver's fate: when the control plane dies its
  tasks end too, and the restarted control plane marks them ``interrupted`` (a resumed sweep
  re-runs them). The pool's workers instead run on and are re-adopted.
"""
from __future__ import annotations

import logging
import os
import re
import socket
import time
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

from services.runner.threads import one_thread_env

from ..serverproc import free_port
from ..settings import Settings
from ..worker import ENV_MARKER
from .base import Executor, ExperimentTask, last_log_line, run_marker, worker_log_path

log = logging.getLogger("cdc.control_plane")
PROBE_TIMEOUT_S = 120.0  # a fresh worker on a loaded 2-core host imports the project in ~5-20 s


class RayBackendError(ValueError):
    """A Ray set-up problem, as one line naming the flag (the CLI prints it, exit 2)."""


def _one_line(text: str) -> str:
    """The last informative line of an error (a worker's traceback ends with the exception)."""
    lines = [ln.strip() for ln in str(text).strip().splitlines() if ln.strip()]
    for ln in reversed(lines):
        if not ln.startswith(("File ", "^", "~")) and ":" in ln:
            return ln[:400]
    return (lines[-1] if lines else type(text).__name__)[:400]


def _worker_error(e: BaseException) -> str:
    cause = getattr(e, "cause", None)
    if isinstance(cause, BaseException):
        msg = _one_line(str(cause)) if str(cause) else ""
        # (a worker that cannot unpickle the task wraps the import error: show the import error)
        return msg if re.match(r"^[A-Za-z_.]*(Error|Exception): ", msg) else f"{type(cause).__name__}: {msg}".rstrip(": ")
    return _one_line(str(e)) or type(e).__name__


def check_reachable(address: str, timeout_s: float = 3.0) -> None:
    """A plain TCP connect to the head's GCS port, so a wrong address fails in seconds."""
    host, sep, port = address.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise RayBackendError(f"--ray-address: expected HOST:PORT or 'auto', got {address!r}")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except OSError as e:
        why = e.strerror or str(e) or type(e).__name__
        raise RayBackendError(f"--ray-address: cannot reach a Ray head at {address} ({why})") from None


def probe_task() -> dict:
    """Runs on a worker: imports what every experiment needs."""
    import services.control_plane.worker  # noqa: F401
    import services.runner.batch  # noqa: F401
    import sys

    return {"pid": os.getpid(), "python": sys.version.split()[0]}


def run_task(db_url: str, eid: str, data_dir: str, maps_dir: str | None, marker: str) -> dict:
    """One experiment in this Ray worker process: :func:`~services.control_plane.worker.execute`,
    its output to the run's ``worker.log`` as on the pool, the run's marker in the environment of
    whatever it starts (the service mode's role processes) so the dispatcher can find leftovers."""
    import ray

    from services.runner.threads import one_thread

    from ..store import Store
    from ..worker import execute

    one_thread()
    run_dir = Path(data_dir) / eid
    run_dir.mkdir(parents=True, exist_ok=True)
    before = os.environ.get(ENV_MARKER)
    os.environ[ENV_MARKER] = marker
    store = Store(db_url, migrate=False)
    node = ray.get_runtime_context().get_node_id()
    try:
        store.set_pid(eid, os.getpid())
        with open(run_dir / "worker.log", "a", buffering=1) as logf, redirect_stdout(logf), redirect_stderr(logf):
            print(f"ray task on node {node[:12]}, pid {os.getpid()}", flush=True)
            rc = execute(store, eid, Path(data_dir), maps_dir, ppid=None, signals=False)
    finally:
        store.close()
        if before is None:
            os.environ.pop(ENV_MARKER, None)
        else:
            os.environ[ENV_MARKER] = before
    return {"rc": rc, "pid": os.getpid(), "node": node}


class RayTask(ExperimentTask):
    """The dispatcher's handle on one experiment's Ray task (the pool's is :class:`.pool.WorkerProcess`)."""

    def __init__(self, eid: str, ref, attempt: int, log_path: str):
        self.eid = eid
        self.ref = ref
        self.attempt = attempt
        self.log_path = log_path
        self.pid = 0  # the task records its worker's pid in the store itself
        self.started = time.monotonic()
        self.stop_deadline: float | None = None
        self._outcome: tuple[str, object] | None = None

    def _done(self) -> bool:
        import ray

        ready, _ = ray.wait([self.ref], timeout=0)
        return bool(ready)

    def alive(self) -> bool:
        return self._outcome is None and not self._done()

    def wait(self, timeout: float) -> bool:
        import ray

        ready, _ = ray.wait([self.ref], timeout=max(0.0, timeout))
        return bool(ready)

    def outcome(self) -> tuple[str, object]:
        """("ok", the task's dict) or ("error", the exception ray.get raised)."""
        if self._outcome is None:
            import ray

            try:
                self._outcome = ("ok", ray.get(self.ref, timeout=10))
            except Exception as e:  # noqa: BLE001 - every way a task can end is an outcome
                self._outcome = ("error", e)
        return self._outcome

    def returncode(self) -> int | None:
        kind, val = self.outcome()
        if kind == "ok":
            return int(val.get("rc", 1))
        from ray.exceptions import RayTaskError

        return 1 if isinstance(val, RayTaskError) else None

    def death(self) -> str | None:
        """Ray's reason when the task died under it (worker or node lost): the dispatcher retries
        once. None when it returned, raised (a RayTaskError: not retried) or was cancelled by us."""
        kind, val = self.outcome()
        if kind == "ok":
            return None
        from ray.exceptions import RayTaskError, TaskCancelledError

        if isinstance(val, (RayTaskError, TaskCancelledError)):
            return None
        return f"{type(val).__name__}: {_one_line(str(val))}"

    def error_line(self) -> str:
        kind, val = self.outcome()
        if kind == "error":
            return f"on the Ray worker: {_worker_error(val)}"
        return last_log_line(self.log_path)

    def request_stop(self) -> None:
        pass  # the store's stop flag reaches the task; the worker ends its loop and writes its summary

    def signal(self, sig: int) -> None:
        import signal as _signal

        import ray

        if self.alive():
            ray.cancel(self.ref, force=sig == _signal.SIGKILL)  # SIGTERM: KeyboardInterrupt in the task

    def kill_all(self) -> None:
        import ray

        if self.alive():
            ray.cancel(self.ref, force=True)


class RayExecutor(Executor):
    """Experiments as Ray tasks. Connects (or starts a local Ray instance) and probes a worker on
    construction, so every set-up problem surfaces before an experiment is claimed."""
    name = "ray"

    def __init__(self, settings: Settings):
        super().__init__(settings)
        try:
            import ray
        except ImportError:
            raise RayBackendError("--backend ray: Ray is not installed (pip install 'cdc-mapf[ray]', "
                                  "or make setup)") from None
        self.address = settings.ray_address
        if self.address not in (None, "", "auto"):
            check_reachable(self.address)
        kwargs = dict(runtime_env={"env_vars": one_thread_env({})}, log_to_driver=False,
                      logging_level=logging.WARNING, ignore_reinit_error=True)
        self._own = not self.address
        try:
            if self._own:
                ray.init(num_cpus=max(1, settings.max_parallel or os.cpu_count() or 1), include_dashboard=False,
                         **kwargs)
            else:
                ray.init(address=self.address, **kwargs)
        except Exception as e:  # noqa: BLE001 - Ray raises ConnectionError, RuntimeError, ...
            where = self.address or "a local Ray instance"
            raise RayBackendError(f"--ray-address: cannot connect to {where}: {_one_line(str(e))}") from None
        self._run = ray.remote(num_cpus=1, max_retries=0)(run_task)
        probe = ray.remote(num_cpus=1, max_retries=0)(probe_task)
        try:
            self.probe = ray.get(probe.remote(), timeout=PROBE_TIMEOUT_S)
        except ray.exceptions.GetTimeoutError:
            self.close()
            raise RayBackendError(f"--backend ray: no Ray worker ran the probe task within {PROBE_TIMEOUT_S:.0f} s "
                                  "(does the cluster have a free CPU?)") from None
        except Exception as e:  # noqa: BLE001
            self.close()
            raise RayBackendError(f"--backend ray: a Ray worker cannot run the project: {_worker_error(e)}") from None

    def cpus(self) -> int:
        import ray

        return max(1, int(ray.cluster_resources().get("CPU", 1)))

    def start(self, eid: str, cfg: dict, attempt: int = 1) -> RayTask:
        s = self.settings
        log_path = worker_log_path(s, eid)
        log_path.parent.mkdir(parents=True, exist_ok=True)
        ref = self._run.remote(s.db_url, eid, str(s.data_dir), s.maps_dir, run_marker(self.key, eid))
        return RayTask(eid, ref, attempt, str(log_path))

    def describe(self) -> dict:
        return {"backend": self.name, "ray_address": self.address or "local", "cpus": self.cpus()}

    def close(self) -> None:
        import ray

        if ray.is_initialized():
            ray.shutdown()


class LocalRayHead:
    """A one-node Ray cluster on loopback for benches and tests: ``ray start --head --block`` as a
    child process (its own temp dir, no dashboard, token authentication with a fresh token put in
    this process's environment so drivers started from it can join), stopped by its PID.

    ``python``: the interpreter that runs the head and hence its workers (a test gives one whose
    environment lacks the project)."""

    def __init__(self, num_cpus: int = 2, python: str | None = None, ready_s: float = 60.0):
        import secrets
        import sys
        import tempfile

        self.num_cpus = num_cpus
        self.python = python or sys.executable
        self.ready_s = ready_s
        # Ray's socket paths must stay short (AF_UNIX limit): a short temp dir, not pytest's.
        self.temp_dir = tempfile.mkdtemp(prefix="cdcray", dir="/tmp")
        self.token = secrets.token_hex(32)
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.proc = None
        self._before: dict[str, str | None] = {}

    def __enter__(self) -> "LocalRayHead":
        import subprocess

        env = dict(os.environ, RAY_AUTH_TOKEN=self.token)
        one_thread_env(env)
        self.log = open(os.path.join(self.temp_dir, "head.log"), "wb")
        self.proc = subprocess.Popen(
            [self.python, "-m", "ray.scripts.scripts", "start", "--head", "--block", f"--port={self.port}",
             "--node-ip-address=127.0.0.1", f"--temp-dir={self.temp_dir}", "--include-dashboard=false",
             f"--num-cpus={self.num_cpus}", "--disable-usage-stats"],
            stdin=subprocess.DEVNULL, stdout=self.log, stderr=subprocess.STDOUT, env=env, cwd=self.temp_dir,
            start_new_session=True)
        deadline = time.monotonic() + self.ready_s
        while True:
            if self.proc.poll() is not None:
                self.__exit__()
                raise RayBackendError(f"ray start --head exited with code {self.proc.returncode} "
                                      f"(log {self.temp_dir}/head.log)")
            try:
                check_reachable(self.address, timeout_s=0.5)
                break
            except RayBackendError:
                if time.monotonic() > deadline:
                    self.__exit__()
                    raise RayBackendError(f"ray start --head: not listening on {self.address} within "
                                          f"{self.ready_s:.0f} s") from None
                time.sleep(0.2)
        self._before = {"RAY_AUTH_TOKEN": os.environ.get("RAY_AUTH_TOKEN")}
        os.environ["RAY_AUTH_TOKEN"] = self.token
        return self

    def pids(self) -> list[int]:
        import psutil

        if self.proc is None:
            return []
        try:
            return [self.proc.pid] + [c.pid for c in psutil.Process(self.proc.pid).children(recursive=True)]
        except psutil.NoSuchProcess:
            return [self.proc.pid]

    def __exit__(self, *exc) -> None:
        """SIGTERM the ``ray start --block`` process (it stops its GCS, raylet and workers), then
        SIGKILL by PID whatever of them is left after 15 s."""
        import shutil
        import signal

        import psutil

        for k, v in self._before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        self._before = {}
        if self.proc is not None:
            try:  # psutil.Process objects: kill() below refuses a pid that was recycled meanwhile
                procs = [psutil.Process(self.proc.pid), *psutil.Process(self.proc.pid).children(recursive=True)]
            except psutil.NoSuchProcess:
                procs = []
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
                try:
                    self.proc.wait(timeout=15)
                except Exception:  # noqa: BLE001
                    pass
            for p in procs:
                try:
                    p.kill()
                except psutil.Error:
                    pass
            try:
                self.proc.wait(timeout=5)
            except Exception:  # noqa: BLE001
                pass
            self.proc = None
        if getattr(self, "log", None) is not None:
            self.log.close()
        shutil.rmtree(self.temp_dir, ignore_errors=True)
