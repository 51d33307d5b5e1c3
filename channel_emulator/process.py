"""The channel process: the air interface between edges and cloud.

Per step: ``state`` (positions: the radio knows where transmitters are) -> grants to the edges ->
UL batches from edges with granted agents (each packet delivered ``air_s`` after it was handed
over; later than the UL deadline = ``lost_deadline``) -> FBL draws on the real packet sizes ->
delivered UL to the cloud -> the cloud's DL batch (later than the cloud deadline: every DL lost
to the deadline) -> DL FBL draws -> DL batches to the edges. The decisions all come from
:class:`channel_emulator.core.ChannelCore`, the same object batch mode uses.
"""
from __future__ import annotations

import time

import numpy as np

from services.bus.inbox import LATE, StepInbox
from services.bus.keys import edge_partition
from services.bus.node import Node
from services.bus.schemas import Kind
from services.bus.timing import EmuClock, StepTiming, sleep_until
from services.mapf.grid import Grid


def _idle(node: Node) -> dict:
    """A controller without communication: nothing goes on the air; wait for quit."""
    node.subscribe(node.keys.control)
    node.announce("channel")
    while True:
        item = node.get(0.1)
        if item and item[0] == Kind.CONTROL and item[1]["cmd"] == "quit":
            return {"steps": 0, "bad_messages": node.bad_messages}


# The channel's late counters, reported per step beside its packet counts (``late``). ``ul_after_step``
# counts UL packets that came after their step's record had gone out: each is an exchange attempted and
# lost to the deadline that the step's own counts could not hold, so the launcher adds them to its totals.
LATE_COUNTERS = ("ul_late_steps", "cloud_late_steps", "grants_late_steps", "dilation_misses", "ul_in_grace",
                 "ul_after_step")
# (Time dilation) how much of the cloud's wall window the UL collection may take when a UL batch
# is still missing at the UL's wall deadline: see Channel._uplink.
UL_GRACE_SHARE = 0.5


def run_channel(node: Node, cfg, grid: Grid, timing: StepTiming, has_cloud: bool, hidden_dim: int = 0,
                defer_dl: bool = False) -> dict:
    """``defer_dl``: the cloud ranks the DL candidates (its ``dltx`` carries ``scores``)."""
    if not has_cloud:
        return _idle(node)
    return ChannelLoop(node, cfg, grid, timing, hidden_dim, defer_dl).run()


