"""The world service: ground truth and the step clock.

Each step ``t``: publish one ``obs`` message per edge process, ``state`` (ground-truth
positions, for the radio and the recorder; the cloud never subscribes to it) and ``goals`` (the
task manager's current goals: all the cloud hears from the world); collect ``intent`` messages
until the intent deadline (or, in lockstep, from every live edge process); a missing intent is "stay"; step the environment
with exactly the batch-mode rules; publish per-step ``metrics``. At the end the world publishes
the run summary (the same builder as batch mode).
"""
from __future__ import annotations

import gc
import threading
import time

import numpy as np

from services.bus.keys import edge_partition
from services.bus import schemas
from services.bus.inbox import CURRENT, LATE, POLL_S, StepInbox
from services.bus.node import Node
from services.bus.schemas import Kind
from services.bus.timing import DilationGovernor, EmuClock, StepTiming, sleep_until
from services.runner.batch import StepRecord, build_world
from services.runner.config import MAX_DILATION, RunConfig
from services.runner.summary import Metrics
from services.mapf.warmup import warmup


class _LinkView:
    """What the world learns of the link each step (from the edges' intents): who applied a DL."""

    def __init__(self, connected: np.ndarray, counts: dict):
        self.connected = connected
        self._counts = counts

    def counts(self) -> dict:
        return self._counts


def run_world(node: Node, cfg: RunConfig, timing: StepTiming, start_timeout: float = 60.0) -> dict:
    loop = WorldLoop(node, cfg, timing)
    start_ns = loop.wait_start(start_timeout)
    if start_ns is None:
        return {}
    return loop.run(start_ns)


