"""One experiment in a child process of the control plane: ``python -m services.control_plane.worker``.

The worker reads its config from the store, runs it (batch mode here, service mode through
:func:`services.runner.service.run_service`) and writes every step's metric row, live frame and
progress to the store as it happens, then the final status and summary. Its files go to
``<data-dir>/<id>/`` (``config.json``, ``recording.mcap``, ``summary.json``, ``worker.log``).

It stops cleanly on SIGTERM (status ``stopped`` when a stop was requested through the API,
``interrupted`` otherwise) and when the store says a stop was requested. When its parent, the
control plane, dies, the worker carries on: the run is bounded by its step count, it records
every step as before and its final status and summary at the end, and a restarted control plane
re-adopts it (see :mod:`.dispatcher`). It never depends on the control plane being there.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
import traceback
from pathlib import Path

import numpy as np

from services.control_plane.store import Store

ENV_MARKER = "CDC_CP_RUN"  # "<store key>:<experiment id>", inherited by every process of the run
ENV_DB_URL = "CDC_CP_DB_URL"  # the store's URL (kept out of argv: it may carry a password)


class Worker:
    def __init__(self, store: Store, eid: str, data_dir: Path, maps_dir: str | None):
        self.store = store
        self.eid = eid
        self.run_dir = data_dir / eid
        self.maps_dir = maps_dir
        self.stop = threading.Event()
        self.parent_gone = False
        self.packets: dict[str, int] = {}
        self.stop_error: str | None = None
        self.grid = None

    # -- stop sources ------------------------------------------------------------------------
    def install_signals(self) -> None:
        signal.signal(signal.SIGTERM, lambda *_: self.stop.set())
        signal.signal(signal.SIGINT, lambda *_: self.stop.set())

    def watchdog(self, ppid: int | None) -> None:
        """Polls the store for a stop request (the API's stop reaches a re-adopted worker this way too,
        besides SIGTERM) and notes in the store when the control plane that started it went away."""
        last_db = 0.0
        while not self.stop.is_set():
            if ppid is not None and not self.parent_gone and os.getppid() != ppid:
                self.parent_gone = True  # the control plane died: keep running, the run is bounded
                try:
                    self.store.note(self.eid, "control plane gone; the worker runs on")
                except Exception:
                    pass
            now = time.monotonic()
            if now - last_db > 1.0:
                last_db = now
                try:
                    if self.store.stop_requested(self.eid):
                        self.stop.set()
                        break
                except Exception:  # the store is briefly unavailable: try again
                    pass
            self.stop.wait(0.25)

    # -- per step ------------------------------------------------------------------------------
    def frame(self, rec, tnct: int) -> dict:
        g = self.grid
        link = rec.link
        connected = None
        if link is not None and getattr(link, "connected", None) is not None:
            connected = np.flatnonzero(np.asarray(link.connected)).tolist()
        return {"t": int(rec.t) + 1, "positions": g.rc(rec.positions).tolist(), "goals": g.rc(rec.goals).tolist(),
                "connected": connected, "completed": np.flatnonzero(rec.info.completed).tolist(), "tnct": tnct,
                "packets": dict(self.packets)}

    def on_step(self, rec, row: dict, summary: dict | None = None) -> None:
        if rec.link is not None:
            for k, v in rec.link.counts().items():
                if isinstance(v, (int, np.integer)):
                    self.packets[k] = self.packets.get(k, 0) + int(v)
        step_s = (getattr(rec, "timings", None) or {}).get("step")
        if step_s is not None:
            row = dict(row, step_ms=round(float(step_s) * 1e3, 4))
        tnct = int(rec.completed_total)
        self.store.record_step(self.eid, int(rec.t), tnct, row, self.frame(rec, tnct), summary)

    # -- the run -------------------------------------------------------------------------------
    def config(self):
        from services.runner.config import RunConfig

        exp = self.store.get_experiment(self.eid)
        if exp is None:
            raise SystemExit(f"worker: no experiment {self.eid}")
        d = dict(exp["config"])
        d["maps_dir"] = self.maps_dir
        d["record"] = str(self.run_dir / "recording.mcap")
        return RunConfig.from_dict(d).validate()

    def run(self) -> int:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        cfg = self.config()
        (self.run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
        from services.mapf.maps import resolve_map

        self.grid = resolve_map(cfg.map, cfg.maps_dir, allow_paths=False)
        self.store.set_live(self.eid, 0, {"t": 0, "positions": [], "goals": [], "connected": None, "tnct": 0,
                                          "packets": {}, "completed": []})
        if cfg.mode == "batch":
            summary = self._run_batch(cfg)
        else:
            summary = self._run_service(cfg)
        if self.stop.is_set() and not summary.get("_completed_all"):
            status = "stopped" if self.store.stop_requested(self.eid) else "interrupted"
        else:
            status = "completed"
        summary.pop("_completed_all", None)
        if summary.pop("_no_summary", False):
            summary = None
        else:
            (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        note = "finished without its control plane" if self.parent_gone else None
        error = self.stop_error
        if status == "interrupted":
            error = "ended by SIGTERM during the run (the control plane shutting down)"
        self.store.finish(self.eid, status, summary=summary, note=note, error=error)
        return 0

    def _run_batch(self, cfg) -> dict:
        from services.runner.batch import BatchRun

        run = BatchRun(cfg)
        self.grid = run.grid
        # the initial state, so the live view has something to draw before step 1
        self.store.set_live(self.eid, 0, {"t": 0, "positions": run.grid.rc(run.env.pos).tolist(),
                                          "goals": run.grid.rc(run.env.goals).tolist(), "connected": None,
                                          "tnct": 0, "packets": {}, "completed": []})
        try:
            while not run.done and not self.stop.is_set():
                rec = run.step()
                self.on_step(rec, run.metrics.series[-1], run.summary())
        finally:
            if run.recorder is not None:
                run.recorder.close()
        s = run.summary()
        s["_completed_all"] = bool(run.done)
        return s

    def _run_service(self, cfg) -> dict:
        from services.runner.service import run_service

        state = {"t": 0, "prev": None}

        def on_step(msg):
            if not isinstance(msg, dict):  # a StepRecord-like object
                from services.runner.summary import Metrics

                m = state.setdefault("metrics", Metrics(cfg, self.grid))
                m.add(msg)
                state["t"] = int(msg.t) + 1
                self.on_step(msg, m.series[-1])
                return
            self.on_service_step(msg, state)

        try:
            # The run's Prometheus metrics on a free loopback port (GET /metrics of the control plane
            # relays them); CDC_METRICS_LINGER_S: wait that long at the end for a scrape of the final values.
            s = run_service(cfg, progress=False, on_step=on_step, stop=self.stop, run_dir=self.run_dir,
                            metrics_port=0, metrics_linger_s=float(os.environ.get("CDC_METRICS_LINGER_S") or 0))
        except Exception as e:
            if not self.stop.is_set():
                raise
            # Stopped, but the service did not hand back a final summary: what it recorded per step
            # stays in the store (the metrics endpoint builds a partial summary from it).
            traceback.print_exc()
            self.stop_error = f"no final summary from the service run after the stop ({type(e).__name__}: {e})"
            return {"_completed_all": False, "_no_summary": True}
        s = dict(s)
        s.pop("series", None)  # the per-step rows are in the store already
        s["_completed_all"] = state["t"] >= cfg.steps and not s.get("stopped")
        return s

    def on_service_step(self, msg: dict, state: dict) -> None:
        """A service-mode world ``metrics`` message: t, tnct, completed, connected (ids), pos, goals, step_s, ..."""
        g = self.grid
        t = int(msg["t"])
        pos = np.asarray(msg["pos"], dtype=np.int64)
        goals = np.asarray(msg["goals"], dtype=np.int64)
        prev = state["prev"]
        state["prev"] = pos.copy()
        state["t"] = t + 1
        connected = np.asarray(msg.get("connected", []), dtype=np.int64).tolist()
        tnct = int(msg.get("tnct", 0))
        row = {"t": t, "completed": int(msg.get("completed", 0)), "tnct": tnct,
               "moved": int((pos != prev).sum()) if prev is not None and prev.shape == pos.shape else None,
               "connected": len(connected), "missing_intents": int(msg.get("missing_intents", 0))}
        # The channel's UL-DL exchange counts of this step (attempted, delivered, lost_fbl, lost_deadline,
        # not_answered), merged in by run_service; None when the channel did not report this step.
        # Like batch rows (Metrics.add: rec.link.counts()) the row carries them, and the frame the totals.
        for k, v in (msg.get("packets") or {}).items():
            if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
                row[k] = int(v)
                self.packets[k] = self.packets.get(k, 0) + int(v)
        if msg.get("step_s") is not None:
            row["step_ms"] = round(float(msg["step_s"]) * 1e3, 4)
        completed_ids = msg.get("completed_ids")
        frame = {"t": t + 1, "positions": g.rc(pos).tolist(), "goals": g.rc(goals).tolist(), "connected": connected,
                 "completed": [] if completed_ids is None else np.asarray(completed_ids).tolist(), "tnct": tnct,
                 "packets": dict(self.packets)}
        self.store.record_step(self.eid, t, tnct, row, frame)


def execute(store: Store, eid: str, data_dir: Path, maps_dir: str | None, ppid: int | None = None,
            signals: bool = True) -> int:
    """Run experiment ``eid`` in this process; every outcome ends in the store. The pool's child
    process (``main``) and the Ray executor's task (:mod:`.executors.ray`) both call it.

    ``ppid``: the control plane's pid, watched so a worker that outlives it says so (None on Ray:
    a Ray task's parent is its raylet). ``signals``: stop on SIGTERM/SIGINT (a Ray task instead
    sees the store's stop flag, and a cancel as KeyboardInterrupt)."""
    w = Worker(store, eid, data_dir, maps_dir)
    if signals:
        w.install_signals()
    threading.Thread(target=w.watchdog, args=(ppid,), daemon=True, name="watchdog").start()
    try:
        return w.run()
    except KeyboardInterrupt:  # a Ray cancel (the pool's workers take SIGINT as a stop instead)
        stopped = store.stop_requested(eid)
        store.finish(eid, "stopped" if stopped else "interrupted", note="cancelled",
                     error=None if stopped else "its task was cancelled during the run; what it recorded is kept")
        return 1
    except BaseException as e:  # noqa: BLE001 - every failure is recorded
        traceback.print_exc()
        msg = f"{type(e).__name__}: {e}".splitlines()[0][:500]
        try:
            store.finish(eid, "failed", error=msg)
        except Exception:
            traceback.print_exc()
        return 1
    finally:
        w.stop.set()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.control_plane.worker")
    ap.add_argument("--db", default=None, help=f"the store's SQLAlchemy URL (default ${ENV_DB_URL})")
    ap.add_argument("--id", required=True)
    ap.add_argument("--data-dir", required=True)
    ap.add_argument("--maps-dir", default=None)
    ap.add_argument("--nice", type=int, default=0)
    args = ap.parse_args(argv)
    db_url = args.db or os.environ.get(ENV_DB_URL)
    if not db_url:
        ap.error(f"--db or ${ENV_DB_URL} is required")
    if args.nice:
        try:
            os.nice(args.nice)
        except OSError:
            pass
    ppid = os.getppid()
    store = Store(db_url, migrate=False)
    try:
        return execute(store, args.id, Path(args.data_dir), args.maps_dir, ppid=ppid)
    finally:
        store.close()


if __name__ == "__main__":
    sys.exit(main())
