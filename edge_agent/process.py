"""The edge process: hosts one or more agents and runs their on-board loop each step.

obs(t) -> local logits [-> d2d: h_t to the edges hosting FOV peers] -> [wait for the step's
grants -> (recurrent controllers) wait for the FOV peers' h_t hosted elsewhere, up to the d2d
deadline -> UL packets for granted agents -> DL, if it arrives before the DL deadline] -> final
logits -> intent. Everything it computes comes from :mod:`edge_agent.core`; this module only
moves bytes and keeps time. NumPy only: torch is never imported here.

The step is a small state machine advanced on zenoh's callback thread as messages arrive
(``obs`` -> ``grants`` [-> ``d2d``] -> ``dl``), so a step costs no hand-over to another thread: with 64 edge
processes on two cores, each thread wake-up per message is what a fan-out's latency is made
of. The main thread only keeps time: when a stage's deadline passes with its message still
missing it closes the step with what it has (no grant: local action; no DL: local action,
counted as a DL miss). A newer ``obs`` closes a step still open the same way.

The d2d exchange (the paper's short-range broadcast among FOV peers), only for a controller with
recurrent state and a cloud to upload to: right after its local logits an edge sends, to each
other edge hosting a FOV peer of one of its agents, the h_t of those of its agents (``d2d/<that
edge>``, float32, lossless; FOV membership is symmetric, so the receiver needs exactly what it
gets). An edge whose granted agents have FOV peers hosted elsewhere waits for those edges' d2d
messages of the step before sending its ULs: until the d2d deadline (peers still unheard then
get zero rows, counted in ``d2d_missing``), in lockstep mode for every live edge it needs. The
packets themselves come from :func:`edge_agent.core.ul_packets`, as in batch mode.
"""
from __future__ import annotations

import threading
import time

import numpy as np

from services.bus.inbox import CURRENT, FUTURE, LATE, POLL_S, StepInbox
from services.bus.node import Node
from services.bus.schemas import Kind
from services.bus.timing import EmuClock, StepTiming
from services.mapf.controller import ControllerError, call_checked, controller_name
from services.mapf.grid import Grid
from services.mapf.fields import FieldCache

from . import core

IDLE_WAIT_S = 0.5
LIVE_POLL_S = POLL_S  # lockstep d2d wait: how often an edge re-checks which needed edges are alive


class _Step:
    __slots__ = ("t", "t0", "obs", "local", "compute", "stage", "deadline", "hidden", "heard", "granted",
                 "needed", "sources", "granted_ns", "ul_hidden", "intents", "load", "load_stage", "d2d_at")

    def __init__(self, t, t0, obs, local, compute, hidden=None, ul_hidden=None, intents=None):
        self.t, self.t0, self.obs, self.local, self.compute = t, t0, obs, local, compute
        self.stage = "local"
        self.deadline: int | None = None
        self.hidden = hidden  # the d2d payload of the hosted agents (obs rows; core.d2d_payload), or None
        self.ul_hidden = hidden if ul_hidden is None else ul_hidden  # their h_t for the UL
        self.intents = intents  # their pre-sampled local intents (ul_content "intents")
        self.heard: dict[int, tuple] = {}  # source edge -> (ids, hidden) heard over d2d this step
        self.granted = None
        self.needed = None  # ids of granted agents' FOV peers hosted elsewhere
        self.sources: set[int] = set()  # the edges hosting them
        self.granted_ns = 0
        self.load = 0.0  # (time dilation) the worst wall load of the step's stages (StepTiming.wall_load)
        self.load_stage = ""  # ... and the stage it came from
        self.d2d_at = 0.0  # (time dilation) the latest emulated arrival of a d2d payload heard this step

    def note_load(self, load: float, stage: str) -> None:
        if load >= self.load:
            self.load, self.load_stage = load, stage