class ChannelLoop:
    """The channel's step as a state machine on its main thread: ``state`` (the step's positions:
    UL grants out) -> ``uplink`` (UL batches until every live granted edge sent or the UL
    deadline; FBL draws) -> ``cloud`` (delivered UL to the cloud, its DL batch until the cloud
    deadline) -> ``downlink`` (DL FBL draws, DL batches to the edges, the step's counts). The main
    thread pumps the node's queue into a step inbox and takes each stage's messages from it:
    messages for a later step wait there; those for an earlier step are dropped (and counted)."""

    def __init__(self, node: Node, cfg, grid: Grid, timing: StepTiming, hidden_dim: int = 0, defer_dl: bool = False):
        from .core import ChannelCore

        self.node, self.keys, self.cfg, self.timing = node, node.keys, cfg, timing
        self.base_timing = timing  # (adaptive dilation: each step's K comes with its state)
        self.core = ChannelCore(grid, cfg, hidden_dim=hidden_dim, defer_dl=defer_dl)
        parts = edge_partition(cfg.agents, cfg.edge_processes)
        self.edge_of = np.zeros(cfg.agents, np.int64)
        for k, r in enumerate(parts):
            self.edge_of[r.start:r.stop] = k
        _warm(grid, cfg, hidden_dim, self.core.n)
        keys = self.keys
        for key in (keys.state, keys.ulb_all, keys.dltx, keys.control):
            node.subscribe(key)
        node.watch_alive()
        node.declare(keys.grants, keys.ulrx, keys.metrics, *(keys.dl(k) for k in range(len(parts))))
        node.announce("channel")
        # (msg, recv_ns) by kind and step; the open step's messages are held too: each stage takes its own
        self.inbox = StepInbox(hold_current=True)
        self._ul_late = False  # whether the step's ULs included a late one (counted in ul_late_steps)
        self.clock = EmuClock()  # the step's emulated clock (time dilation) and the channel's work's CPU / wall
        self._prev_t: int | None = None
        self.stats = {"dilation_misses": 0, "ul_in_grace": 0, "ul_after_step": 0, "steps": 0, "ul_latency_s": [], "cloud_latency_s": [], "ul_late_steps": 0,
                      "cloud_late_steps": 0, "grants_late_steps": 0, "late_steps": [],
                      "exchanges": {"attempted": 0, "delivered": 0, "lost_fbl": 0, "lost_deadline": 0}}
        self._reported = dict.fromkeys(LATE_COUNTERS, 0)  # the late counters as of the last step's metrics

    def run(self) -> dict:
        try:
            while True:
                t, t0, want = self._state()
                delivered, answer = self._uplink(t, t0, want)
                dl, scores = self._cloud(t, t0, delivered, answer)
                self._downlink(t, want, dl, scores)
        except _Quit:
            if self._prev_t is not None:  # the last step's UL batches that came after its DLs
                for msg, recv in self.inbox.take_all(Kind.ULB, self._prev_t):
                    self._ul_after_step(self._prev_t, msg, recv)
        self.stats.update(self.core.link_totals())
        self.stats["work_cpu_s"], self.stats["work_wall_s"] = self.clock.cpu_s, self.clock.wall_s
        self.stats["bad_messages"] = self.node.bad_messages
        self.stats["late_messages"] = self.inbox.late_total
        self.stats["unused_messages"] = dict(self.inbox.unused)  # e.g. UL batches after their UL window
        return self.stats

    def _pump(self, timeout: float) -> None:
        """Move one item of the node's queue into the step inbox; raises :class:`_Quit` on quit."""
        item = self.node.get(timeout)
        if item is None:
            return
        kind, msg, recv_ns, _ = item
        if kind == Kind.CONTROL:
            if msg["cmd"] == "quit":
                raise _Quit
            return
        t = int(msg.get("t", -1))
        if self.inbox.put(kind, t, (msg, recv_ns)) == LATE and kind == Kind.ULB:
            self._ul_after_step(t, msg, recv_ns)

    def _ul_after_step(self, t: int, msg: dict, recv_ns: int) -> None:
        """A UL batch that came after its step had closed altogether (its DLs were sent): its
        packets never reached the air in time, and its step is a late one. Counted here (that
        step's record has gone out, so they are in the run's totals, not its per-step counts)."""
        n = self.core.uplink_after_step(self._ul_batch(msg, recv_ns))
        if not n:
            return
        self.stats["ul_after_step"] += n
        self.stats["exchanges"]["attempted"] += n
        self.stats["exchanges"]["lost_deadline"] += n
        if t not in self.stats["late_steps"]:
            self.stats["late_steps"].append(t)
            self.stats["ul_late_steps"] += 1
        if self.timing.emulated and self.timing.on_time(self._arrival(msg, recv_ns) + self.timing.air_s, "ul"):
            self.stats["dilation_misses"] += 1

    # ------------------------------------------------------------------ stages
    def _state(self) -> tuple[int, int, set[int]]:
        """Wait for the next step's ``state``; send its UL grants. Returns t, t0 and the edges
        whose agents were granted."""
        inbox = self.inbox
        inbox.wait_until(None, lambda: inbox.earliest(Kind.STATE) is not None, self._pump)
        t = inbox.earliest(Kind.STATE)
        st, recv_ns = inbox.take(Kind.STATE, t)
        self._late_dl_plan()  # (at the last step's K)
        if self._prev_t is not None:  # UL batches of the last step that came after its DLs went out
            for msg, recv in inbox.take_all(Kind.ULB, self._prev_t):
                self._ul_after_step(self._prev_t, msg, recv)
        inbox.begin(t)
        self.timing = self.base_timing.at(st.get("dilation"))
        t0 = int(st["t0"])
        if self.timing.emulated:  # the state left the world at the step's start (emulated 0)
            self.clock.begin(t, self.timing.arrival_s(0.0, t0, int(st.get("_bus_ns", recv_ns))), self.timing.tpkt)
        with self.clock.work():
            ul_ids, ul_rbs = self.core.begin(t, np.asarray(st["pos"], np.int64))
        emu = {"emu_s": self.clock.now, "sent_ns": time.time_ns()} if self.timing.emulated else {}
        self.node.publish(self.keys.grants, Kind.GRANTS, t=t, ul_ids=ul_ids, ul_rbs=ul_rbs, **emu)
        self._prev_t = t
        ul_deadline = self.timing.deadline_ns(t0, "ul")
        if self.timing.emulated:
            grants_late = not self.timing.on_time(self.clock.now, "ul")
        else:
            grants_late = ul_deadline is not None and time.time_ns() > ul_deadline
        if len(ul_ids) and grants_late:
            # Grants after the UL deadline: the edges have already acted locally and send nothing.
            # A missed step, counted (it used to pass as a step without any exchange).
            self.stats["grants_late_steps"] += 1
            self.stats["late_steps"].append(t)
        return t, t0, {int(k) for k in np.unique(self.edge_of[ul_ids])}

    def _uplink(self, t: int, t0: int, want: set[int]):
        """Collect the UL batches of step t (each packet arrives ``air_s`` after it was handed
        over; after the UL deadline it is lost to the deadline), then the FBL draws."""
        ul_deadline = self.timing.deadline_ns(t0, "ul")
        packets: dict[int, bytes] = {}
        late: set[int] = set()
        got: set[int] = set()
        last_arrival = 0
        last_emu = 0.0  # (time dilation) the last UL's emulated arrival
        emulated = self.timing.emulated

        def every_live_edge_sent() -> bool:
            nonlocal last_arrival, last_emu
            for msg, recv_ns in self.inbox.take_all(Kind.ULB, t):
                got.add(int(msg["edge"]))
                arrive = recv_ns + int(self.timing.air_s * 1e9)
                last_arrival = max(last_arrival, arrive)
                batch = self._ul_batch(msg, recv_ns)
                packets.update(batch)
                if emulated:
                    emu = self._arrival(msg, recv_ns) + self.timing.air_s
                    last_emu = max(last_emu, emu)
                    if not self.timing.on_time(emu, "ul"):
                        late.update(batch)
                    elif ul_deadline is not None and recv_ns > ul_deadline:
                        self.stats["ul_in_grace"] += 1
                elif ul_deadline is not None and arrive > ul_deadline:
                    late.update(batch)
            return {k for k in want if f"edge/{k}" in self.node.alive()} <= got

        done = self.inbox.wait_until(ul_deadline, every_live_edge_sent, self._pump)
        if emulated and not done:
            # Under dilation lateness is judged on the emulated clock; the wall windows only pace
            # the roles. A batch still missing at the UL's wall deadline (its edge was descheduled
            # on this shared host) may come in part of the cloud's wall window, which the cloud
            # needs only a fraction of; one on time on the emulated clock then counts as on time,
            # as on a host with a core per process (counted: ul_in_grace). Later, it is a
            # dilation miss (_ul_after_window): K was too small.
            grace = int(UL_GRACE_SHARE * (self.timing.cloud - self.timing.ul) * self.timing.tpkt * self.timing.k * 1e9)
            done = self.inbox.wait_until(ul_deadline + grace, every_live_edge_sent, self._pump)
        if emulated:  # the channel waited for the last UL, or for the UL deadline
            self.clock.arrive(min(last_emu, self.timing.deadline_s("ul")) if done else self.timing.deadline_s("ul"))
        elif not self.timing.lockstep and last_arrival:
            sleep_until(min(last_arrival, ul_deadline))
        self._ul_late = bool(late)
        if late:
            self.stats["ul_late_steps"] += 1
        with self.clock.work():
            return self.core.uplink(t, packets, late)

    def _arrival(self, msg: dict, recv_ns: int) -> float:
        """A message's emulated arrival (time dilation; ``emu_s`` and ``sent_ns`` from its sender)."""
        return self.timing.arrival_of(msg, recv_ns)

    def _late_dl_plan(self) -> None:
        """(Time dilation) the last step's DL batch from the cloud, if it came after its wall
        window: on time on the emulated clock means K was too small for this host."""
        if self._prev_t is None or not self.timing.emulated:
            return
        for msg, recv_ns in self.inbox.take_all(Kind.DLTX, self._prev_t):
            if self.timing.on_time(self._arrival(msg, recv_ns), "cloud"):
                self.stats["dilation_misses"] += 1

    def _ul_batch(self, msg: dict, recv_ns: int) -> dict[int, bytes]:
        """A UL batch's packets from agents its edge hosts (its latency recorded)."""
        e = int(msg["edge"])
        self.stats["ul_latency_s"].append((recv_ns - int(msg.get("sent_ns", recv_ns))) / 1e9)
        out = {}
        for a, b in msg["packets"].items():
            a = int(a)
            if 0 <= a < self.cfg.agents and self.edge_of[a] == e:
                out[a] = b
        return out

    def _ul_after_window(self, t: int) -> None:
        """UL batches of step t that came after the UL window closed (so after the UL deadline):
        their packets are attempts lost to the deadline, like a late packet inside the window,
        not packets that were never sent."""
        late: dict[int, bytes] = {}
        for msg, recv_ns in self.inbox.take_all(Kind.ULB, t):
            late.update(self._ul_batch(msg, recv_ns))
            if self.timing.emulated and self.timing.on_time(self._arrival(msg, recv_ns) + self.timing.air_s, "ul"):
                self.stats["dilation_misses"] += 1  # after the wall window, on time emulated: K too small
        if late and self.core.uplink_late(late) and not self._ul_late:
            self._ul_late = True
            self.stats["ul_late_steps"] += 1

    def _cloud(self, t: int, t0: int, delivered: dict, answer):
        """Delivered UL to the cloud; its DL batch (and DL scores, when it allocates) if it comes
        before the cloud deadline."""
        if "cloud" not in self.node.alive():
            return None, None
        sent = time.time_ns()
        emulated = self.timing.emulated
        sent_emu = self.clock.now
        emu = {"emu_s": sent_emu, "dilation": self.timing.dilation} if emulated else {}
        self.node.publish(self.keys.ulrx, Kind.ULRX, t=t, packets=delivered, answer=answer, sent_ns=sent, **emu)
        cloud_deadline = self.timing.deadline_ns(t0, "cloud")
        dl_packets = scores = None

        def answered_or_gone() -> bool:
            nonlocal dl_packets, scores
            item = self.inbox.take(Kind.DLTX, t)
            if item is not None:
                msg, recv_ns = item
                if emulated:
                    arrival = self.clock.arrive(self._arrival(msg, recv_ns))
                    self.stats["cloud_latency_s"].append(arrival - sent_emu)
                    on_time = self.timing.on_time(arrival, "cloud")
                else:
                    self.stats["cloud_latency_s"].append((recv_ns - sent) / 1e9)
                    on_time = cloud_deadline is None or recv_ns <= cloud_deadline
                if on_time:
                    dl_packets = {int(a): b for a, b in msg["packets"].items()}
                    scores = _scores(msg.get("scores"), self.cfg.agents)
                return True
            return "cloud" not in self.node.alive()

        if not self.inbox.wait_until(cloud_deadline, answered_or_gone, self._pump) and emulated:
            self.clock.arrive(self.timing.deadline_s("cloud"))
        if dl_packets is None and len(answer):
            self.stats["cloud_late_steps"] += 1
        return dl_packets, scores

    def _downlink(self, t: int, want: set[int], dl_packets: dict | None, scores=None) -> None:
        """DL FBL draws, one DL batch per granted edge, the step's counts and record."""
        self._ul_after_window(t)
        with self.clock.work():
            out = self.core.downlink(t, dl_packets, scores=scores)
        if self.timing.emulated:
            self.clock.now += self.timing.air_s  # the DL's air time, on the emulated clock
        elif not self.timing.lockstep:
            time.sleep(self.timing.air_s)
        per_edge: dict[int, dict] = {k: {} for k in want}
        for a, b in out.items():
            per_edge.setdefault(int(self.edge_of[a]), {})[a] = b
        now = time.time_ns()
        emu = {"emu_s": self.clock.now} if self.timing.emulated else {}
        for k, pk in per_edge.items():
            self.node.publish(self.keys.dl(k), Kind.DL, t=t, packets=pk, sent_ns=now, deliver_ns=now, **emu)
        counts = self.core.step_counts()
        for k2 in self.stats["exchanges"]:
            self.stats["exchanges"][k2] += counts["exchanges"].get(k2, 0)
        if counts["exchanges"]["lost_deadline"]:
            self.stats["late_steps"].append(t)
        g, o = self.core.step_record()
        # The step's late counts travel with its metrics, so the run's deadline accounting stands
        # even when the final report (sent once, at quit) does not reach the launcher.
        late = {k: self.stats[k] - self._reported[k] for k in LATE_COUNTERS}
        self._reported = {k: self.stats[k] for k in LATE_COUNTERS}
        late["late_step"] = bool(self.stats["late_steps"]) and self.stats["late_steps"][-1] == t
        self.node.publish(self.keys.metrics, Kind.METRICS, t=t, source="channel", grants=g, outcomes=o,
                          counts=counts["exchanges"], late=late)
        self.stats["steps"] += 1


