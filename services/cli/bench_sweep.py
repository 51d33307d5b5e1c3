"""``cdc bench sweep``: one sweep on the process pool and on a one-node Ray cluster, same run.

The default is issue 14's 40-cell sweep: 4 maps × N 32/64 × 5 r_ch, one seed, 128 steps, each
cell a batch-mode run through the control plane's queue (:mod:`services.control_plane.sweep_run`)
on a fresh store. Both backends get the same number of cells at once. The Ray cluster is a
``ray start --head`` on loopback that the bench starts and stops (by PID) unless
``--ray-address`` names one; its start is not timed, the driver's connect and probe are.

Argument parsing and printing only (:mod:`services.experiments.backends`). Reported: the wall
time of each sweep from the call to the last cell's end (connect included), the median cell time
(the store's claim → finish), the Ray / pool ratio, and whether every cell's TNCT and per-step
rows are identical (they must be: the same seeded code runs on both).
"""
from __future__ import annotations

import json

from services.experiments.grids import BENCH_MAPS

DEFAULT_MAPS = BENCH_MAPS


def cmd_bench_sweep(args) -> int:
    from services.cli.errors import UsageError
    from services.cli.bench_hybrid import parse_agents_rch
    from services.experiments.backends import compare_backends
    from services.mapf.maps import resolve_map

    maps = [m for m in (args.maps.split(",") if args.maps else DEFAULT_MAPS) if m]
    agents, rch = (list(x) for x in parse_agents_rch(args.agents, args.rch))
    if args.workers < 1:
        raise UsageError(f"--workers: >= 1, got {args.workers}")
    if args.steps < 1:
        raise UsageError(f"--steps: >= 1, got {args.steps}")
    for m in maps:
        resolve_map(m, args.maps_dir)  # a missing map is a one-line error naming it, before anything runs
    grid = {"map": maps, "agents": agents, "rch": rch}
    base = {"steps": args.steps, "seed": args.seed, "controller": args.controller}
    n_cells = len(maps) * len(agents) * len(rch)
    cmp = compare_backends(grid, base, args.workers, args.maps_dir, args.ray_address, args.ray_first)
    out = {"cells": n_cells, "maps": maps, "agents": agents, "rch": rch, "steps": args.steps, "seed": args.seed,
           "controller": args.controller, "workers": args.workers, **cmp}
    same, order = out["identical_cells"], out["order"]
    if args.json:
        print(json.dumps(out))
        return 0 if same == n_cells else 1
    print(f"cdc bench sweep: {n_cells} cells ({len(maps)} maps x N {agents} x r_ch {rch}), {args.steps} steps, "
          f"{args.controller}, seed {args.seed}, {args.workers} at once; order {' then '.join(order)}")
    print(f"{'backend':<8} {'wall s':>8} {'cells s':>8} {'cell p50 s':>11}  counts")
    for b in order:
        r = out["backends"][b]
        print(f"{b:<8} {r['wall_s']:>8.2f} {r['cells_wall_s']:>8.2f} {r['cell_s_median']:>11.3f}  {r['counts']}")
    print(f"ray / pool: wall {out['ray_over_pool_wall']:.3f}, median cell {out['ray_over_pool_cell_median']:.3f}; "
          f"identical TNCT and per-step rows in {same}/{n_cells} cells")
    return 0 if same == n_cells else 1


def add_bench_sweep(bsub) -> None:
    p = bsub.add_parser("sweep", help="one sweep on the process pool and on a 1-node Ray cluster: time, identity")
    p.add_argument("--maps", default=None, help="comma-separated (default " + ",".join(DEFAULT_MAPS) + ")")
    p.add_argument("--maps-dir", default=None)
    p.add_argument("--agents", default="32,64")
    p.add_argument("--rch", default="0,0.25,0.5,0.75,1")
    p.add_argument("--steps", type=int, default=128)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--controller", default="local-astar")
    p.add_argument("--workers", type=int, default=2, help="cells at once on either backend (the head's CPUs)")
    p.add_argument("--ray-address", default=None, help="a running cluster (default: start a local head)")
    p.add_argument("--ray-first", action="store_true", help="run the Ray sweep before the pool's")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench_sweep)