class EdgeLoop:
    """One edge process's step logic (thread-safe; fed by :meth:`on_message`)."""

    def __init__(self, node: Node, edge_index: int, agent_ids: range, controller, grid: Grid, seed: int,
                 timing: StepTiming, has_cloud: bool, cloud_mode: str, parts: list[range] | None = None,
                 ul_content: str = "paper", sender_hidden: bool = False):
        """``parts``: every edge's agents (``services.bus.keys.edge_partition``), for the d2d
        exchange; None: this edge hosts every agent there is."""
        self.node, self.keys = node, node.keys
        self.edge_index, self.controller, self.grid, self.seed = edge_index, controller, grid, seed
        self.timing, self.has_cloud, self.cloud_mode = timing, has_cloud, cloud_mode
        self.base_timing = timing  # (adaptive dilation: each step's K comes with its observations)
        self.hosted = set(range(agent_ids.start, agent_ids.stop))
        # d2d only where there is a hidden state to hear and a UL to put it in.
        self.ul_content, self.sender_hidden = ul_content, bool(sender_hidden)
        self.d_h = core.d2d_width(ul_content, core.hidden_dim(controller))
        self.d2d = has_cloud and self.d_h > 0
        parts = parts if parts is not None else [range(0, agent_ids.stop)]
        self.n_edges = len(parts)
        self.edge_of = np.full(max(r.stop for r in parts), -1, np.int64)
        for k, r in enumerate(parts):
            self.edge_of[r.start:r.stop] = k
        self.d2d_unheard: tuple[int, set[int]] = (-1, set())  # (t, edges whose rows went out as zeros)
        self.cond = threading.Condition(threading.Lock())
        self.cur: _Step | None = None
        # grants and DL of a later step wait here (and d2d: (source edge, ids, hidden)); the open
        # step is the inbox's exactly while ``cur`` is set
        self.inbox = StepInbox()
        self.quit = False
        self.steps_limit: int | None = None
        # the open step's emulated clock (time dilation: CPU-time accounting, services/bus/timing.py)
        self.clock = EmuClock()
        self._wall_closed: tuple[int, str] | None = None  # (t, stage) of the last step a wall deadline closed
        self.stats = {"steps": 0, "ul_sent": 0, "dl_applied": 0, "dl_late": 0, "dl_missing": 0, "compute_s": [],
                      "dl_latency_s": [], "obs_latency_s": [], "late_messages": 0, "ul_after_deadline": 0,
                      "handler_cpu_s": 0.0, "handler_wall_s": 0.0, "dilation_misses": 0, "grants_missing": 0}
        if self.d2d:
            self.stats.update({"d2d_sent": 0, "d2d_heard": 0, "d2d_needed": 0, "d2d_missing": 0, "d2d_late": 0,
                               "d2d_bad": 0, "d2d_wait_s": []})

    # ------------------------------------------------------------ bus side (callback thread)
    def on_message(self, kind: str, msg: dict, recv_ns: int) -> None:
        c0, w0 = time.thread_time(), time.perf_counter()
        try:
            self._on_message(kind, msg, recv_ns)
        finally:
            self.stats["late_messages"] = self.inbox.late_total
            self.stats["handler_cpu_s"] += time.thread_time() - c0
            self.stats["handler_wall_s"] += time.perf_counter() - w0

    def _on_message(self, kind: str, msg: dict, recv_ns: int) -> None:
        with self.cond:
            if kind == Kind.CONTROL:
                if msg["cmd"] == "quit":
                    self.quit = True
                    self.cond.notify()
                return
            msg["_recv_ns"] = recv_ns
            t = int(msg.get("t", -1))
            if kind == Kind.OBS:
                self._start(msg, t)
            elif kind == Kind.D2D:
                self._on_d2d(msg, t)
            else:
                where = self.inbox.put(kind, t, msg)  # (a later step's: held; a closed one's: late)
                if where == CURRENT:
                    self._advance(kind, msg)
                elif where == LATE and self.timing.emulated and kind in (Kind.GRANTS, Kind.DL) \
                        and self._wall_closed == (t, "grants" if kind == Kind.GRANTS else "dl") \
                        and self.timing.on_time(self._arrival(msg), "ul" if kind == Kind.GRANTS else "dl"):
                    # the wall window closed the step waiting for it, yet it was on time on the
                    # emulated clock: K too small for this host
                    self.stats["dilation_misses"] += 1

    def _start(self, msg: dict, t: int) -> None:
        if not self.inbox.newer(t):
            self.inbox.count_late(Kind.OBS)
            return
        if self.cur is not None:  # a newer step began before this one closed
            self._close_missing(newer=True)
        self.inbox.begin(t)
        self.timing = self.base_timing.at(msg.get("dilation"))
        t0 = int(msg["t0"])
        self.stats["obs_latency_s"].append((msg["_recv_ns"] - t0) / 1e9)
        obs = msg["obs"]
        if self.timing.emulated:  # the observations left the world at the step's start (emulated 0)
            self.clock.begin(t, self.timing.arrival_s(0.0, t0, msg.get("_bus_ns", msg["_recv_ns"])), self.timing.tpkt)
        c0, cpu0 = time.perf_counter(), time.thread_time()
        try:
            local = core.local_logits(self.controller, obs)
        except ControllerError as e:
            # A broken controller ends this process with the one line (main prints it, the
            # launcher reports it): acting on, it would only stall every step at its deadline.
            self.stats["fatal"] = str(e)
            self.quit = True
            self.cond.notify()
            return
        hidden = core.d2d_hidden(self.controller, obs) if self.has_cloud else None
        intents = core.local_intents(self.seed, obs, local, self.controller.sample) \
            if self.has_cloud and self.ul_content == "intents" else None
        cpu = time.thread_time() - cpu0
        self.clock.charge(cpu)
        # (with dilation the compute charged is the CPU time: what it costs on a core of its own)
        st = _Step(t, t0, obs, local, cpu if self.timing.emulated else time.perf_counter() - c0,
                   core.d2d_payload(self.ul_content, hidden, intents), hidden, intents)
        if st.hidden is not None:  # the d2d payload (h_t under paper, intents under intents)
            self._send_d2d(st)
            st.heard = {src: (ids, h, at) for src, ids, h, at in self.inbox.take_all(Kind.D2D, t)}
        if not self.has_cloud:
            self._finish(st, local)
            return
        st.stage = "grants"
        st.deadline = self.timing.deadline_ns(t0, "ul")
        self.cur = st
        g = self.inbox.take(Kind.GRANTS, t)
        if g is not None:
            self._advance(Kind.GRANTS, g)
        else:
            self.cond.notify()  # the time keeper picks up the new deadline

    # ------------------------------------------------------------ d2d (the short-range exchange)
    def _send_d2d(self, st: _Step) -> None:
        """h_t of this edge's agents to each other edge hosting one of their FOV peers."""
        obs = st.obs
        if len(obs.peers) == 0:
            return
        row = np.repeat(np.arange(obs.n), np.diff(obs.peer_ptr))
        dest = self.edge_of[np.asarray(obs.peers, np.int64)]
        other = (dest >= 0) & (dest != self.edge_index)
        if not other.any():
            return
        pairs = np.unique(dest[other] * obs.n + row[other])  # (edge, row), sorted by edge then row
        edges, rows = pairs // obs.n, pairs % obs.n
        # (time dilation: the payload's emulated send time and the step's K, so the receiver
        # charges its transit as wall latency / K like any other leg of the step's path)
        emu = {"emu_s": self.clock.now, "dilation": self.timing.dilation} if self.timing.emulated else {}
        for e in np.unique(edges).tolist():
            r = rows[edges == e]
            self.node.publish(self.keys.d2d(e), Kind.D2D, t=st.t, edge=self.edge_index,
                              ids=np.ascontiguousarray(obs.agent_ids[r], np.int64),
                              hidden=np.ascontiguousarray(st.hidden[r], np.float32), sent_ns=time.time_ns(), **emu)
            self.stats["d2d_sent"] += 1

    def _on_d2d(self, msg: dict, t: int) -> None:
        if not self.d2d:
            return
        try:
            src = int(msg["edge"])
            ids = np.asarray(msg["ids"], np.int64).reshape(-1)
            hidden = np.asarray(msg["hidden"])
            ok = (hidden.dtype == np.float32 and hidden.shape == (len(ids), self.d_h)
                  and 0 <= src < self.n_edges and src != self.edge_index
                  and bool(np.all((ids >= 0) & (ids < len(self.edge_of)))) and bool(np.all(self.edge_of[ids] == src)))
        except (TypeError, ValueError, KeyError):
            ok = False
        if not ok:
            self.stats["d2d_bad"] += 1
            return
        st = self.cur
        where = self.inbox.classify(t)
        at = self._d2d_arrival(msg) if self.base_timing.emulated else 0.0
        if where == CURRENT and st.stage in ("d2d", "grants"):
            st.heard[src] = (ids, hidden, at)
            if st.stage == "d2d" and self._d2d_complete(st):
                self._send_ul(st)
        elif where == FUTURE:  # before this step's observations: kept for it
            self.inbox.hold(Kind.D2D, t, (src, ids, hidden, at))
        elif self.d2d_unheard[0] == t and src in self.d2d_unheard[1]:
            self.stats["d2d_late"] += 1  # needed, but the UL had gone out without it
            if self.base_timing.emulated and self.timing.on_time(at, "d2d"):
                self.stats["dilation_misses"] += 1  # after the wall window, on time emulated: K too small
        # (else: a step that needed nothing from this edge, e.g. none of its agents was granted)

    def _d2d_complete(self, st: _Step) -> bool:
        """Every edge hosting a needed peer has been heard (lockstep: every such edge still alive)."""
        missing = st.sources - set(st.heard)
        if missing and self.timing.lockstep:
            alive = self.node.alive()
            missing = {e for e in missing if f"edge/{e}" in alive}
        return not missing

    def _d2d_arrival(self, msg: dict) -> float:
        """A d2d payload's emulated arrival, at the K of the step it was sent in (it may come
        before this edge's own observations of that step)."""
        return self.base_timing.at(msg.get("dilation")).arrival_of(msg, msg["_recv_ns"])

    def _arrival(self, msg: dict) -> float:
        """A message's emulated arrival (time dilation, :meth:`StepTiming.arrival_of`)."""
        return self.timing.arrival_of(msg, msg["_recv_ns"])

    def _send_ul(self, st: _Step) -> None:
        if self.timing.emulated and st.needed is not None and len(st.needed):
            # the UL waited for the needed peers' d2d payloads: the clock moves to the last of them
            heard_at = [st.heard[e][2] for e in st.sources if e in st.heard]
            if heard_at:
                self.clock.arrive(max(heard_at))
            st.note_load(self.timing.wall_load(st.t0, time.time_ns(), self.clock.now, "d2d"), "d2d")
        ul_deadline = self.timing.deadline_ns(st.t0, "ul")
        if self.timing.emulated:
            past = not self.timing.on_time(self.clock.now, "ul")
        else:
            past = ul_deadline is not None and time.time_ns() > ul_deadline
        if past:
            # Past the UL deadline (a loaded edge got to its grants late): the UL could never reach
            # the channel in time and no DL will answer it, so act locally now, as the time keeper
            # would have, instead of sending it and waiting on till the DL deadline.
            self.stats["ul_after_deadline"] += 1
            self._finish(st, st.local, ul_late=1)  # a missed step (the world counts it), not a quiet one
            return
        heard: dict[int, np.ndarray] = {}
        if st.hidden is not None:
            for ids, hidden, _ in st.heard.values():
                heard.update(zip(ids.tolist(), hidden))
            if st.needed is not None and len(st.needed):
                missing = sum(1 for p in st.needed.tolist() if p not in heard)
                self.stats["d2d_needed"] += len(st.needed)
                self.stats["d2d_heard"] += len(st.needed) - missing
                self.stats["d2d_missing"] += missing
                self.stats["d2d_wait_s"].append((time.time_ns() - st.granted_ns) / 1e9)
                if missing:
                    self.d2d_unheard = (st.t, st.sources - set(st.heard))
        cpu0 = time.thread_time()
        pk = core.ul_packets(st.obs, st.granted, st.ul_hidden, self.grid.width, heard, self.ul_content, st.intents,
                             self.sender_hidden)
        self.clock.charge(time.thread_time() - cpu0)
        emu = {"emu_s": self.clock.now} if self.timing.emulated else {}
        sent = time.time_ns()
        self.node.publish(self.keys.ulb(self.edge_index), Kind.ULB, t=st.t, edge=self.edge_index, packets=pk,
                          sent_ns=sent, **emu)
        if self.timing.emulated:
            st.note_load(self.timing.wall_load(st.t0, sent, self.clock.now, "ul"), "ul")
        self.stats["ul_sent"] += len(pk)
        st.stage = "dl"
        st.deadline = self.timing.deadline_ns(st.t0, "dl")
        d = self.inbox.take(Kind.DL, st.t)
        if d is not None:
            self._advance(Kind.DL, d)
        else:
            self.cond.notify()

    # ------------------------------------------------------------ the step's stages
    def _advance(self, kind: str, msg: dict) -> None:
        st = self.cur
        if kind == Kind.GRANTS and st.stage == "grants":
            if self.timing.emulated:
                at = self.clock.arrive(self._arrival(msg))
                st.note_load(self.timing.wall_load(st.t0, msg["_recv_ns"], at, "ul"), "grants")
            granted = np.isin(st.obs.agent_ids, np.asarray(msg["ul_ids"], np.int64))
            if not granted.any():
                self._finish(st, st.local)
                return
            st.granted = granted
            if st.hidden is not None:
                st.granted_ns = time.time_ns()
                st.needed = core.d2d_needed(st.obs, granted)
                st.sources = set(self.edge_of[st.needed].tolist())
                if not self._d2d_complete(st):
                    st.stage = "d2d"
                    st.deadline = self.timing.deadline_ns(st.t0, "d2d")
                    self.cond.notify()  # the time keeper picks up the new deadline (or polls liveness)
                    return
            self._send_ul(st)
        elif kind == Kind.DL and st.stage == "dl":
            recv = msg["_recv_ns"]
            arrive = max(int(msg.get("deliver_ns", recv)), recv)
            self.stats["dl_latency_s"].append((recv - int(msg.get("sent_ns", recv))) / 1e9)
            if self.timing.emulated:
                at = self.clock.arrive(self._arrival(msg))
                st.note_load(self.timing.wall_load(st.t0, recv, at, "dl"), "dl")
                late = not self.timing.on_time(at, "dl")
            else:
                late = st.deadline is not None and arrive > st.deadline
            if late:
                self.stats["dl_late"] += 1
                self._finish(st, st.local, dl_late=1)
                return
            cpu0 = time.thread_time()
            pk_dl = {int(a): b for a, b in msg["packets"].items() if int(a) in self.hosted}
            cloud, delivered = core.dl_logits(st.obs, pk_dl, self.cloud_mode)
            final = core.final_logits(st.local, cloud, delivered, self.cloud_mode)
            self.clock.charge(time.thread_time() - cpu0)
            self.stats["dl_applied"] += int(delivered.sum())
            self._finish(st, final, dl_ok=st.obs.agent_ids[delivered])

    def _close_missing(self, newer: bool = False) -> None:
        """Close the open step without the message it waits for (its deadline passed, or
        ``newer``: the next step's observations came)."""
        st = self.cur
        if self.timing.emulated and not newer:  # the wall deadline passed: so did the emulated one
            self._wall_closed = (st.t, st.stage)
            st.note_load(1.0, f"{st.stage}-closed")  # the wall window ran out
            self.clock.arrive(self.timing.deadline_s({"grants": "ul"}.get(st.stage, st.stage)))
        if st.stage == "d2d" and not newer:  # d2d deadline: the UL goes out, unheard peers as zeros
            self._send_ul(st)
        elif st.stage == "dl":
            self.stats["dl_missing"] += 1
            self._finish(st, st.local, dl_late=1)
        else:  # no grants came by the UL deadline (they go out every step): act locally, a missed step
            self.stats["grants_missing"] += 1
            self._finish(st, st.local, ul_late=1)

    def _finish(self, st: _Step, logits: np.ndarray, dl_ok: np.ndarray | None = None, dl_late: int = 0,
                ul_late: int = 0) -> None:
        cpu0 = time.thread_time()
        actions = core.select(self.seed, st.obs, logits, self.controller.sample)
        self.clock.charge(time.thread_time() - cpu0)
        emu = {"emu_s": self.clock.now} if self.timing.emulated else {}
        sent = time.time_ns()
        if self.timing.emulated:
            st.note_load(self.timing.wall_load(st.t0, sent, self.clock.now, "intent"), "intent")
            emu["wall_load"], emu["wall_stage"] = round(st.load, 4), st.load_stage
        if ul_late:
            emu["ul_late"] = ul_late
        self.node.publish(self.keys.intent(self.edge_index), Kind.INTENT, t=st.t, edge=self.edge_index,
                          ids=st.obs.agent_ids, actions=actions,
                          dl_ok=dl_ok if dl_ok is not None else _NO_IDS, compute_s=st.compute, dl_late=dl_late,
                          sent_ns=sent, **emu)
        self.stats["compute_s"].append(st.compute)
        self.stats["steps"] += 1
        self.cur = None
        self.inbox.close()
        if self.steps_limit is not None and self.stats["steps"] >= self.steps_limit:
            self.cond.notify()  # (otherwise the time keeper sleeps on: no wake-up per step)

    # ------------------------------------------------------------ time keeper (main thread)
    def run(self, steps: int | None = None) -> dict:
        with self.cond:
            self.steps_limit = steps
            while not self.quit and (steps is None or self.stats["steps"] < steps):
                deadline = self.cur.deadline if self.cur is not None else None
                if deadline is None:
                    st = self.cur
                    if st is not None and st.stage == "d2d":  # lockstep: wait for live edges only
                        self.cond.wait(LIVE_POLL_S)
                        if self.cur is st and st.stage == "d2d" and self._d2d_complete(st):
                            self._send_ul(st)
                        continue
                    self.cond.wait(IDLE_WAIT_S)
                    continue
                wait = self.inbox.remaining_s(deadline)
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


