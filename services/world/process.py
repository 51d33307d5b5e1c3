"""The world service: ground truth and the step clock.

Each step ``t``: publish ``state`` (positions for the radio, goals for the task manager) and one
``obs`` message per edge process; collect ``intent`` messages until the intent deadline (or,
in lockstep, from every live edge process); a missing intent is "stay"; step the environment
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
from services.bus.node import Node
from services.bus.timing import StepTiming, remaining_s, sleep_until
from services.runner.batch import StepRecord, build_world
from services.runner.config import RunConfig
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
    grid, env = build_world(cfg, lean_cache=True)
    keys = node.keys
    parts = edge_partition(cfg.agents, cfg.edge_processes)
    intents = _Intents(cfg.agents)
    node.subscribe_callback(keys.intent_all, intents.on_message)
    node.subscribe(keys.control)
    node.watch_alive()
    warmup()
    gc.collect()
    gc.freeze()  # long-lived state stays out of the cyclic GC's scans (no mid-run stalls)
    node.declare(keys.state, keys.metrics, *(keys.obs(k) for k in range(len(parts))))
    node.announce("world")
    metrics = Metrics(cfg, grid)

    # Wait for the launcher's start (sent once every process is alive).
    deadline = time.monotonic() + start_timeout
    while True:
        item = node.get(0.05)
        if item and item[0] == "control" and item[1]["cmd"] == "start":
            start_ns = int(item[1].get("start_ns") or time.time_ns())
            break
        if item and item[0] == "control" and item[1]["cmd"] == "quit":
            return {}
        if time.monotonic() > deadline:
            raise TimeoutError("world: no start message")

    missing_intents = 0
    clock_slips: list[dict] = []
    step_s: list[float] = []
    overhead_s: list[float] = []
    miss_steps = 0
    faults: list[dict] = []
    quit_requested = False
    t0 = start_ns
    for t in range(cfg.steps):
        for name, up in node.alive_events():
            if (name.startswith("edge/") or name in ("cloud", "channel")) and not (t == 0 and up):
                fault = {"t": t, "process": name, "event": "join" if up else "leave"}
                faults.append(fault)
                node.publish(keys.metrics, "metrics", source="fault", **fault)  # -> /faults in the recording
        if timing.lockstep:
            t0 = time.time_ns()
            batch, state = _encode_step(env, t, t0, parts)
        else:
            t0 = start_ns + int(t * timing.tpkt * 1e9)
            lag = time.time_ns() - t0
            if lag > 0.25 * timing.tpkt * 1e9:
                # The previous step overran (or the start came late): run this step on a fresh
                # clock rather than with deadlines already in the past. Counted, never hidden.
                clock_slips.append({"t": t, "lag_ms": round(lag / 1e6, 2)})
                start_ns += lag
                t0 += lag
            # The observations of step t depend only on the state after step t-1: build and
            # encode them before the step starts, so at t0 the world only hands over bytes.
            batch, state = _encode_step(env, t, t0, parts)
            sleep_until(t0)
        for k, data in enumerate(batch):  # the whole fan-out in one burst
            node.publish_raw(keys.obs(k), data)
        # After the observations (the edges' critical path): positions for the radio, goals for
        # the task manager.
        node.publish_raw(keys.state, state)
        published_ns = time.time_ns()
        intent_deadline = timing.deadline_ns(t0, "intent")
        expected = {k for k in range(len(parts)) if f"edge/{k}" in node.alive()}
        intents.begin(t, expected)
        while not intents.complete.is_set():
            wait = remaining_s(intent_deadline)
            if wait == 0.0:
                break
            intents.complete.wait(min(wait, 0.05))
            if _quit_requested(node):
                quit_requested = True
                break
            # An edge that left (or came back) changes whom the step waits for.
            intents.expect({k for k in range(len(parts)) if f"edge/{k}" in node.alive()})
        if quit_requested:
            break
        complete = intents.complete.is_set()
        got, actions, connected, intent_ns, compute, dl_missed, ul_missed, late = intents.close()
        # The step's inputs are complete when the last intent arrived (not when this thread got
        # round to noticing); at a deadline, when the deadline passed.
        done_ns = max(intent_ns) if complete and intent_ns else time.time_ns()
        lost = [k for k in range(len(parts)) if k not in got]
        missing = int(sum(len(parts[k]) for k in lost))
        missing_intents += missing
        info = env.step(actions)
        busy = (done_ns - t0) / 1e9
        step_s.append(busy)
        overhead_s.append(max(0.0, busy - compute - (2 * timing.air_s if connected.any() else 0.0)))
        if missing or dl_missed or ul_missed or late or (clock_slips and clock_slips[-1]["t"] == t):
            miss_steps += 1
        rec = StepRecord(info.t, info, env.pos.copy(), env.goals.copy(), env.episode.completed,
                         _LinkView(connected, {"connected": int(connected.sum())}), {"step": busy})
        metrics.add(rec)
        node.publish(keys.metrics, "metrics", t=t, source="world", tnct=int(env.episode.completed),
                     completed=int(info.completed.sum()), connected=np.flatnonzero(connected).astype(np.int64),
                     pos=env.pos, goals=env.goals, missing_intents=missing, step_s=busy,
                     events=info.events, wait=info.wait, actions=info.actions,
                     completed_ids=np.flatnonzero(info.completed).astype(np.int64),
                     publish_ms=(published_ns - t0) / 1e6,
                     first_intent_ms=(min(intent_ns) - t0) / 1e6 if intent_ns else -1.0,
                     last_intent_ms=(max(intent_ns) - t0) / 1e6 if intent_ns else -1.0)
    summary = metrics.summary(env, wall_s=(time.time_ns() - start_ns) / 1e9)
    summary["world"] = {"missing_intents": missing_intents, "late_intents": intents.late_total,
                        "intents_on_time": intents.on_time_total, "step_s": step_s,
                        "overhead_s": overhead_s, "miss_steps": miss_steps, "faults": faults,
                        "bad_messages": node.bad_messages, "handler_errors": node.handler_errors,
                        "last_error": node.last_error, "stopped": quit_requested,
                        "clock_slips": clock_slips}
    summary["series"] = metrics.series
    node.publish(keys.metrics, "metrics", t=env.t, source="world", final=True, summary=summary)
    return summary


def _encode_step(env, t: int, t0: int, parts) -> tuple[list[bytes], bytes]:
    batch = schemas.encode_obs_batch(t, t0, env.observe(), parts)
    state = schemas.encode("state", t=t, t0=t0, pos=env.pos, goals=env.goals, completed=env.episode.completed,
                           done=False)
    return batch, state


def _quit_requested(node: Node) -> bool:
    while True:
        item = node.get(0)
        if item is None:
            return False
        if item[0] == "control" and item[1]["cmd"] == "quit":
            return True


class _Intents:
    """Collects one step's intents on zenoh's callback thread; ``complete`` is set once every
    expected edge has answered, so the world's main thread wakes once per step, not once per
    edge. Intents for a later step wait in ``pending``; those for a closed step count as late."""

    def __init__(self, num_agents: int):
        self.n = num_agents
        self.lock = threading.Lock()
        self.complete = threading.Event()
        self.pending: dict[int, list] = {}
        self.on_time_total = 0
        self.late_total = 0
        self.t = -1
        self.open = False
        self.late = 0  # late arrivals since the last close (charged to the step being closed)
        self._reset()

    def _reset(self) -> None:
        self.actions = np.zeros(self.n, np.int64)
        self.connected = np.zeros(self.n, bool)
        self.got: set[int] = set()
        self.expected: set[int] = set()
        self.intent_ns: list[int] = []
        self.compute = 0.0
        self.dl_missed = self.ul_missed = 0

    def begin(self, t: int, expected: set[int]) -> None:
        with self.lock:
            self._reset()
            self.t, self.open = t, True
            self.complete.clear()
            for msg, recv_ns in self.pending.pop(t, []):
                self._take(msg, recv_ns)
            self.expected = expected
            if expected <= self.got:
                self.complete.set()

    def expect(self, expected: set[int]) -> None:
        with self.lock:
            self.expected = expected
            if expected <= self.got:
                self.complete.set()

    def on_message(self, kind: str, msg: dict, recv_ns: int) -> None:
        if kind != "intent":
            return
        with self.lock:
            mt = int(msg["t"])
            if mt > self.t:
                self.pending.setdefault(mt, []).append((msg, recv_ns))
            elif mt < self.t or not self.open:
                self.late += 1
                self.late_total += 1
            else:
                self._take(msg, recv_ns)
                if self.expected <= self.got:
                    self.complete.set()

    def _take(self, msg: dict, recv_ns: int) -> None:
        self.got.add(int(msg["edge"]))
        self.on_time_total += 1
        self.intent_ns.append(recv_ns)
        self.compute = max(self.compute, float(msg.get("compute_s", 0.0)))
        self.dl_missed += int(msg.get("dl_late", 0))
        self.ul_missed += int(msg.get("ul_late", 0))
        _apply_intent(msg, self.actions, self.connected)

    def close(self):
        with self.lock:
            self.open = False
            late, self.late = self.late, 0
            return (self.got, self.actions, self.connected, self.intent_ns, self.compute, self.dl_missed,
                    self.ul_missed, late)


def _apply_intent(msg: dict, actions: np.ndarray, connected: np.ndarray) -> None:
    ids = np.asarray(msg["ids"], np.int64)
    acts = np.asarray(msg["actions"], np.int64)
    ok = (ids >= 0) & (ids < len(actions)) & (acts >= 0) & (acts <= 4)
    actions[ids[ok]] = acts[ok]
    dl = np.asarray(msg.get("dl_ok", np.zeros(0, np.int64)), np.int64)
    dl = dl[(dl >= 0) & (dl < len(connected))]
    connected[dl] = True
