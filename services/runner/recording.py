"""The recording of a run: the public ``/world/*`` and ``/mac/*`` channels, written by one
writer (:class:`WorldChannels`) in both modes, and in service mode the raw bus (``/bus/...``).

Batch mode (:class:`RunRecorder`) hands the writer the batch runner's step records, with
logical log times (run start + t · T_pkt, so a player replays the run at its real pace);
service mode (:class:`BusRecorder`) hands it the same values decoded from the world's ``state``
(t = 0) and per-step ``metrics`` messages and the channel's ``metrics``, with the router's
timestamps. Message contents are the same: a lockstep service run's ``/world/*`` messages equal
the batch run's (``tests/test_recording_format.py``).
"""
from __future__ import annotations

import json
import os
import threading
import time

import numpy as np

from services.bus import schemas
from services.mapf.kernel import EVENT_NAMES, WAIT_NAMES
from services.recorder import foxglove
from services.recorder.mcap_writer import Recorder

FORMAT_VERSION = "2"  # /world/* as documented in README.md's "## Recording"
SCENE_LAG = 3  # service mode, with deadlines: a state's scene waits at most this many steps for its link


class WorldChannels:
    """The one writer of ``/world/map``, ``/world/grid`` (foxglove.Grid), ``/world/state``,
    ``/world/events``, ``/world/scene`` (foxglove.SceneUpdate), ``/mac/grants`` and
    ``/mac/outcomes``. ``state``/``events`` take ``t`` = the number of steps executed (0 = the
    initial state); ``link`` takes the step ``t`` whose exchange it was. The scene of state ``t``
    shows the link states of step ``t - 1``, so it is written once both have arrived (in either
    order), or at :meth:`finish`."""

    def __init__(self, rec: Recorder, grid, cfg, has_link: bool):
        from services.radio.config import RadioConfig

        self.rec = rec
        self.grid = grid
        self.has_link = has_link
        self.tpkt_ns = int(round(cfg.tpkt * 1e9))
        self.ap = RadioConfig(**cfg.radio).resolve_ap(grid.obstacles) if has_link else None
        self._grid_schema = rec.schema(foxglove.GRID, "jsonschema", foxglove.schema_bytes(foxglove.GRID))
        self._scene_schema = rec.schema(foxglove.SCENE, "jsonschema", foxglove.schema_bytes(foxglove.SCENE))
        rec.channel("/world/grid", "json", self._grid_schema)
        rec.channel("/world/scene", "json", self._scene_schema)
        self._n = int(cfg.agents)
        self._states: dict[int, tuple] = {}  # t -> (positions rc, goals rc, completed, log ns), scene not yet written
        self._links: dict[int, np.ndarray] = {}  # step -> link states

    def map(self, log_ns: int) -> None:
        g = self.grid
        self.rec.write_json("/world/map", {"height": g.height, "width": g.width,
                                           "obstacles": np.argwhere(g.obstacles).tolist(), "name": g.name}, log_ns)
        self.rec.write_raw("/world/grid", foxglove.grid_message(g.obstacles, 0), "json", log_ns)

    def state(self, t: int, pos, goals, completed: int, log_ns: int) -> None:
        g = self.grid
        p, q = g.rc(np.asarray(pos)).tolist(), g.rc(np.asarray(goals)).tolist()
        self.rec.write_json("/world/state", {"t": int(t), "positions": p, "goals": q, "completed": int(completed)},
                            log_ns)
        self._states[int(t)] = (p, q, int(completed), log_ns)
        self._scenes()

    def events(self, t: int, events, wait, completed_ids, actions, log_ns: int) -> None:
        ev = np.asarray(events)
        flags = {name: np.flatnonzero(ev & (1 << b)).tolist() for b, name in enumerate(EVENT_NAMES)}
        self.rec.write_json("/world/events", {"t": int(t), "events": flags,
                                              "wait": [WAIT_NAMES[w] for w in np.asarray(wait).tolist()],
                                              "completed": np.asarray(completed_ids).tolist(),
                                              "actions": np.asarray(actions).tolist()}, log_ns)

    def link(self, t: int, grants: dict, outcomes: dict, log_ns: int) -> None:
        self.rec.write_json("/mac/grants", {"t": int(t), **grants}, log_ns)
        self.rec.write_json("/mac/outcomes", {"t": int(t), **outcomes}, log_ns)
        self._links[int(t)] = foxglove.link_states(self._n, grants, outcomes)
        self._scenes()

    def _scenes(self, force: bool = False) -> None:
        newest = max(self._states, default=-1)
        for t in sorted(self._states):
            link = None
            if self.has_link and t > 0:
                link = self._links.pop(t - 1, None)
                if link is None and not force and newest - t < SCENE_LAG:
                    return  # keep the order: later scenes wait for this one
            p, q, completed, log_ns = self._states.pop(t)
            if link is None:
                link = foxglove.link_states(len(p), None, None, self.has_link)
            msg = foxglove.scene_message(self.grid.height, p, q, link, self.ap, t, completed, t * self.tpkt_ns)
            self.rec.write_raw("/world/scene", msg, "json", log_ns)

    def finish(self) -> None:
        self._scenes(force=True)


