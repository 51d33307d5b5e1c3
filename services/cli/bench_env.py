"""``cdc bench env``: the learning environments' speed against the batch runner's (services/envs/bench.py)."""
from __future__ import annotations

import argparse
import json


def cmd_bench_env(args: argparse.Namespace) -> int:
    from services.cli.errors import UsageError
    from services.experiments.sim_bench import default_maps_dir
    from services.envs.bench import bench_env, format_row

    if args.repeats < 1:
        raise UsageError(f"repeats: must be >= 1, got {args.repeats}")
    row = bench_env(args.map, args.agents, args.steps, args.seed, args.controller, args.rch, args.repeats,
                    args.maps_dir if args.maps_dir is not None else default_maps_dir())
    print(json.dumps(row) if args.json else format_row(row))
    return 0


def add_bench_env(bsub) -> None:
    p = bsub.add_parser("env", help="PettingZoo / vector env agent-steps/s against the batch runner's (same run)")
    p.add_argument("--map", default="random-32-32-20")
    p.add_argument("--agents", type=int, default=64)
    p.add_argument("--steps", type=int, default=128, help="horizon of each timed episode")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--controller", default="pibt", help="the cloud controller behind the channel")
    p.add_argument("--rch", type=float, default=0.5)
    p.add_argument("--maps-dir", default=None,
                   help="directory of MovingAI maps (default: $CDC_MAPS_DIR, else ../shared/maps beside the repo)")
    p.add_argument("--repeats", type=int, default=3, help="repeats; the median is reported")
    p.add_argument("--json", action="store_true", help="print the row as JSON")
    p.set_defaults(func=cmd_bench_env)
