"""The edge process: hosts one or more agents and runs their on-board loop each step.

obs(t) -> local logits -> [d2d hidden-state exchange, if the controller has state] -> wait
for the step's grants -> UL packets for granted agents -> DL (if it arrives before the DL
deadline) -> final logits -> intent. Everything it computes comes from :mod:`edge_agent.core`;
this module only moves bytes and keeps time. NumPy only: torch is never imported here.
"""
from __future__ import annotations

import time

import numpy as np

from services.bus.node import Node
from services.bus.timing import StepTiming, remaining_s
from services.mapf.controller import Observation
from services.mapf.grid import Grid
from services.mapf.heuristics import DistanceCache

from . import core


def _obs_from_msg(msg: dict) -> Observation:
    return Observation(int(msg["t"]), np.asarray(msg["ids"], np.int64), np.asarray(msg["pos"], np.int64),
                       np.asarray(msg["goals"], np.int64), np.asarray(msg["fov"]), np.asarray(msg["goal_vec"]),
                       np.asarray(msg["coords"]), np.asarray(msg["mask"]), np.asarray(msg["peer_ptr"], np.int64),
                       np.asarray(msg["peers"], np.int64), np.asarray(msg["peer_pos"], np.int64))


def run_edge(node: Node, edge_index: int, agent_ids: range, controller, grid: Grid, seed: int,
             timing: StepTiming, has_cloud: bool, cloud_mode: str = "override", steps: int | None = None) -> dict:
    keys = node.keys
    # The controller keeps its agents' current fields; the cache only spares repeated BFS, so a
    # small budget keeps the on-board footprint flat over a long run.
    controller.reset(grid, np.arange(agent_ids.start, agent_ids.stop), DistanceCache(grid, max_bytes=2 * 2**20, compiled=False), seed)
    node.subscribe(keys.obs(edge_index))
    node.subscribe(keys.control)
    if has_cloud:
        node.subscribe(keys.grants)
        node.subscribe(keys.dl(edge_index))
    node.declare(keys.intent(edge_index), *((keys.ulb(edge_index),) if has_cloud else ()))
    node.announce(f"edge/{edge_index}")
    buffered: dict[tuple[str, int], dict] = {}
    stats = {"steps": 0, "ul_sent": 0, "dl_applied": 0, "dl_late": 0, "dl_missing": 0, "compute_s": [],
             "dl_latency_s": [], "obs_latency_s": []}
    hosted = set(range(agent_ids.start, agent_ids.stop))
    last_t = [-1]

    def wait_for(kind: str, t: int | None, deadline_ns: int | None) -> dict | None:
        """The message of ``kind`` for step ``t`` (None: the earliest step after the last one
        handled), buffering others; None once the deadline has passed."""
        if t is None:
            ts = sorted(mt for (k, mt) in buffered if k == kind and mt > last_t[0])
            if ts:
                return buffered.pop((kind, ts[0]))
        elif (kind, t) in buffered:
            return buffered.pop((kind, t))
        while True:
            # No deadline: block on the inbox (a message, quit included, wakes us at once). Long
            # slices keep dozens of idle edges from waking the CPU 20 times a second each.
            wait = remaining_s(deadline_ns, default=IDLE_WAIT_S)
            if wait == 0.0 and deadline_ns is not None:
                return None
            item = node.get(wait if wait is not None else 0.05)
            if item is None:
                continue
            k, msg, recv_ns, _ = item
            if k == "control":
                if msg["cmd"] == "quit":
                    raise _Quit()
                continue
            msg["_recv_ns"] = recv_ns
            mt = int(msg.get("t", -1))
            if k == kind and (mt == t or (t is None and mt > last_t[0])):
                return msg
            if mt >= last_t[0]:
                buffered[(k, mt)] = msg
            # older messages are late: dropped

    try:
        while steps is None or stats["steps"] < steps:
            msg = wait_for("obs", None, None)
            t = int(msg["t"])
            last_t[0] = t
            for key in [key for key in buffered if key[1] < t]:
                del buffered[key]
            t0 = int(msg["t0"])
            stats["obs_latency_s"].append((msg["_recv_ns"] - t0) / 1e9)
            obs = _obs_from_msg(msg)
            c0 = time.perf_counter()
            local = controller.act(obs)
            compute = time.perf_counter() - c0
            final = local
            dl_ok = np.zeros(0, np.int64)
            dl_late = 0
            if has_cloud:
                g = wait_for("grants", t, None if timing.lockstep else timing.deadline_ns(t0, "ul"))
                granted = np.zeros(obs.n, bool)
                if g is not None:
                    ul_ids = np.asarray(g["ul_ids"], np.int64)
                    granted = np.isin(obs.agent_ids, ul_ids)
                if granted.any():
                    pk = core.ul_packets(obs, granted, getattr(controller, "hidden", None), grid.width)
                    node.publish(keys.ulb(edge_index), "ulb", t=t, edge=edge_index, packets=pk, sent_ns=time.time_ns())
                    stats["ul_sent"] += len(pk)
                    d = wait_for("dl", t, None if timing.lockstep else timing.deadline_ns(t0, "dl"))
                    if d is None:
                        stats["dl_missing"] += 1
                        dl_late = 1
                    else:
                        arrive = int(d.get("deliver_ns", d["_recv_ns"]))
                        stats["dl_latency_s"].append((d["_recv_ns"] - int(d.get("sent_ns", d["_recv_ns"]))) / 1e9)
                        dl_deadline = timing.deadline_ns(t0, "dl")
                        if dl_deadline is not None and max(arrive, d["_recv_ns"]) > dl_deadline:
                            dl_late = 1
                            stats["dl_late"] += 1
                        else:
                            pk_dl = {int(a): b for a, b in d["packets"].items() if int(a) in hosted}
                            cloud, delivered = core.dl_logits(obs, pk_dl, cloud_mode)
                            final = core.final_logits(local, cloud, delivered, cloud_mode)
                            dl_ok = obs.agent_ids[delivered]
                            stats["dl_applied"] += int(delivered.sum())
            actions = core.select(seed, obs, final, controller.sample)
            node.publish(keys.intent(edge_index), "intent", t=t, edge=edge_index, ids=obs.agent_ids, actions=actions,
                         dl_ok=dl_ok, compute_s=compute, dl_late=dl_late, sent_ns=time.time_ns())
            stats["compute_s"].append(compute)
            stats["steps"] += 1
    except _Quit:
        pass
    stats["bad_messages"] = node.bad_messages
    return stats


IDLE_WAIT_S = 0.5


class _Quit(Exception):
    pass
