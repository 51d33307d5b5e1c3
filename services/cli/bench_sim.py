"""``cdc bench sim``: the simulator's own speed, against POGEMA 1.4.0 in the same process
(the rows and their table: :mod:`services.experiments.sim_bench`)."""
from __future__ import annotations

import argparse
import json
import sys

from services.experiments import sim_bench


def cmd_bench_sim(args: argparse.Namespace) -> int:
    from services.cli.errors import UsageError

    if args.repeats < 1:
        raise UsageError(f"repeats: must be >= 1, got {args.repeats}")
    if args.steps < 1:
        raise UsageError(f"steps: must be >= 1, got {args.steps}")
    if args.agents is not None and args.agents <= 0:
        raise UsageError(f"agents: must be a positive integer, got {args.agents}")
    maps_dir = args.maps_dir if args.maps_dir is not None else sim_bench.default_maps_dir()
    configs = sim_bench.select_configs(args.map, args.agents)
    narrowed = args.map is not None or args.agents is not None
    memory = args.memory if args.memory is not None else not narrowed
    log = None if args.json else (lambda m: print(m, file=sys.stderr, flush=True))
    rows, note = sim_bench.run_bench(configs, maps_dir, args.repeats, args.steps, args.seed, args.fov, not args.no_pogema,
                           memory, log)
    if args.json:
        print(json.dumps(rows))
    else:
        print(sim_bench.format_table(rows, note, args.repeats, args.steps))
    return 0


def add_bench_sim(bsub) -> None:
    p = bsub.add_parser("sim", help="environment and local-astar episode speed, vs POGEMA 1.4.0; batch memory")
    p.add_argument("--map", default=None, help="one map (default: random-32-32-20 and random-64-64-20)")
    p.add_argument("--agents", type=int, default=None, help="one N (default: 32, 64, 128, 256)")
    p.add_argument("--maps-dir", default=None,
                   help="directory of MovingAI maps (default: $CDC_MAPS_DIR, else ../shared/maps beside the repo)")
    p.add_argument("--repeats", type=int, default=3, help="repeats per measurement; the median is reported")
    p.add_argument("--steps", type=int, default=200, help="timed environment steps per repeat")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fov", type=int, default=7)
    p.add_argument("--no-pogema", action="store_true", help="do not run the POGEMA reference")
    mem = p.add_mutually_exclusive_group()
    mem.add_argument("--memory", dest="memory", action="store_true", default=None,
                     help="measure the den312d batch memory row (default: only when not narrowed)")
    mem.add_argument("--no-memory", dest="memory", action="store_false")
    p.add_argument("--json", action="store_true", help="print a JSON list of rows")
    p.set_defaults(func=cmd_bench_sim)
