"""``cdc bench service``: the service-mode soak (deadlines met, losses, overhead, memory)."""
from __future__ import annotations

import json

import psutil


def bench_service(args) -> int:
    from services.runner.config import RunConfig
    from services.runner.service import run_service

    cfg = RunConfig(mode="service", map=args.map, agents=args.agents, steps=args.steps, seed=args.seed,
                    controller=args.controller, edge_processes=args.edge_processes, tpkt=args.tpkt,
                    maps_dir=args.maps_dir).validate()
    rss: dict[str, list[float]] = {}

    def sample(launch, t):
        if t % max(1, args.steps // 10) and t != args.steps - 1:
            return
        for name, p in launch.procs.items():
            try:
                rss.setdefault(name, []).append(psutil.Process(p.pid).memory_info().rss / 2**20)
            except psutil.NoSuchProcess:
                pass

    s = run_service(cfg, faults=sample)
    edge_rss = [v for k, v in rss.items() if k.startswith("edge/")]
    # Growth over the run, from the first sample after start-up (10 % into the run).
    growth = max(((v[-1] - v[1]) / v[1] for v in rss.values() if len(v) >= 3), default=0.0)
    lost_other = sum(s["bad_messages"].values()) + int(s["messages"]["unaccounted"] or 0)
    row = {
        "map": s["map"], "agents": s["agents"], "edge_processes": cfg.edge_processes, "steps": s["steps"],
        "tpkt_s": cfg.tpkt, "controller": cfg.controller,
        "steps_meeting_deadlines": round(1 - s["deadline_misses"] / max(s["steps"], 1), 5),
        "deadline_misses": s["deadline_misses"], "missing_intents": s["deadline_breakdown"]["missing_intents"],
        "clock_slips": s["deadline_breakdown"].get("clock_slips", 0), "messages": s["messages"],
        "messages_lost_unmodelled": int(lost_other),
        "overhead_ms": s["latency"]["overhead"], "step_ms": s["latency"]["step"],
        "edge_rss_mb_max": round(max((max(v) for v in edge_rss), default=0.0), 1),
        "rss_growth_max": round(growth, 4), "tnct": s["tnct"], "packets": s["packets"],
    }
    if args.json:
        print(json.dumps(row))
    else:
        for k, v in row.items():
            print(f"{k:<26} {v}")
    return 0


def add_bench_service(bsub) -> None:
    p = bsub.add_parser("service", help="service-mode soak: deadlines, losses, overhead, RSS")
    p.add_argument("--map", default="gen:random:64x64:0.2:seed=1")
    p.add_argument("--maps-dir", default=None)
    p.add_argument("--agents", type=int, default=256)
    p.add_argument("--edge-processes", type=int, default=64)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--tpkt", type=float, default=0.1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--controller", default="local-astar")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=bench_service)
