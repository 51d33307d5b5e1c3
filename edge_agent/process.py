"""The edge process: hosts one or more agents and runs their on-board loop each step.

obs(t) -> local logits -> [wait for the step's grants -> UL packets for granted agents -> DL,
if it arrives before the DL deadline] -> final logits -> intent. Everything it computes comes
from :mod:`edge_agent.core`; this module only moves bytes and keeps time. NumPy only: torch is
never imported here.

The step is a small state machine advanced on zenoh's callback thread as messages arrive
(``obs`` -> ``grants`` -> ``dl``), so a step costs no hand-over to another thread: with 64 edge
processes on two cores, each thread wake-up per message is what a fan-out's latency is made
of. The main thread only keeps time: when a stage's deadline passes with its message still
missing it closes the step with what it has (no grant: local action; no DL: local action,
counted as a DL miss). A newer ``obs`` closes a step still open the same way.
"""
from __future__ import annotations

import threading
import time

import numpy as np

from services.bus.node import Node
from services.bus.timing import StepTiming
from services.mapf.grid import Grid
from services.mapf.fields import FieldCache

from . import core

IDLE_WAIT_S = 0.5


class _Step:
    __slots__ = ("t", "t0", "obs", "local", "compute", "stage", "deadline")

    def __init__(self, t, t0, obs, local, compute):
        self.t, self.t0, self.obs, self.local, self.compute = t, t0, obs, local, compute
        self.stage = "local"
        self.deadline: int | None = None


