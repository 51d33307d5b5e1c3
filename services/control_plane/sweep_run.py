"""A sweep run to completion without the HTTP server: ``cdc sweep run``.

It is the control plane's own queue (the store, the validator, the
:class:`.dispatcher.ExperimentDispatcher`) restricted to one sweep, on either backend: the cells
land in the same store a ``cdc serve`` on that data directory shows, and the same lock keeps the
two from sharing a data directory at once.

Resuming: a sweep run killed part-way (its terminal closed, the machine rebooted) leaves its
finished cells in the store. ``run_sweep(..., resume=SID)`` first recovers the store (cells left
``running`` by the dead run become ``interrupted``), then re-queues every cell that did not
complete and runs only those: completed cells are never run twice.
"""
from __future__ import annotations

import time
from typing import Callable

from .app import State
from .routers.sweeps import aggregate
from .dispatcher import ExperimentDispatcher
from .executors import make_executor
from .settings import Settings
from .store import TERMINAL


class SweepRunError(ValueError):
    """Bad input to a sweep run, one line naming the field."""


def run_sweep(settings: Settings, grid: dict | None = None, base: dict | None = None, name: str | None = None,
              resume: str | None = None, progress: Callable[[dict], None] | None = None,
              poll_s: float = 0.2) -> dict:
    """Create (or resume) a sweep in the settings' store and run its cells on the settings'
    backend until every one has finished. Returns the sweep's aggregate (per-cell mean TNCT and
    95 % interval, counts) plus ``wall_s`` and ``backend``. ``progress(agg)`` is called whenever a
    cell finishes. KeyboardInterrupt stops the running cells (they end ``interrupted``) and
    propagates; the sweep can then be resumed."""
    if (resume is None) == (grid is None):
        raise SweepRunError("--grid: give a grid to run, or --resume SWEEP_ID, not both")
    state = State(settings, start_dispatcher=False)
    dispatcher = executor = None
    try:
        try:
            state.acquire_data_dir()
        except RuntimeError as e:
            raise SweepRunError(f"--data-dir: {e}") from None
        executor = make_executor(settings)  # Ray: connects and probes a worker before anything is written
        if settings.max_parallel is None:
            settings.max_parallel = executor.cpus()
        if resume is not None:
            if state.store.get_sweep(resume) is None:
                raise SweepRunError(f"--resume: no sweep {resume} in {settings.db_url.split('://')[0]} store "
                                    f"of {settings.data_dir}")
            sid = resume
        else:
            from .configs import FieldError

            try:
                axes, cells = state.validator.sweep(grid, base or {})
            except FieldError as e:
                raise SweepRunError(e.message) from None
            sid, _ = state.store.create_sweep(name, {"grid": grid, "base": base or {}}, axes, cells)
        dispatcher = ExperimentDispatcher(settings, state.store, executor=executor, sweep_id=sid)
        dispatcher.recover()  # cells a killed run left 'running' become 'interrupted' ...
        requeued = state.store.requeue_unfinished(sid) if resume is not None else []  # ... and run again
        t0 = time.monotonic()
        dispatcher.start()
        last_done = -1
        while True:
            rows = state.store.sweep_cells(sid)
            done = sum(r["status"] in TERMINAL for r in rows)
            if done != last_done:
                last_done = done
                if progress is not None:
                    progress(aggregate(state.store.get_sweep(sid), rows))
            if done == len(rows):
                break
            time.sleep(poll_s)
        wall = time.monotonic() - t0
        agg = aggregate(state.store.get_sweep(sid), state.store.sweep_cells(sid))
        agg.update(wall_s=round(wall, 3), backend=executor.describe(), resumed=len(requeued) if resume else None)
        return agg
    finally:
        if dispatcher is not None:
            dispatcher.shutdown(grace_s=settings.stop_grace_s)  # (closes the executor too)
        elif executor is not None:
            executor.close()
        state.stop()
