"""``cdc bench service``: the service-mode soak (deadlines met, losses, overhead, memory); the
soak and its references are :mod:`services.experiments.service_bench`."""
from __future__ import annotations

import argparse
import json


def bench_service(args) -> int:
    from services.experiments.service_bench import check_counts, soak
    from services.runner.config import RunConfig

    if args.combine:  # soaks run one seed at a time, read together (services/experiments/soak_seeds.py)
        from services.experiments.soak_seeds import combine_files

        return _print(combine_files(args.combine), args.json, 30)

    check_counts(args.ref_rounds, args.floor_steps, args.compare_steps, args.batch_seeds)
    cfg = RunConfig(mode="service", map=args.map, agents=args.agents, steps=args.steps, seed=args.seed,
                    controller=args.controller, edge_processes=args.edge_processes, tpkt=args.tpkt,
                    maps_dir=args.maps_dir, time_dilation=args.time_dilation,
                    adaptive_dilation=args.adaptive_dilation).validate()
    row = soak(cfg, args.ref_rounds, args.floor_steps, args.floor_bus, args.compare_controller, args.compare_steps,
               batch_ul=args.batch_ul, batch_seeds=args.batch_seeds)
    return _print(row, args.json, 26)


def _print(row: dict, as_json: bool, width: int) -> int:
    if as_json:
        print(json.dumps(row))
    else:
        for k, v in row.items():
            print(f"{k:<{width}} {v}")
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
    p.add_argument("--adaptive-dilation", action=argparse.BooleanOptionalAction, default=None,
                   help="K may rise from its start step by step (default: on for auto, off for a K)")
    p.add_argument("--batch-ul", action=argparse.BooleanOptionalAction, default=True,
                   help="also run batch mode at the same settings: UL attempts per step side by side")
    p.add_argument("--batch-seeds", type=int, default=0,
                   help="also run batch mode over this many seeds (from --seed): its TNCT mean and 95 %% "
                        "interval, and whether the soak's TNCT lies inside (0: skip)")
    p.add_argument("--combine", nargs="+", default=None, metavar="FILE",
                   help="run nothing: read these soak rows (--json outputs, one per seed, the same settings) and "
                        "put their TNCT over seeds beside batch mode's at the same seeds, paired")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=bench_service)
