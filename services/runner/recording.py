"""The batch/world recording: the public ``/world/*`` and ``/mac/*`` channels of a run."""
from __future__ import annotations

import json
import os
import threading
import time

import numpy as np

from services.bus import schemas
from services.mapf.kernel import EVENT_NAMES, WAIT_NAMES
from services.recorder.mcap_writer import Recorder


class RunRecorder:
    def __init__(self, path, cfg, grid):
        self.grid = grid
        self.rec = Recorder(path, {"config": json.dumps(cfg.to_dict())})

    def initial(self, env) -> None:
        g = self.grid
        obs = np.argwhere(g.obstacles).tolist()
        self.rec.write_json("/world/map", {"height": g.height, "width": g.width, "obstacles": obs, "name": g.name})
        self.rec.write_json("/world/state", {"t": 0, "positions": g.rc(env.pos).tolist(),
                                             "goals": g.rc(env.goals).tolist(), "completed": 0})
        self.rec.flush()

    def step(self, rec) -> None:
        g = self.grid
        info = rec.info
        t = int(rec.t) + 1  # state after executing step rec.t
        self.rec.write_json("/world/state", {"t": t, "positions": g.rc(rec.positions).tolist(),
                                             "goals": g.rc(rec.goals).tolist(), "completed": int(rec.completed_total)})
        flags = {name: np.flatnonzero(info.events & (1 << b)).tolist() for b, name in enumerate(EVENT_NAMES)}
        self.rec.write_json("/world/events", {"t": t, "events": flags,
                                              "wait": [WAIT_NAMES[w] for w in info.wait.tolist()],
                                              "completed": np.flatnonzero(info.completed).tolist(),
                                              "actions": info.actions.tolist()})
        if rec.link is not None:
            grants, outcomes = rec.link.record()
            self.rec.write_json("/mac/grants", {"t": int(rec.t), **grants})
            self.rec.write_json("/mac/outcomes", {"t": int(rec.t), **outcomes})
        self.rec.flush()

    def close(self) -> None:
        self.rec.close()


class BusRecorder:
    """Service-mode recorder: every message in the run's key space to ``/bus/<key suffix>`` (raw
    wire bytes, log time = receive time), plus the public ``/world/*`` and ``/mac/*`` channels
    decoded from the world's and the channel's per-step metrics. Zenoh queues the samples; a
    writer thread writes and flushes, so the bus is never held up by the disk."""

    def __init__(self, path, cfg, node, keys):
        from services.mapf.maps import resolve_map

        self.grid = resolve_map(cfg.map, cfg.maps_dir)
        self.rec = Recorder(path, {"config": json.dumps(cfg.to_dict()), "run_id": keys.run_id})
        g = self.grid
        self.rec.write_json("/world/map", {"height": g.height, "width": g.width,
                                           "obstacles": np.argwhere(g.obstacles).tolist(), "name": g.name})
        self._prefix = keys.root + "/"
        self.messages = 0
        # Samples wait in zenoh's own FIFO (no Python wake-up per message on the router's
        # process); a low-priority writer thread drains it in batches. The log time is the time
        # the router stamped on the sample as it passed (zenoh timestamping), so batching does
        # not blur it; the drain time is the fallback for an unstamped sample.
        import zenoh

        self._sub = node.session.declare_subscriber(keys.everything, zenoh.handlers.FifoChannel(RECORDER_FIFO))
        self._thread = threading.Thread(target=self._loop, name="bus-recorder", daemon=True)
        self._stop = False
        self._thread.start()

    def _loop(self) -> None:
        try:  # this thread only: the recorder yields the CPU to the step's critical path
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), RECORDER_NICE)
        except (OSError, AttributeError):
            pass
        while True:
            n = 0
            while True:
                try:
                    sample = self._sub.try_recv()
                except Exception:  # zenoh.ZError: empty and closed (the session is gone)
                    self.rec.flush()
                    return
                if sample is None:
                    break
                n += 1
                self._write(sample)
            if n:
                self.rec.flush()
            elif self._stop:
                return
            time.sleep(RECORDER_DRAIN_S)

    def _write(self, sample) -> None:
        key = str(sample.key_expr)
        data = sample.payload.to_bytes()
        ts = sample.timestamp
        ns = _ntp64_ns(ts) if ts is not None else time.time_ns()
        topic = "/bus/" + key[len(self._prefix):] if key.startswith(self._prefix) else "/bus/" + key
        self.rec.write_raw(topic, data, "msgpack", ns)
        self.messages += 1
        if key.endswith("/metrics"):
            try:
                msg = schemas.decode(data, "metrics")
            except schemas.WireError:
                return
            self._public(msg, ns)

    def _public(self, msg: dict, ns: int) -> None:
        g = self.grid
        if msg.get("final"):
            return
        if msg.get("source") == "world":
            t = int(msg["t"]) + 1
            self.rec.write_json("/world/state", {"t": t, "positions": g.rc(np.asarray(msg["pos"])).tolist(),
                                                 "goals": g.rc(np.asarray(msg["goals"])).tolist(),
                                                 "completed": int(msg["tnct"])}, ns)
            ev = np.asarray(msg["events"])
            flags = {name: np.flatnonzero(ev & (1 << b)).tolist() for b, name in enumerate(EVENT_NAMES)}
            self.rec.write_json("/world/events", {"t": t, "events": flags,
                                                  "wait": [WAIT_NAMES[w] for w in np.asarray(msg["wait"]).tolist()],
                                                  "completed": np.asarray(msg["completed_ids"]).tolist(),
                                                  "actions": np.asarray(msg["actions"]).tolist(),
                                                  "missing_intents": int(msg["missing_intents"])}, ns)
        elif msg.get("source") == "channel":
            self.rec.write_json("/mac/grants", {"t": int(msg["t"]), **msg["grants"]}, ns)
            self.rec.write_json("/mac/outcomes", {"t": int(msg["t"]), **msg["outcomes"]}, ns)
        elif msg.get("source") == "fault":
            self.rec.write_json("/faults", {k: v for k, v in msg.items() if k not in ("v", "k")}, ns)

    def close(self) -> None:
        self._stop = True  # the writer drains what is queued, then returns
        self._thread.join(timeout=30)
        try:
            self._sub.undeclare()
        except Exception:
            pass
        self.rec.close()


RECORDER_FIFO = 1 << 17  # samples; at ~130 per step that is minutes of slack before zenoh would block
RECORDER_DRAIN_S = 0.05
RECORDER_NICE = 10


def _ntp64_ns(ts) -> int:
    """A zenoh timestamp (its NTP64 time counts from the Unix epoch) -> Unix ns."""
    return int(ts.get_time_as_ntp64().as_nanos())
