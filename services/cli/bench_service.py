"""``cdc bench service``: the service-mode soak (deadlines met, losses, overhead, memory).

After the soak, two same-machine references: the emulator's floor (the same soak with the
no-work ``stay`` controller, ``--floor-steps``) and a bare zenoh fan-out/fan-in round over as
many processes (``--ref-rounds``). Soak minus floor is what the controller costs; floor minus
bare round is what the emulator adds to the bus."""
from __future__ import annotations

import argparse
import dataclasses
import json

import psutil


def bench_service(args) -> int:
    from services.runner.config import ConfigError, RunConfig
    from services.runner.service import run_service

    for flag, value in (("--floor-steps", args.floor_steps), ("--ref-rounds", args.ref_rounds),
                        ("--compare-steps", args.compare_steps)):
        if value < 0:
            raise ConfigError(f"{flag}: must be a non-negative integer, got {value}")

    cfg = RunConfig(mode="service", map=args.map, agents=args.agents, steps=args.steps, seed=args.seed,
                    controller=args.controller, edge_processes=args.edge_processes, tpkt=args.tpkt,
                    maps_dir=args.maps_dir, time_dilation=args.time_dilation).validate()
    rss: dict[str, list[float]] = {}

    def sample(launch, t):
        if t % max(1, args.steps // 10) and t != args.steps - 1:
            return
        procs = dict(launch.procs)
        procs["launcher"] = psutil.Process()  # the router and the recorder
        for name, p in procs.items():
            try:
                rss.setdefault(name, []).append(psutil.Process(p.pid).memory_info().rss / 2**20)
            except psutil.NoSuchProcess:
                pass

    s = run_service(cfg, faults=sample)
    edge_rss = [v for k, v in rss.items() if k.startswith("edge/")]
    # Growth over the run, from the first sample after start-up (10 % into the run).
    growths = {k: (v[-1] - v[1]) / v[1] for k, v in rss.items() if len(v) >= 3}
    worst = max(growths, key=growths.get, default=None)
    growth = growths.get(worst, 0.0)
    lost_other = sum(s["bad_messages"].values()) + int(s["messages"]["unaccounted"] or 0)
    row = {
        "map": s["map"], "agents": s["agents"], "edge_processes": cfg.edge_processes, "steps": s["steps"],
        "tpkt_s": cfg.tpkt, "controller": cfg.controller,
        "steps_meeting_deadlines": _on_time(s),
        "deadline_misses": s["deadline_misses"], "missing_intents": s["deadline_breakdown"]["missing_intents"],
        "clock_slips": s["deadline_breakdown"].get("clock_slips", 0), "messages": s["messages"],
        "messages_lost_unmodelled": int(lost_other),
        "overhead_ms": s["latency"]["overhead"], "step_ms": s["latency"]["step"],
        "edge_rss_mb_max": round(max((max(v) for v in edge_rss), default=0.0), 1),
        "rss_growth_max": round(growth, 4), "rss_growth_worst_process": worst,
        "rss_mb": {k: [round(v[1], 1), round(v[-1], 1)] for k, v in rss.items() if not k.startswith("edge/")}, "tnct": s["tnct"], "packets": s["packets"],
        "edge_cpu_ms_per_step": s.get("edge_cpu_ms_per_step"),
        "time_dilation": s["timing"].get("dilation"), "timing_faithful": s["timing"].get("faithful"),
        "timing": s["timing"], "wall_s": s["wall_s"],
    }
    if args.batch_ul:
        from services.runner.ul_compare import ul_beside_batch

        row["ul_attempts_per_step"] = ul_beside_batch(cfg, s)
    if args.compare_controller:
        # Another controller's edge cost, same machine and run (e.g. local-gru beside local-astar).
        cmp_cfg = dataclasses.replace(cfg, controller=args.compare_controller, steps=args.compare_steps).validate()
        c = run_service(cmp_cfg)
        row["compare"] = {"controller": cmp_cfg.controller, "steps": c["steps"],
                          "edge_cpu_ms_per_step": c.get("edge_cpu_ms_per_step"),
                          "overhead_ms": c["latency"]["overhead"], "steps_meeting_deadlines": _on_time(c)}
    if args.floor_steps > 0 and cfg.controller != "stay":
        # The emulator's own floor, same machine and run: the same soak with controllers that do
        # no work (``stay``); the main soak's overhead minus this is what its controller costs.
        floor_cfg = dataclasses.replace(cfg, controller="stay", steps=args.floor_steps).validate()
        f = run_service(floor_cfg)
        row["floor_stay"] = {"steps": f["steps"], "overhead_ms": f["latency"]["overhead"],
                             "steps_meeting_deadlines": _on_time(f), "record_bus": False}
        if args.floor_bus:
            # The same floor recording the raw bus too (--record-bus): what the second delivery of
            # every message to the recorder costs the step.
            fb = run_service(dataclasses.replace(floor_cfg, record_bus=True).validate())
            row["floor_stay_record_bus"] = {"steps": fb["steps"], "overhead_ms": fb["latency"]["overhead"],
                                            "steps_meeting_deadlines": _on_time(fb), "record_bus": True}
    if args.ref_rounds > 0:
        # The reference, after the run (never beside it): a bare fan-out/fan-in round over as many
        # processes, one message of the run's observation size each.
        from services.bench.fanout import bare_round
        from services.bus.keys import edge_partition
        from services.bus.schemas import encode_obs_batch
        from services.runner.batch import build_world

        _, env = build_world(cfg)
        first = edge_partition(cfg.agents, cfg.edge_processes)[:1]
        payload = len(encode_obs_batch(0, 0, env.observe(), first)[0])  # edge 0's step-0 message
        ref = bare_round(cfg.edge_processes, rounds=args.ref_rounds, payload_bytes=payload)
        row["bare_round_ms"] = ref
        if ref.get("p50"):
            row["overhead_over_bare_round_p50"] = round(row["overhead_ms"]["p50"] / ref["p50"], 2)
            for k in ("floor_stay", "floor_stay_record_bus"):
                if k in row:
                    row[k]["over_bare_round_p50"] = round(row[k]["overhead_ms"]["p50"] / ref["p50"], 2)
    if args.json:
        print(json.dumps(row))
    else:
        for k, v in row.items():
            print(f"{k:<26} {v}")
    return 0


def _on_time(summary: dict) -> float:
    """Fraction of a run's steps in which every deadline was met."""
    return round(1 - summary["deadline_misses"] / max(summary["steps"], 1), 5)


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
    p.add_argument("--ref-rounds", type=int, default=200,
                   help="rounds of the bare zenoh fan-out/fan-in reference run after the soak (0: skip)")
    p.add_argument("--floor-steps", type=int, default=200,
                   help="steps of the same soak with the no-work 'stay' controller, run after it: the "
                        "emulator's own floor (0: skip)")
    p.add_argument("--floor-bus", action=argparse.BooleanOptionalAction, default=True,
                   help="also run the floor recording the raw bus (--record-bus), beside the default recording")
    p.add_argument("--compare-controller", default=None,
                   help="after the soak, the same soak with this controller (its edge CPU per step beside)")
    p.add_argument("--compare-steps", type=int, default=200)
    p.add_argument("--time-dilation", default=None, metavar="K|auto",
                   help="emulated clock K x slower than wall time, compute charged as CPU time (docs/scale.md)")
    p.add_argument("--batch-ul", action=argparse.BooleanOptionalAction, default=True,
                   help="also run batch mode at the same settings: UL attempts per step side by side")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=bench_service)
