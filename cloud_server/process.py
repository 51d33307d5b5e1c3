"""The cloud process: delivered UL in, DL out. Only moves bytes and keeps time; the belief and
the plan come from :mod:`cloud_server.core` (the same calls batch mode makes).

Per step it needs the task manager's goals (``goals`` messages: the cloud never subscribes to
the world's ground-truth ``state``, so positions reach it only inside delivered UL packets) and
the channel's ``ulrx`` (delivered UL packets and the agents it may answer). Its compute time travels with the DL batch so the channel can hold it against
the cloud deadline: a slow cloud genuinely loses its DL.

The goals come at the step's start, before the delivered UL: the cloud fills their distance
fields then (:meth:`FieldCache.fill`), while the UL phase runs and it would otherwise be idle,
so the plan does not redo them against the cloud deadline. Step 0's goals (every agent's fresh
goal: 256 BFS fields, 25-40 ms on a 64 x 64 map, more than the UL phase) come before the run's
clock starts (services/world/process.py ``_clock``). The fields are a pure memo, so the plans
equal batch mode's; with time dilation the plan starts no earlier than the goals' emulated
arrival plus that BFS's CPU time, or at the UL's arrival where the fields were done before the
step began.
"""
from __future__ import annotations

import time

import numpy as np

from services.bus.inbox import POLL_S, StepInbox
from services.bus.node import Node
from services.bus.schemas import Kind
from services.bus.timing import EmuClock, StepTiming
from services.mapf.grid import Grid
from services.mapf.heuristics import DistanceCache

from .core import Belief, dl_batch, dl_packets


def subscriptions(keys) -> tuple[str, ...]:
    """Everything the cloud hears: the task manager's goals, the channel's delivered UL, control."""
    return (keys.goals, keys.ulrx, keys.control)


def run_cloud(node: Node, controller, grid: Grid, num_agents: int, seed: int, steps: int,
              hidden_dim: int = 0, timing: StepTiming | None = None) -> dict:
    """``hidden_dim``: d_h of the hidden states the edges upload (0: their controller has none);
    the belief keeps the last delivered one per agent, as batch mode's link does. ``timing``:
    with time dilation, the DL batch carries its emulated send time (the delivered UL's emulated
    arrival plus the plan's CPU time) and ``compute_s`` is that CPU time."""
    emulated = timing is not None and timing.emulated
    clock = EmuClock()  # (time dilation) the cloud's emulated clock: it plans one step at a time
    keys = node.keys
    _warm(controller)
    fields = DistanceCache(grid)
    controller.reset(grid, num_agents, fields, seed)
    if hasattr(controller, "warm_tables"):
        controller.warm_tables()  # per-map tables (hybrid's PER / p_DL) before step 0, not against its deadlines
    belief = Belief(num_agents, int(hidden_dim) or None)
    for key in subscriptions(keys):
        node.subscribe(key)
    node.declare(keys.dltx)
    node.announce("cloud")
    # A step is planned once both its goals and the channel's delivered UL are in, earliest first.
    inbox = StepInbox(hold_current=True)
    stats = {"steps": 0, "compute_s": [], "bad_ul": 0, "work_cpu_s": 0.0, "work_wall_s": 0.0, "fields_cpu_s": 0.0}
    fields_ready: dict[int, float] = {}  # step -> emulated time its goals' fields were ready
    while True:
        item = node.get(POLL_S)
        if item is None:
            continue
        kind, msg, recv_ns, _ = item
        if kind == Kind.CONTROL and msg["cmd"] == "quit":
            break
        if kind in (Kind.GOALS, Kind.ULRX):
            msg["_recv_ns"] = recv_ns
            inbox.put(kind, int(msg["t"]), msg)
        if kind == Kind.GOALS:
            c0, cpu0 = time.perf_counter(), time.thread_time()
            fields.fill(np.asarray(msg["goals"], np.int64))
            cpu = time.thread_time() - cpu0
            stats["work_cpu_s"] += cpu
            stats["work_wall_s"] += time.perf_counter() - c0
            stats["fields_cpu_s"] += cpu
            if emulated:  # sent at the step's start (t0; emulated 0), or before it (step 0's)
                t0 = int(msg.get("t0", recv_ns))
                fields_ready[int(msg["t"])] = 0.0 if time.time_ns() <= t0 else timing.at(
                    msg.get("dilation")).arrival_s(0.0, t0, int(msg.get("_bus_ns", recv_ns))) + cpu
        for t in inbox.ready(Kind.ULRX, Kind.GOALS):
            m, goals = inbox.take(Kind.ULRX, t), np.asarray(inbox.take(Kind.GOALS, t)["goals"], np.int64)
            inbox.begin(t)
            c0, cpu0 = time.perf_counter(), time.thread_time()
            ul = {int(a): b for a, b in m["packets"].items()}
            reported, bad = belief.update(t, ul, grid.width)
            answer = np.zeros(num_agents, bool)
            ans = np.asarray(m["answer"], np.int64)
            answer[ans[(ans >= 0) & (ans < num_agents)]] = True
            view = belief.view(t, goals, reported, answer)
            out, scores = dl_batch(t, controller, view, belief.peers)
            compute, cpu = time.perf_counter() - c0, time.thread_time() - cpu0
            stats["work_cpu_s"] += cpu
            stats["work_wall_s"] += compute
            emu = {}
            if emulated:  # the plan starts when the delivered UL arrives (the goals came at the step's start)
                compute = cpu
                ul_at = timing.at(m.get("dilation")).arrival_of(m, m["_recv_ns"])
                clock.begin(t, max(ul_at, fields_ready.pop(t, 0.0)), timing.tpkt)
                for old in [k for k in fields_ready if k < t]:  # steps whose UL never came
                    del fields_ready[old]
                clock.charge(cpu)
                emu["emu_s"] = clock.now
            node.publish(keys.dltx, Kind.DLTX, t=t, packets=out, compute_s=compute, sent_ns=time.time_ns(),
                         scores=None if scores is None else scores.tolist(), **emu)
            stats["compute_s"].append(compute)
            stats["bad_ul"] += bad
            stats["steps"] += 1
    stats["bad_messages"] = node.bad_messages
    stats["late_messages"] = inbox.late_total
    if hasattr(controller, "summary"):
        stats["controller"] = controller.summary()
    return stats


def _warm(controller) -> None:
    """Plan once on a 4x4 map before announcing, so the controller's kernels are compiled (or
    loaded from numba's cache) before step 0 instead of against its first two DL deadlines.
    The caller resets the controller on the real map afterwards."""
    from services.mapf.controller import CloudView
    from services.mapf.maps import empty_map

    g = empty_map(4, 4)
    controller.reset(g, 2, DistanceCache(g), 0)
    d_h = int(getattr(controller, "hidden_dim", 0) or 0)  # a controller reading hidden states gets zeros
    # Both agents report the intent "stay" while their plan moves them: a controller that plans
    # only where plan and intent disagree (hybrid-plan) runs its whole plan too.
    view = CloudView(t=0, positions=np.array([0, 15]), last_seen=np.zeros(2, np.int64), goals=np.array([15, 0]),
                     reported=np.ones(2, bool), answer=np.ones(2, bool),
                     hidden=np.zeros((2, d_h), np.float32) if d_h else None, intents=np.zeros(2, np.int64))
    dl_packets(0, controller, view, {})
