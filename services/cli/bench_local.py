"""``cdc bench local``: the learned local policy against the local baselines, and its inference
cost (the runs, statistics and tables: :mod:`services.experiments.local_bench`)."""
from __future__ import annotations

import argparse
import json

from services.experiments import local_bench


def cmd_bench_local(args: argparse.Namespace) -> int:
    maps, agents, controllers, variants = local_bench.parse_inputs(args.maps, args.agents, args.seeds,
                                                                   args.controllers, args.variants, args.maps_dir)
    out: dict = {"steps": args.steps, "seeds": args.seeds}
    if not args.no_tnct:
        out["tnct"] = local_bench.tnct_table(maps, agents, range(args.seeds), controllers, variants, args.maps_dir,
                                             args.steps, args.verbose)
    timed = [c for c in controllers if c in ("local-follow", "astar-follow")]
    if timed and not args.no_inference:
        out["act"] = [r for c in timed for r in local_bench.act_times(c, args.act_map, args.maps_dir)]
    if not args.no_inference:
        from edge_agent.local_gru import WEIGHTS_DIR

        out["inference"] = local_bench.inference_times(args.inference_weights or str(WEIGHTS_DIR / "local-gru.npz"))
    if args.json:
        print(json.dumps(out))
    elif out.keys() - {"steps", "seeds"}:
        print(local_bench.format_report(out))
    return 0


def add_bench_local(bsub) -> None:
    p = bsub.add_parser("local", help="local-gru vs local-astar / astar-plain / local-gru-noil, and its inference cost")
    p.add_argument("--maps", default=None, help="comma-separated (default: " + ",".join(local_bench.BENCH_MAPS) + ")")
    p.add_argument("--maps-dir", default=None)
    p.add_argument("--agents", default="32,64,128,256")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--steps", type=int, default=128)
    p.add_argument("--controllers", default=",".join(local_bench.CONTROLLERS))
    p.add_argument("--variants", default=None, help="NAME=PATH,... exported weights run as local-gru (ablations)")
    p.add_argument("--inference-weights", default=None, help="weights for the timing (default: the shipped local-gru)")
    p.add_argument("--act-map", default="gen:random:32x32:0.2:seed=1",
                   help="map of the edge act timing (local-follow, astar-follow: planner and network together)")
    p.add_argument("--no-tnct", action="store_true")
    p.add_argument("--no-inference", action="store_true")
    p.add_argument("--json", action="store_true")
    p.add_argument("--verbose", action="store_true")
    p.set_defaults(func=cmd_bench_local)