class EdgeLoop:
    """One edge process's step logic (thread-safe; fed by :meth:`on_message`)."""

    def __init__(self, node: Node, edge_index: int, agent_ids: range, controller, grid: Grid, seed: int,
                 timing: StepTiming, has_cloud: bool, cloud_mode: str):
        self.node, self.keys = node, node.keys
        self.edge_index, self.controller, self.grid, self.seed = edge_index, controller, grid, seed
        self.timing, self.has_cloud, self.cloud_mode = timing, has_cloud, cloud_mode
        self.hosted = set(range(agent_ids.start, agent_ids.stop))
        self.cond = threading.Condition(threading.Lock())
        self.cur: _Step | None = None
        self.last_t = -1
        self.buffered: dict[tuple[str, int], dict] = {}
        self.quit = False
        self.steps_limit: int | None = None
        self.stats = {"steps": 0, "ul_sent": 0, "dl_applied": 0, "dl_late": 0, "dl_missing": 0, "compute_s": [],
                      "dl_latency_s": [], "obs_latency_s": [], "late_messages": 0,
                      "handler_cpu_s": 0.0}

    # ------------------------------------------------------------ bus side (callback thread)
    def on_message(self, kind: str, msg: dict, recv_ns: int) -> None:
        c0 = time.thread_time()
        try:
            self._on_message(kind, msg, recv_ns)
        finally:
            self.stats["handler_cpu_s"] += time.thread_time() - c0

    def _on_message(self, kind: str, msg: dict, recv_ns: int) -> None:
        with self.cond:
            if kind == "control":
                if msg["cmd"] == "quit":
                    self.quit = True
                    self.cond.notify()
                return
            msg["_recv_ns"] = recv_ns
            t = int(msg.get("t", -1))
            if kind == "obs":
                self._start(msg, t)
            elif self.cur is not None and self.cur.t == t:
                self._advance(kind, msg)
            elif t > self.last_t:
                self.buffered[(kind, t)] = msg
            else:
                self.stats["late_messages"] += 1  # for a step already closed: dropped

    def _start(self, msg: dict, t: int) -> None:
        if t <= self.last_t:
            self.stats["late_messages"] += 1
            return
        if self.cur is not None:  # a newer step began before this one closed
            self._close_missing()
        self.last_t = t
        for key in [key for key in self.buffered if key[1] < t]:
            del self.buffered[key]
        t0 = int(msg["t0"])
        self.stats["obs_latency_s"].append((msg["_recv_ns"] - t0) / 1e9)
        obs = msg["obs"]
        c0 = time.perf_counter()
        local = self.controller.act(obs)
        st = _Step(t, t0, obs, local, time.perf_counter() - c0)
        if not self.has_cloud:
            self._finish(st, local)
            return
        st.stage = "grants"
        st.deadline = self.timing.deadline_ns(t0, "ul")
        self.cur = st
        g = self.buffered.pop(("grants", t), None)
        if g is not None:
            self._advance("grants", g)
        else:
            self.cond.notify()  # the time keeper picks up the new deadline

    def _advance(self, kind: str, msg: dict) -> None:
        st = self.cur
        if kind == "grants" and st.stage == "grants":
            granted = np.isin(st.obs.agent_ids, np.asarray(msg["ul_ids"], np.int64))
            if not granted.any():
                self._finish(st, st.local)
                return
            pk = core.ul_packets(st.obs, granted, getattr(self.controller, "hidden", None), self.grid.width)
            self.node.publish(self.keys.ulb(self.edge_index), "ulb", t=st.t, edge=self.edge_index, packets=pk,
                              sent_ns=time.time_ns())
            self.stats["ul_sent"] += len(pk)
            st.stage = "dl"
            st.deadline = self.timing.deadline_ns(st.t0, "dl")
            d = self.buffered.pop(("dl", st.t), None)
            if d is not None:
                self._advance("dl", d)
            else:
                self.cond.notify()
        elif kind == "dl" and st.stage == "dl":
            recv = msg["_recv_ns"]
            arrive = max(int(msg.get("deliver_ns", recv)), recv)
            self.stats["dl_latency_s"].append((recv - int(msg.get("sent_ns", recv))) / 1e9)
            if st.deadline is not None and arrive > st.deadline:
                self.stats["dl_late"] += 1
                self._finish(st, st.local, dl_late=1)
                return
            pk_dl = {int(a): b for a, b in msg["packets"].items() if int(a) in self.hosted}
            cloud, delivered = core.dl_logits(st.obs, pk_dl, self.cloud_mode)
            final = core.final_logits(st.local, cloud, delivered, self.cloud_mode)
            self.stats["dl_applied"] += int(delivered.sum())
            self._finish(st, final, dl_ok=st.obs.agent_ids[delivered])

    def _close_missing(self) -> None:
        """Close the open step without the message it waits for (its deadline passed)."""
        st = self.cur
        if st.stage == "dl":
            self.stats["dl_missing"] += 1
            self._finish(st, st.local, dl_late=1)
        else:  # no grants came: nothing to send, act locally
            self._finish(st, st.local)

    def _finish(self, st: _Step, logits: np.ndarray, dl_ok: np.ndarray | None = None, dl_late: int = 0) -> None:
        actions = core.select(self.seed, st.obs, logits, self.controller.sample)
        self.node.publish(self.keys.intent(self.edge_index), "intent", t=st.t, edge=self.edge_index,
                          ids=st.obs.agent_ids, actions=actions,
                          dl_ok=dl_ok if dl_ok is not None else _NO_IDS, compute_s=st.compute, dl_late=dl_late,
                          sent_ns=time.time_ns())
        self.stats["compute_s"].append(st.compute)
        self.stats["steps"] += 1
        self.cur = None
        if self.steps_limit is not None and self.stats["steps"] >= self.steps_limit:
            self.cond.notify()  # (otherwise the time keeper sleeps on: no wake-up per step)

    # ------------------------------------------------------------ time keeper (main thread)
    def run(self, steps: int | None = None) -> dict:
        with self.cond:
            self.steps_limit = steps
            while not self.quit and (steps is None or self.stats["steps"] < steps):
                deadline = self.cur.deadline if self.cur is not None else None
                if deadline is None:
                    self.cond.wait(IDLE_WAIT_S)
                    continue
                wait = (deadline - time.time_ns()) / 1e9
                if wait > 0:
                    self.cond.wait(wait)
                    continue
                self._close_missing()
        self.stats["bad_messages"] = self.node.bad_messages
        self.stats["handler_errors"] = self.node.handler_errors
        if self.node.last_error:
            self.stats["last_error"] = self.node.last_error
        return self.stats


_NO_IDS = np.zeros(0, np.int64)


def run_edge(node: Node, edge_index: int, agent_ids: range, controller, grid: Grid, seed: int,
             timing: StepTiming, has_cloud: bool, cloud_mode: str = "override", steps: int | None = None) -> dict:
    # The controller keeps its agents' current fields; the cache only spares repeated BFS, so a
    # small budget keeps the on-board footprint flat over a long run.
    controller.reset(grid, np.arange(agent_ids.start, agent_ids.stop),
                     FieldCache(grid, max_bytes=2 * 2**20), seed)
    loop = EdgeLoop(node, edge_index, agent_ids, controller, grid, seed, timing, has_cloud, cloud_mode)
    keys = node.keys
    node.declare(keys.intent(edge_index), *((keys.ulb(edge_index),) if has_cloud else ()))
    node.subscribe_callback(keys.obs(edge_index), loop.on_message)
    node.subscribe_callback(keys.control, loop.on_message)
    if has_cloud:
        node.subscribe_callback(keys.grants, loop.on_message)
        node.subscribe_callback(keys.dl(edge_index), loop.on_message)
    node.announce(f"edge/{edge_index}")
    return loop.run(steps)