def _warm(grid: Grid, cfg, hidden_dim: int, n: int) -> None:
    """One step of a throwaway core before announcing, so the scheduler's and the FOV kernels are
    compiled (or loaded from numba's cache) for the argument types of a real step before step 0,
    instead of against its first grant deadlines (cold: ~0.8 s, the first 7 steps of 100 ms
    without any UL-DL exchange; warm cache: the first ~2). The real core's generator is untouched
    (lockstep still equals batch mode)."""
    from .core import ChannelCore

    core = ChannelCore(grid, cfg, hidden_dim=hidden_dim)
    pos = np.array(grid.free_cells[:n], np.int64)
    pos.flags.writeable = False  # as decoded from the wire: numba compiles read-only arrays separately
    ul_ids, _ = core.begin(0, pos)
    core.uplink(0, {int(i): bytes(16) for i in ul_ids}, set())
    core.downlink(0, None)


def _scores(raw, n: int) -> np.ndarray | None:
    """The cloud's DL scores from the wire: (N,) numbers (NaN ranks last, as in the grant rule),
    else None: rank by SNR (the message was malformed, which the cloud never sends)."""
    if raw is None:
        return None
    try:
        s = np.asarray(raw, np.float64)
    except (TypeError, ValueError):
        return None
    return s if s.shape == (n,) else None


class _Quit(Exception):
    pass
