"""``cdc bench plugin``: what the plugin path adds to a batch episode (services/experiments/plugin_bench.py)."""
from __future__ import annotations

import json


def cmd_bench_plugin(args) -> int:
    from services.cli.errors import UsageError
    from services.experiments.plugin_bench import measure

    if args.repeats < 1:
        raise UsageError(f"--repeats: must be >= 1, got {args.repeats}")
    if args.agents < 1 or args.steps < 1:
        raise UsageError(f"--agents/--steps: must be >= 1, got {args.agents}/{args.steps}")
    out = measure(args.repeats, args.map, args.agents, args.steps, args.seed)
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{out['builtin']} {out['median_s'][out['builtin']]:.3f} s  {out['plugin']} "
              f"{out['median_s'][out['plugin']]:.3f} s per episode (median of {out['repeats']})  "
              f"wall ratio {out['ratio']:.4f} (bound {out['bound']:.2f})  CPU ratio {out['cpu_ratio']:.4f}  "
              f"lookup once {out['lookup_once_ms']:.1f} ms  same results {out['same_results']}")
    return 0 if out["ok"] and out["same_results"] else 1


def add_bench_plugin(bsub) -> None:
    p = bsub.add_parser("plugin", help="a controller registered as a plugin against the same built-in (same run, ratio)")
    p.add_argument("--repeats", type=int, default=31, help="episodes per side, alternating; medians compared")
    p.add_argument("--map", default="gen:random:32x32:0.2:seed=1")
    p.add_argument("--agents", type=int, default=256)
    p.add_argument("--steps", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench_plugin)