class WorldLoop:
    """The world's step as a state machine on its main thread (intents are collected on zenoh's
    callback thread by :class:`_Intents`): ``clock`` (faults, the step's start ``t0``, step t's
    observations encoded) -> ``publish`` (obs fan-out, then the radio's state and the task
    manager's goals) -> ``intents`` (until every live edge answered or the intent deadline) ->
    ``apply`` (the environment steps with exactly the batch-mode rules; per-step metrics)."""

    def __init__(self, node: Node, cfg: RunConfig, timing: StepTiming):
        self.node, self.keys, self.cfg, self.timing = node, node.keys, cfg, timing
        # adaptive dilation: K per step from the governor (the step's messages carry it); the
        # base timing's K is the floor it starts from
        self.base_timing = timing
        self.governor = DilationGovernor(timing.k, min(MAX_DILATION, ADAPT_CAP * timing.k)) \
            if timing.emulated and cfg.adapts_dilation else None
        if self.governor is not None:
            self.timing = timing.at(self.governor.cold_start())  # step 0 (see DilationGovernor.cold_start)
        self.k_steps: list[float] = []  # the K of every step (adaptive dilation)
        self.loads: list[float] = []  # every step's worst wall load (adaptive dilation)
        self.load_stages: list[str] = []  # ... and where it came from
        self.grid, self.env = build_world(cfg, lean_cache=True)
        self.parts = edge_partition(cfg.agents, cfg.edge_processes)
        self.intents = _Intents(cfg.agents, self.timing)
        node.subscribe_callback(self.keys.intent_all, self.intents.on_message)
        node.subscribe(self.keys.control)
        node.watch_alive()
        warmup()
        gc.collect()
        gc.freeze()  # long-lived state stays out of the cyclic GC's scans (no mid-run stalls)
        node.declare(self.keys.state, self.keys.goals, self.keys.metrics,
                     *(self.keys.obs(k) for k in range(len(self.parts))))
        node.announce("world")
        self.metrics = Metrics(cfg, self.grid)
        self.missing_intents = self.miss_steps = 0
        self.late_steps: list[int] = []
        self.clock_slips: list[dict] = []
        self.step_s: list[float] = []
        self.overhead_s: list[float] = []
        self.faults: list[dict] = []
        self.quit_requested = False
        self.work = EmuClock()  # the world's own work per step (encode, apply): its CPU and wall time

    def wait_start(self, start_timeout: float) -> int | None:
        """The launcher's start (sent once every process is alive): its ``start_ns``; None on quit."""
        deadline = time.monotonic() + start_timeout
        while True:
            item = self.node.get(POLL_S)
            if item and item[0] == Kind.CONTROL and item[1]["cmd"] == "start":
                return int(item[1].get("start_ns") or time.time_ns())
            if item and item[0] == Kind.CONTROL and item[1]["cmd"] == "quit":
                return None
            if time.monotonic() > deadline:
                raise TimeoutError("world: no start message")

    def run(self, start_ns: int) -> dict:
        self.start_ns = self.next_t0 = start_ns
        for t in range(self.cfg.steps):
            self._faults(t)
            t0, batch, msgs = self._clock(t)
            published_ns = self._publish(batch, msgs)
            complete = self._collect(t, t0)
            if self.quit_requested:
                break
            self._apply(t, t0, complete, published_ns)
        if not self.quit_requested:
            self._await_stragglers()
        return self._finish()

    # ------------------------------------------------------------------ stages
    def _faults(self, t: int) -> None:
        for name, up in self.node.alive_events():
            if (name.startswith("edge/") or name in ("cloud", "channel")) and not (t == 0 and up):
                fault = {"t": t, "process": name, "event": "join" if up else "leave"}
                self.faults.append(fault)
                # -> /faults in the recording
                self.node.publish(self.keys.metrics, Kind.METRICS, source="fault", **fault)

    def _clock(self, t: int) -> tuple[int, list[bytes], tuple[bytes, bytes]]:
        """The step's start ``t0`` and its encoded messages (the observations of step t depend
        only on the state after step t-1: encoded before the step starts, so at t0 the world only
        hands over bytes)."""
        if self.timing.lockstep:
            t0 = time.time_ns()
            with self.work.work():
                return (t0, *_encode_step(self.env, t, t0, self.parts))
        t0 = self.next_t0  # the last step's start + its K x tpkt (k = 1 without dilation)
        lag = time.time_ns() - t0
        if lag > 0.25 * self.timing.period_ns:
            # The previous step overran (or the start came late): run this step on a fresh
            # clock rather than with deadlines already in the past. Counted, never hidden.
            self.clock_slips.append({"t": t, "lag_ms": round(lag / 1e6, 2)})
            self.start_ns += lag
            t0 += lag
        self.next_t0 = t0 + self.timing.period_ns
        self.k_steps.append(self.timing.k)
        with self.work.work():
            batch, msgs = _encode_step(self.env, t, t0, self.parts, self.timing.dilation)
        if t == 0:
            # The task manager's first assignment goes out before the run's clock starts, as a
            # real fleet's initial tasks are known before operations begin: the cloud fills
            # every agent's fresh distance field then (256 goals on a 64 x 64 map: 25-40 ms of
            # CPU, more than the UL phase), not against step 0's cloud deadline. Later steps'
            # goals go out at their start (a handful of new goals each).
            self.node.publish_raw(self.keys.goals, msgs[0])
            msgs = (None, msgs[1])
        sleep_until(t0)
        return t0, batch, msgs

    def _publish(self, batch: list[bytes], msgs: tuple[bytes, bytes]) -> int:
        for k, data in enumerate(batch):  # the whole fan-out in one burst
            self.node.publish_raw(self.keys.obs(k), data)
        # After the observations (the edges' critical path): the ground-truth state (for the radio
        # and the recorder), then the task manager's goals (for the cloud: never positions).
        goals, state = msgs
        self.node.publish_raw(self.keys.state, state)
        if goals is not None:  # (step 0's went out before its start: _clock)
            self.node.publish_raw(self.keys.goals, goals)
        return time.time_ns()

    def _live_edges(self) -> set[int]:
        return {k for k in range(len(self.parts)) if f"edge/{k}" in self.node.alive()}

    def _collect(self, t: int, t0: int) -> bool:
        """Wait for the step's intents; True when every live edge answered before the deadline."""
        intents = self.intents
        intents.begin(t, self._live_edges(), t0)

        def wait(s: float) -> None:
            intents.complete.wait(s)
            if _quit_requested(self.node):
                self.quit_requested = True
            else:  # an edge that left (or came back) changes whom the step waits for
                intents.expect(self._live_edges())

        intents.inbox.wait_until(self.timing.deadline_ns(t0, "intent"),
                                 lambda: intents.complete.is_set() or self.quit_requested, wait)
        return intents.complete.is_set()

    def _await_stragglers(self) -> None:
        """After the last step: wait (at most :data:`STRAGGLER_WAIT_S`) for the intents of that
        step still out, so each is counted late, as it would be in any other step, instead of
        arriving after the summary and reading as a message the bus lost."""
        intents = self.intents
        deadline = time.time_ns() + int(STRAGGLER_WAIT_S * 1e9)
        intents.inbox.wait_until(deadline, lambda: intents.settled(self._live_edges()), intents.heard.wait)

    def _apply(self, t: int, t0: int, complete: bool, published_ns: int) -> None:
        with self.work.work():
            self._apply_step(t, t0, complete, published_ns)

    def _apply_step(self, t: int, t0: int, complete: bool, published_ns: int) -> None:
        env, parts = self.env, self.parts
        got, actions, connected, intent_ns, compute, dl_missed, ul_missed, late = self.intents.close()
        if self.governor is not None:
            self._adapt(t, complete)
        # The step's inputs are complete when the last intent arrived (not when this thread got
        # round to noticing); at a deadline, when the deadline passed.
        done_ns = max(intent_ns) if complete and intent_ns else time.time_ns()
        lost = [k for k in range(len(parts)) if k not in got]
        missing = int(sum(len(parts[k]) for k in lost))
        self.missing_intents += missing
        info = env.step(actions)
        busy = (done_ns - t0) / 1e9
        if self.timing.emulated:  # the step on the emulated clock: the last intent's emulated arrival
            arrivals = self.intents.arrival_s
            busy = max(arrivals) if complete and arrivals else self.timing.deadline_s("intent")
        self.step_s.append(busy)
        self.overhead_s.append(max(0.0, busy - compute - (2 * self.timing.air_s if connected.any() else 0.0)))
        if missing or dl_missed or ul_missed or late or (self.clock_slips and self.clock_slips[-1]["t"] == t):
            self.miss_steps += 1
            self.late_steps.append(t)  # (merged with the channel's late steps: a step counts once)
        k_t = {"dilation": self.k_steps[-1], "wall_load": self.loads[-1], "wall_stage": self.load_stages[-1]} \
            if self.governor is not None else {}
        rec = StepRecord(info.t, info, env.pos.copy(), env.goals.copy(), env.episode.completed,
                         _LinkView(connected, {"connected": int(connected.sum())}), {"step": busy})
        self.metrics.add(rec)
        if k_t:
            self.metrics.series[-1].update(k_t)  # (adaptive dilation: the step's K and its worst wall load)
        self.node.publish(self.keys.metrics, Kind.METRICS, t=t, source="world", tnct=int(env.episode.completed),
                          completed=int(info.completed.sum()), connected=np.flatnonzero(connected).astype(np.int64),
                          pos=env.pos, goals=env.goals, missing_intents=missing, step_s=busy,
                          events=info.events, wait=info.wait, actions=info.actions,
                          completed_ids=np.flatnonzero(info.completed).astype(np.int64),
                          publish_ms=(published_ns - t0) / 1e6, **k_t,
                          first_intent_ms=(min(intent_ns) - t0) / 1e6 if intent_ns else -1.0,
                          last_intent_ms=(max(intent_ns) - t0) / 1e6 if intent_ns else -1.0)

    def _adapt(self, t: int, complete: bool) -> None:
        """The next step's K from this step's worst wall load (the edges' stages and the world's
        intents; a step whose intents did not all come in the wall window, or a dilation miss
        since the last step, is a full window). Step 0, which every process runs cold (at the
        governor's ``cold_start`` K), is recorded but does not steer K."""
        intents = self.intents
        load = intents.load
        misses = intents.dilation_misses
        stage = intents.load_stage
        if not complete or misses > intents.misses_seen:
            load, stage = max(load, 1.0), "intents incomplete" if not complete else "dilation miss"
        intents.misses_seen = misses
        self.loads.append(round(load, 3))
        self.load_stages.append(stage)
        k = self.governor.k if t == 0 else self.governor.update(load)  # (step 0 back to the floor)
        self.timing = self.base_timing.at(k)
        intents.timing = self.timing

    def _finish(self) -> dict:
        env, intents, node = self.env, self.intents, self.node
        summary = self.metrics.summary(env, wall_s=(time.time_ns() - self.start_ns) / 1e9)
        summary["world"] = {"missing_intents": self.missing_intents, "late_intents": intents.late_total,
                            "intents_on_time": intents.on_time_total, "step_s": self.step_s,
                            "overhead_s": self.overhead_s, "miss_steps": self.miss_steps, "late_steps": self.late_steps,
                            "faults": self.faults,
                            "bad_messages": node.bad_messages, "handler_errors": node.handler_errors,
                            "last_error": node.last_error, "stopped": self.quit_requested,
                            "clock_slips": self.clock_slips, "dilation_misses": intents.dilation_misses,
                            "work_cpu_s": self.work.cpu_s, "work_wall_s": self.work.wall_s}
        if self.governor is not None:
            g = self.governor
            summary["world"]["dilation"] = {"floor": g.floor, "cap": g.cap, "raised": g.raised, "lowered": g.lowered,
                                            "k_steps": self.k_steps, "loads": self.loads}
        summary["series"] = self.metrics.series
        node.publish(self.keys.metrics, Kind.METRICS, t=env.t, source="world", final=True, summary=summary)
        return summary