def publishers(keys, edge_index: int, n_edges: int, has_cloud: bool, d2d: bool) -> list[str]:
    """Every key an edge publishes on, declared before it announces itself. With d2d that is
    every other edge's d2d key: as its robots move an edge meets nearly every other edge (3,974
    of the 4,032 pairs within 80 steps at 256 agents / 64 edges), and a publisher declared on first
    use took up to 100 ms of wall time inside the step (786 of those took over 2 ms), most at
    step 0 and in the first 50 steps, where the soaks' late ULs were."""
    out = [keys.intent(edge_index)] + ([keys.ulb(edge_index)] if has_cloud else [])
    if d2d:
        out += [keys.d2d(k) for k in range(n_edges) if k != edge_index]
    return out


def run_edge(node: Node, edge_index: int, agent_ids: range, controller, grid: Grid, seed: int,
             timing: StepTiming, has_cloud: bool, cloud_mode: str = "override", steps: int | None = None,
             parts: list[range] | None = None, ul_content: str = "paper", sender_hidden: bool = False) -> dict:
    # The controller keeps its agents' current fields; the cache only spares repeated BFS, so a
    # small budget keeps the on-board footprint flat over a long run. A (re)started edge resets
    # its controller: recurrent states start again from zeros.
    call_checked(lambda ids: controller.reset(grid, ids, FieldCache(grid, max_bytes=2 * 2**20), seed),
                 np.arange(agent_ids.start, agent_ids.stop), f"edge controller {controller_name(controller)}: reset")
    loop = EdgeLoop(node, edge_index, agent_ids, controller, grid, seed, timing, has_cloud, cloud_mode, parts,
                    ul_content, sender_hidden)
    node.declare(*publishers(node.keys, edge_index, loop.n_edges, has_cloud, loop.d2d))
    keys = node.keys
    if loop.d2d and timing.lockstep:
        node.watch_alive()  # a lockstep d2d wait waits only for live edges
    node.subscribe_callback(keys.obs(edge_index), loop.on_message)
    node.subscribe_callback(keys.control, loop.on_message)
    if has_cloud:
        node.subscribe_callback(keys.grants, loop.on_message)
        node.subscribe_callback(keys.dl(edge_index), loop.on_message)
    if loop.d2d:
        node.subscribe_callback(keys.d2d(edge_index), loop.on_message)
    node.announce(f"edge/{edge_index}")
    return loop.run(steps)
