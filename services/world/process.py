"""The world service: ground truth and the step clock.

Each step ``t``: publish ``state`` (positions for the radio, goals for the task manager) and one
``obs`` message per edge process; collect ``intent`` messages until the intent deadline (or,
in lockstep, from every live edge process); a missing intent is "stay"; step the environment
with exactly the batch-mode rules; publish per-step ``metrics``. At the end the world publishes
the run summary (the same builder as batch mode).
"""
from __future__ import annotations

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
    grid, env = build_world(cfg)
    keys = node.keys
    parts = edge_partition(cfg.agents, cfg.edge_processes)
    node.subscribe(keys.intent_all)
    node.subscribe(keys.control)
    node.watch_alive()
    warmup()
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
    on_time_total = late_total = 0
    step_s: list[float] = []
    overhead_s: list[float] = []
    miss_steps = 0
    faults: list[dict] = []
    pending: dict[int, list] = {}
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
        else:
            t0 = start_ns + int(t * timing.tpkt * 1e9)
            lag = time.time_ns() - t0
            if lag > 0.25 * timing.tpkt * 1e9:
                # The previous step overran (or the start came late): run this step on a fresh
                # clock rather than with deadlines already in the past. Counted, never hidden.
                clock_slips.append({"t": t, "lag_ms": round(lag / 1e6, 2)})
                start_ns += lag
                t0 += lag
            sleep_until(t0)
        obs = env.observe()
        batch = []
        for k, r in enumerate(parts):
            sub = obs.slice(r.start, r.stop)
            batch.append(schemas.encode("obs", t=t, t0=t0, ids=sub.agent_ids, pos=sub.positions, goals=sub.goals,
                                        fov=sub.fov, goal_vec=sub.goal_vec, coords=sub.coords, mask=sub.mask,
                                        peer_ptr=sub.peer_ptr, peers=sub.peers, peer_pos=sub.peer_pos))
        for k, data in enumerate(batch):  # encode first, then send the whole fan-out at once
            node.publish_raw(keys.obs(k), data)
        # After the observations (the edges' critical path): positions for the radio, goals for
        # the task manager.
        node.publish(keys.state, "state", t=t, t0=t0, pos=env.pos, goals=env.goals,
                     completed=env.episode.completed, done=False)
        published_ns = time.time_ns()
        intent_ns: list[int] = []
        actions = np.zeros(cfg.agents, np.int64)
        connected = np.zeros(cfg.agents, bool)
        got: set[int] = set()
        compute = 0.0
        dl_missed = 0
        ul_missed = 0
        intent_deadline = timing.deadline_ns(t0, "intent")
        late = 0
        for msg in pending.pop(t, []):
            on_time_total += 1
            got.add(int(msg["edge"]))
            _apply_intent(msg, actions, connected)
        while True:
            expected = {k for k in range(len(parts)) if f"edge/{k}" in node.alive()}
            if expected <= got:
                break
            wait = remaining_s(intent_deadline)
            if wait == 0.0:
                break
            item = node.get(min(wait, 0.05))
            if item is None:
                continue
            kind, msg, recv_ns, _ = item
            if kind == "control" and msg["cmd"] == "quit":
                quit_requested = True
                break
            if kind != "intent":
                continue
            mt = int(msg["t"])
            if mt > t:
                pending.setdefault(mt, []).append(msg)
                continue
            if mt < t:
                late += 1
                late_total += 1
                continue
            got.add(int(msg["edge"]))
            on_time_total += 1
            intent_ns.append(recv_ns)
            compute = max(compute, float(msg.get("compute_s", 0.0)))
            dl_missed += int(msg.get("dl_late", 0))
            ul_missed += int(msg.get("ul_late", 0))
            _apply_intent(msg, actions, connected)
        if quit_requested:
            break
        done_ns = time.time_ns()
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
    summary["world"] = {"missing_intents": missing_intents, "late_intents": late_total,
                        "intents_on_time": on_time_total, "step_s": step_s,
                        "overhead_s": overhead_s, "miss_steps": miss_steps, "faults": faults,
                        "bad_messages": node.bad_messages, "stopped": quit_requested,
                        "clock_slips": clock_slips}
    summary["series"] = metrics.series
    node.publish(keys.metrics, "metrics", t=env.t, source="world", final=True, summary=summary)
    return summary


def _apply_intent(msg: dict, actions: np.ndarray, connected: np.ndarray) -> None:
    ids = np.asarray(msg["ids"], np.int64)
    acts = np.asarray(msg["actions"], np.int64)
    ok = (ids >= 0) & (ids < len(actions)) & (acts >= 0) & (acts <= 4)
    actions[ids[ok]] = acts[ok]
    dl = np.asarray(msg.get("dl_ok", np.zeros(0, np.int64)), np.int64)
    dl = dl[(dl >= 0) & (dl < len(connected))]
    connected[dl] = True