def _has_link(cfg) -> bool:
    from services.runner.controllers import CONTROLLERS

    return CONTROLLERS[cfg.controller].cloud is not None


def _metadata(cfg, **extra) -> dict:
    return {"config": json.dumps(cfg.to_dict()), "format": FORMAT_VERSION, **extra}


class RunRecorder:
    """Batch mode: log times are logical (the run's start + t · T_pkt)."""

    def __init__(self, path, cfg, grid):
        self.grid = grid
        self.rec = Recorder(path, _metadata(cfg))
        self.world = WorldChannels(self.rec, grid, cfg, _has_link(cfg))
        self._t0 = time.time_ns()
        self._dt = self.world.tpkt_ns

    def initial(self, env) -> None:
        self.world.map(self._t0)
        self.world.state(0, env.pos, env.goals, 0, self._t0)

    def step(self, rec) -> None:
        info = rec.info
        t = int(rec.t) + 1  # state after executing step rec.t
        ns = self._t0 + t * self._dt
        w = self.world
        if rec.link is not None:
            grants, outcomes = rec.link.record()
            w.link(int(rec.t), grants, outcomes, ns - self._dt // 2)
        w.state(t, rec.positions, rec.goals, int(rec.completed_total), ns)
        w.events(t, info.events, info.wait, np.flatnonzero(info.completed), info.actions, ns)

    def close(self) -> None:
        self.world.finish()
        self.rec.close()


class BusRecorder:
    """Service-mode recorder: the public ``/world/*`` and ``/mac/*`` channels (through
    :class:`WorldChannels`) decoded from the world's first ``state`` (t = 0) and the world's and
    the channel's per-step metrics, and with ``bus=True`` (``--record-bus``) every message in the
    run's key space as ``/bus/<key suffix>`` (raw wire bytes, log time = receive time).

    Without ``bus`` the recorder hears two keys: the run's ``metrics`` (one message per step from
    the world, one from the channel, and the fault notes) and ``state`` until its t = 0. With it,
    every observation, grant, UL, DL and intent is delivered a second time, to the router's own
    process, and written there: at 64 edge processes that is ~130 more deliveries and MCAP writes
    per step on the cores the step's critical path runs on (``cdc bench service`` measures the
    floor both ways). Zenoh queues the samples; a writer thread drains them, so the bus is never
    held up by the disk."""

    def __init__(self, path, cfg, node, keys, bus: bool = False):
        from services.mapf.maps import resolve_map

        self.grid = resolve_map(cfg.map, cfg.maps_dir)
        self.bus = bool(bus)
        self.rec = Recorder(path, _metadata(cfg, run_id=keys.run_id, bus="all" if self.bus else "none"),
                            nice=RECORDER_NICE)
        self.world = WorldChannels(self.rec, self.grid, cfg, _has_link(cfg))
        self.world.map(time.time_ns())
        self._prefix = keys.root + "/"
        self._state_key = keys.state
        self._initial = False  # the t = 0 /world/state is written
        self.messages = 0
        # Samples wait in zenoh's own FIFO (no Python wake-up per message on the router's
        # process); a low-priority writer thread drains it in batches. The log time is the time
        # the router stamped on the sample as it passed (zenoh timestamping), so batching does
        # not blur it; the drain time is the fallback for an unstamped sample.
        import zenoh

        # (the state first: each drain pass empties the subscribers in this order, and the world
        # publishes the t = 0 state before step 0's metrics, so /world/state stays in step order)
        exprs = [keys.everything] if self.bus else [keys.state, keys.metrics]
        self._subs = [node.session.declare_subscriber(e, zenoh.handlers.FifoChannel(RECORDER_FIFO)) for e in exprs]
        self._thread = threading.Thread(target=self._loop, name="bus-recorder", daemon=True)
        self._stop = False
        self._thread.start()

    def _loop(self) -> None:
        try:  # this thread only: the recorder yields the CPU to the step's critical path
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), RECORDER_NICE)
        except (OSError, AttributeError):
            pass
        subs = list(self._subs)
        while subs:
            n = 0
            for sub in list(subs):
                while True:
                    try:
                        sample = sub.try_recv()
                    except Exception:  # zenoh.ZError: empty and closed (the session is gone)
                        subs.remove(sub)
                        break
                    if sample is None:
                        break
                    n += 1
                    self._write(sample)
            if not n and self._stop:
                return
            time.sleep(RECORDER_DRAIN_S)

    def _write(self, sample) -> None:
        key = str(sample.key_expr)
        data = sample.payload.to_bytes()
        ts = sample.timestamp
        ns = _ntp64_ns(ts) if ts is not None else time.time_ns()
        if self.bus:
            topic = "/bus/" + key[len(self._prefix):] if key.startswith(self._prefix) else "/bus/" + key
            self.rec.write_raw(topic, data, "msgpack", ns)
        self.messages += 1
        if key.endswith("/metrics"):
            try:
                msg = schemas.decode(data, "metrics")
            except schemas.WireError:
                return
            self._public(msg, ns)
        elif not self._initial and key == self._state_key:
            try:
                msg = schemas.decode(data, "state")
            except schemas.WireError:
                return
            if int(msg["t"]) == 0:  # the initial state, as batch mode records it
                self._initial = True
                self.world.state(0, msg["pos"], msg["goals"], int(msg["completed"]), ns)
                if not self.bus:  # the later states are in the world's metrics: stop hearing them
                    try:
                        self._subs[0].undeclare()
                    except Exception:
                        pass

    def _public(self, msg: dict, ns: int) -> None:
        if msg.get("final"):
            return
        w = self.world
        if msg.get("source") == "world":
            t = int(msg["t"]) + 1
            w.state(t, msg["pos"], msg["goals"], int(msg["tnct"]), ns)
            w.events(t, msg["events"], msg["wait"], msg["completed_ids"], msg["actions"], ns)
            adaptive = {k: msg[k] for k in ("dilation", "wall_load", "wall_stage") if k in msg}  # (adaptive dilation)
            self.rec.write_json("/service/intents", {"t": t, "missing": int(msg["missing_intents"]), **adaptive}, ns)
        elif msg.get("source") == "channel":
            w.link(int(msg["t"]), msg["grants"], msg["outcomes"], ns)
        elif msg.get("source") == "fault":
            self.rec.write_json("/faults", {k: v for k, v in msg.items() if k not in ("v", "k")}, ns)

    def close(self, metadata: dict[str, str] | None = None) -> None:
        """``metadata``: more MCAP metadata records written at the end (e.g. ``timing``: whether
        the run's timing was faithful, known only once it has ended)."""
        self._stop = True  # the writer drains what is queued, then returns
        self._thread.join(timeout=30)
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        self.world.finish()
        for name, value in (metadata or {}).items():
            self.rec.add_metadata(name, {name: value})
        self.rec.close()


RECORDER_FIFO = 1 << 17  # samples; at ~130 per step that is minutes of slack before zenoh would block
RECORDER_DRAIN_S = 0.05
RECORDER_NICE = 10


def _ntp64_ns(ts) -> int:
    """A zenoh timestamp (its NTP64 time counts from the Unix epoch) -> Unix ns."""
    return int(ts.get_time_as_ntp64().as_nanos())
