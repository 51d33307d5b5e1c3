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

from services.bus.keys import edge_partition
from services.bus.node import Node
from services.bus.timing import StepTiming, remaining_s, sleep_until
from services.mapf.grid import Grid



def _idle(node: Node) -> dict:
    """A controller without communication: nothing goes on the air; wait for quit."""
    node.subscribe(node.keys.control)
    node.announce("channel")
    while True:
        item = node.get(0.1)
        if item and item[0] == "control" and item[1]["cmd"] == "quit":
            return {"steps": 0, "bad_messages": node.bad_messages}


def run_channel(node: Node, cfg, grid: Grid, timing: StepTiming, has_cloud: bool, hidden_dim: int = 0) -> dict:
    keys = node.keys
    if not has_cloud:
        return _idle(node)
    from .core import ChannelCore

    core = ChannelCore(grid, cfg, hidden_dim=hidden_dim)
    parts = edge_partition(cfg.agents, cfg.edge_processes)
    edge_of = np.zeros(cfg.agents, np.int64)
    for k, r in enumerate(parts):
        edge_of[r.start:r.stop] = k
    node.subscribe(keys.state)
    node.subscribe(keys.ulb_all)
    node.subscribe(keys.dltx)
    node.subscribe(keys.control)
    node.watch_alive()
    node.declare(keys.grants, keys.ulrx, keys.metrics, *(keys.dl(k) for k in range(len(parts))))
    node.announce("channel")
    buffered: dict[tuple[str, int], list] = {}
    stats = {"steps": 0, "ul_latency_s": [], "cloud_latency_s": [], "ul_late_steps": 0, "cloud_late_steps": 0,
             "late_steps": [], "exchanges": {"attempted": 0, "delivered": 0, "lost_fbl": 0, "lost_deadline": 0}}
    last_t = [-1]

    def take(kind: str, t: int | None):
        if t is None:
            ts = sorted(mt for (k, mt) in buffered if k == kind and mt > last_t[0])
            return buffered.pop((kind, ts[0]))[0] if ts else None
        lst = buffered.get((kind, t))
        if lst:
            item = lst.pop(0)
            if not lst:
                del buffered[(kind, t)]
            return item
        return None

    def pump(timeout: float) -> bool:
        """Move one inbox item into the buffer; False on quit."""
        item = node.get(timeout)
        if item is None:
            return True
        kind, msg, recv_ns, _ = item
        if kind == "control":
            return msg["cmd"] != "quit"
        mt = int(msg.get("t", -1))
        if mt >= last_t[0]:
            buffered.setdefault((kind, mt), []).append((msg, recv_ns))
        return True

    try:
        while True:
            item = take("state", None)
            while item is None:
                if not pump(0.05):
                    raise _Quit
                item = take("state", None)
            st, _ = item
            t = int(st["t"])
            t0 = int(st["t0"])
            last_t[0] = t
            for key in [k for k in buffered if k[1] < t]:
                del buffered[key]
            ul_ids, ul_rbs = core.begin(t, np.asarray(st["pos"], np.int64))
            node.publish(keys.grants, "grants", t=t, ul_ids=ul_ids, ul_rbs=ul_rbs)
            if not has_cloud:
                stats["steps"] += 1
                continue
            want = {int(k) for k in np.unique(edge_of[ul_ids])}
            ul_deadline = timing.deadline_ns(t0, "ul")
            packets: dict[int, bytes] = {}
            late: set[int] = set()
            got: set[int] = set()
            last_arrival = 0
            while True:
                item = take("ulb", t)
                if item is not None:
                    msg, recv_ns = item
                    e = int(msg["edge"])
                    got.add(e)
                    stats["ul_latency_s"].append((recv_ns - int(msg.get("sent_ns", recv_ns))) / 1e9)
                    arrive = recv_ns + int(timing.air_s * 1e9)
                    last_arrival = max(last_arrival, arrive)
                    for a, b in msg["packets"].items():
                        a = int(a)
                        if 0 <= a < cfg.agents and edge_of[a] == e:
                            packets[a] = b
                            if ul_deadline is not None and arrive > ul_deadline:
                                late.add(a)
                    continue
                alive = {k for k in want if f"edge/{k}" in node.alive()}
                if alive <= got:
                    break
                wait = remaining_s(ul_deadline)
                if wait == 0.0:
                    break
                if not pump(min(wait, 0.05)):
                    raise _Quit
            if not timing.lockstep and last_arrival:
                sleep_until(min(last_arrival, ul_deadline))
            delivered, answer = core.uplink(t, packets, late)
            if late:
                stats["ul_late_steps"] += 1
            cloud_alive = "cloud" in node.alive()
            dl_packets = None
            sent = time.time_ns()
            if cloud_alive:
                node.publish(keys.ulrx, "ulrx", t=t, packets=delivered, answer=answer, sent_ns=sent)
                cloud_deadline = timing.deadline_ns(t0, "cloud")
                while True:
                    item = take("dltx", t)
                    if item is not None:
                        msg, recv_ns = item
                        stats["cloud_latency_s"].append((recv_ns - sent) / 1e9)
                        if cloud_deadline is None or recv_ns <= cloud_deadline:
                            dl_packets = {int(a): b for a, b in msg["packets"].items()}
                        break
                    if "cloud" not in node.alive():
                        break
                    wait = remaining_s(cloud_deadline)
                    if wait == 0.0:
                        break
                    if not pump(min(wait, 0.05)):
                        raise _Quit
                if dl_packets is None and len(answer):
                    stats["cloud_late_steps"] += 1
            out = core.downlink(t, dl_packets)
            if not timing.lockstep:
                time.sleep(timing.air_s)
            per_edge: dict[int, dict] = {k: {} for k in want}
            for a, b in out.items():
                per_edge.setdefault(int(edge_of[a]), {})[a] = b
            now = time.time_ns()
            for k, pk in per_edge.items():
                node.publish(keys.dl(k), "dl", t=t, packets=pk, sent_ns=now, deliver_ns=now)
            counts = core.step_counts()
            for k2 in stats["exchanges"]:
                stats["exchanges"][k2] += counts["exchanges"].get(k2, 0)
            if counts["exchanges"]["lost_deadline"]:
                stats["late_steps"].append(t)
            g, o = core.step_record()
            node.publish(keys.metrics, "metrics", t=t, source="channel", grants=g, outcomes=o,
                         counts=counts["exchanges"])
            stats["steps"] += 1
    except _Quit:
        pass
    stats.update(core.link_totals())
    stats["bad_messages"] = node.bad_messages
    return stats


class _Quit(Exception):
    pass
