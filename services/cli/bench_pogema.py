"""``cdc bench pogema``: our controllers inside POGEMA 1.4.0's lifelong benchmark
(:mod:`services.experiments.pogema`), mean ``avg_throughput`` with 95 % bootstrap intervals,
beside the published means of RHCR and Follower where the benchmark's raw data has them.
Argument parsing and printing only."""
from __future__ import annotations

import json


def _parse(args):
    from services.cli.errors import UsageError
    from services.experiments.pogema import CONTROLLERS, SETS

    sets = [s for s in args.sets.split(",") if s]
    for s in sets:
        if s not in SETS:
            raise UsageError(f"--sets: unknown set {s!r} ({', '.join(SETS)})")
    ctrls = [c for c in args.controllers.split(",") if c]
    for c in ctrls:
        if c not in CONTROLLERS:
            raise UsageError(f"--controllers: {c!r} is not one the adapter runs ({', '.join(CONTROLLERS)})")
    if args.maps < 2:
        raise UsageError(f"--maps: at least 2 (for an interval), got {args.maps}")
    if args.workers < 1:
        raise UsageError(f"--workers: >= 1, got {args.workers}")
    agents_over = None
    if args.agents:
        try:
            agents_over = [int(a) for a in args.agents.split(",") if a]
        except ValueError:
            raise UsageError(f"--agents: comma-separated integers, got {args.agents!r}") from None
        if min(agents_over) < 1:
            raise UsageError(f"--agents: positive integers, got {args.agents!r}")
    return sets, ctrls, agents_over


def cmd_bench_pogema(args) -> int:
    from services.cli.errors import UsageError
    from services.experiments.pogema import PogemaBenchError, pogema_table, run_pogema
    from services.experiments.pogema_ref import load_pogema

    pogema, why = load_pogema()
    if pogema is None:
        raise UsageError(f"pogema: {why}")
    sets, ctrls, agents_over = _parse(args)
    try:
        rows = run_pogema(sets, ctrls, args.maps, agents_over, args.workers)
    except PogemaBenchError as e:
        raise UsageError(str(e)) from None
    table = pogema_table(rows, sets, ctrls, agents_over)
    out = {"pogema": pogema.__version__ if hasattr(pogema, "__version__") else "1.4.0", "maps_per_cell": args.maps,
           "rows": table}
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"POGEMA lifelong benchmark (soft collisions, on_target=restart), {args.maps} maps/seeds per cell; "
          f"avg_throughput mean [95% bootstrap]")
    print(f"{'set':<10} {'N':>4} {'controller':<12} {'avg_throughput':>16} {'ms/agent-step':>14}  published RHCR / Follower")
    for r in table:
        pub = f"{r['published_rhcr']} / {r['published_follower']}" if r["published_rhcr"] is not None else ""
        print(f"{r['set']:<10} {r['agents']:>4} {r['controller']:<12} {r['avg_throughput']:>6.3f} "
              f"[{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}] {r['ms_per_agent_step']:>10.4f}  {pub}")
    return 0


def add_bench_pogema(bsub) -> None:
    p = bsub.add_parser("pogema", help="our controllers inside POGEMA's lifelong benchmark (avg_throughput)")
    p.add_argument("--sets", default="random,mazes,warehouse")
    p.add_argument("--controllers", default="local-astar,local-gru,pibt")
    p.add_argument("--agents", default=None, help="comma-separated N for every set (default: each set's own)")
    p.add_argument("--maps", type=int, default=128, help="maps (random, mazes) or seeds (warehouse) per cell")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default=None)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench_pogema)