def _encode_step(env, t: int, t0: int, parts, dilation: float | None = None
                 ) -> tuple[list[bytes], tuple[bytes, bytes]]:
    """Step t's observations (one message per edge process), the task manager's ``goals`` and the
    ground-truth ``state``; each carries the step's K (``dilation``) under time dilation."""
    k = {} if dilation is None else {"dilation": float(dilation)}
    batch = schemas.encode_obs_batch(t, t0, env.observe(), parts, dilation)
    goals = schemas.encode(Kind.GOALS, t=t, t0=t0, goals=env.goals, **k)
    state = schemas.encode(Kind.STATE, t=t, t0=t0, pos=env.pos, goals=env.goals, completed=env.episode.completed,
                           done=False, **k)
    return batch, (goals, state)


def _quit_requested(node: Node) -> bool:
    while True:
        item = node.get(0)
        if item is None:
            return False
        if item[0] == Kind.CONTROL and item[1]["cmd"] == "quit":
            return True


STRAGGLER_WAIT_S = 1.0
# adaptive dilation: K never rises above this many times the K it started from
ADAPT_CAP = 4.0


class _Intents:
    """Collects one step's intents on zenoh's callback thread; ``complete`` is set once every
    expected edge has answered, so the world's main thread wakes once per step, not once per
    edge. Intents for a later step wait in the step inbox; those for a closed step count as late."""

    def __init__(self, num_agents: int, timing: StepTiming | None = None):
        self.n = num_agents
        self.timing = timing if timing is not None else StepTiming()
        # intents that came after the wall-clock window closed but were on time on the emulated
        # clock: the dilation K was too small for this host (the run's timing is not faithful)
        self.dilation_misses = 0
        self.misses_seen = 0  # dilation misses already fed to the governor
        self.t0 = 0
        self.lock = threading.Lock()
        self.complete = threading.Event()
        self.heard = threading.Event()  # a late intent of the last closed step came
        self.inbox = StepInbox()
        self.on_time_total = 0
        self._late_closed = 0  # late arrivals up to the last close (the rest are charged to the step being closed)
        self._reset()

    @property
    def late_total(self) -> int:
        return self.inbox.late_total

    def _reset(self) -> None:
        self.actions = np.zeros(self.n, np.int64)
        self.connected = np.zeros(self.n, bool)
        self.got: set[int] = set()
        self.late_from: set[int] = set()  # edges whose intent for this step came after it closed
        self.expected: set[int] = set()
        self.intent_ns: list[int] = []
        self.arrival_s: list[float] = []  # emulated arrivals of the on-time intents (dilation only)
        self.compute = 0.0
        self.dl_missed = self.ul_missed = 0
        self.load = 0.0  # the step's worst wall load (StepTiming.wall_load): the edges' and the intents'
        self.load_stage = ""  # where it came from ("edge/<k>:<stage>")

    def begin(self, t: int, expected: set[int], t0: int = 0) -> None:
        with self.lock:
            self._reset()
            self.t0 = t0
            self.inbox.begin(t)
            self.complete.clear()
            for msg, recv_ns in self.inbox.take_all(Kind.INTENT, t):
                self._take(msg, recv_ns)
            self.expected = expected
            if expected <= self.got | self.late_from:
                self.complete.set()

    def expect(self, expected: set[int]) -> None:
        with self.lock:
            self.expected = expected
            if expected <= self.got | self.late_from:
                self.complete.set()

    def _emulated_arrival(self, msg: dict, recv_ns: int) -> float:
        return self.timing.arrival_of(msg, recv_ns)

    def on_message(self, kind: str, msg: dict, recv_ns: int) -> None:
        if kind != Kind.INTENT:
            return
        with self.lock:
            t = int(msg["t"])
            if self.timing.emulated and self.inbox.classify(t) == CURRENT \
                    and not self.timing.on_time(self._emulated_arrival(msg, recv_ns), "intent"):
                # in the wall window, but late on the emulated clock: a late intent like any other
                self.inbox.count_late(kind)
                self.late_from.add(int(msg["edge"]))
                if self.expected <= self.got | self.late_from:
                    self.complete.set()
                return
            where = self.inbox.put(kind, t, (msg, recv_ns))  # (a later step's: held; a closed one's: late)
            if where == CURRENT:
                self._take(msg, recv_ns)
                if self.expected <= self.got | self.late_from:
                    self.complete.set()
            elif where == LATE and t == self.inbox.step:
                self.late_from.add(int(msg["edge"]))
                self.heard.set()
                if self.timing.emulated and self.timing.on_time(self._emulated_arrival(msg, recv_ns), "intent"):
                    self.dilation_misses += 1

    def settled(self, live: set[int]) -> bool:
        """Whether every live edge's intent for the last step begun came (on time or late)."""
        with self.lock:
            self.heard.clear()
            return live <= self.got | self.late_from

    def _take(self, msg: dict, recv_ns: int) -> None:
        self.got.add(int(msg["edge"]))
        self.on_time_total += 1
        self.intent_ns.append(recv_ns)
        if self.timing.emulated:
            at = self._emulated_arrival(msg, recv_ns)
            self.arrival_s.append(at)
            for load, stage in ((_reported_load(msg.get("wall_load")), msg.get("wall_stage")),
                                (self.timing.wall_load(self.t0, recv_ns, at, "intent"), "intent at the world")):
                if load > self.load:
                    self.load, self.load_stage = load, f"edge/{int(msg['edge'])}:{stage}"
        self.compute = max(self.compute, float(msg.get("compute_s", 0.0)))
        self.dl_missed += int(msg.get("dl_late", 0))
        self.ul_missed += int(msg.get("ul_late", 0))
        _apply_intent(msg, self.actions, self.connected)

    def close(self):
        with self.lock:
            self.inbox.close()
            late = self.inbox.late_total - self._late_closed
            self._late_closed += late
            return (self.got, self.actions, self.connected, self.intent_ns, self.compute, self.dl_missed,
                    self.ul_missed, late)


def _reported_load(value) -> float:
    """An edge's reported wall load; anything but a finite number >= 0 counts as 0 (counted
    nowhere else: it only steers K)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        return 0.0
    return v if 0.0 <= v < float("inf") else 0.0


def _apply_intent(msg: dict, actions: np.ndarray, connected: np.ndarray) -> None:
    ids = np.asarray(msg["ids"], np.int64)
    acts = np.asarray(msg["actions"], np.int64)
    ok = (ids >= 0) & (ids < len(actions)) & (acts >= 0) & (acts <= 4)
    actions[ids[ok]] = acts[ok]
    dl = np.asarray(msg.get("dl_ok", np.zeros(0, np.int64)), np.int64)
    dl = dl[(dl >= 0) & (dl < len(connected))]
    connected[dl] = True
