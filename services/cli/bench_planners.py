"""``cdc bench pibt`` and ``cdc bench odrm``: the centralized planners' benchmarks
(:mod:`services.experiments.planners`; argument parsing and printing only).

``bench pibt``: PIBT with every agent connected (an ideal channel at r_ch = 1, deterministic
moves) in three versions on the same instances: ours as ``--controller pibt`` runs it (a tuned
variant: aging-distance priorities, best of 4 randomized samples per step), our plain PIBT (the
paper's lifelong PIBT: elapsed-time priorities, one sample) and the reference Python PIBT of the
PyPI package ``pymapf`` 0.9.0 (``pymapf.algorithms.pibt.pibt_step``, installed by ``make setup``;
missing, it is an error, never a silent skip), and ``odrm-astar`` for TNCT: TNCT, per-step
planning time (mean, p99) and the whole run's planning time with the distance tables included.

``bench odrm``: ``odrm-astar`` versus ``local-astar`` at r_ch = 1 with a perfect channel on the
benchmark maps (TNCT mean and 95 % confidence interval over seeds), and the per-step time of
``odrm-astar`` versus r_ch and map size (the paper's runtime-scaling figure, written as a PNG).

Every episode, the reference's included, runs through the product's batch runner
(``services.runner.batch.BatchRun``) and its cloud link (``services.runner.link.CloudLink``) with
``--channel ideal``: the planner under test is the cloud controller behind the link.
"""
from __future__ import annotations

import argparse
import json
import sys

from services.experiments.grids import BENCH_MAPS


def _print_pibt(res: dict) -> None:
    a = res["summary"]
    print(f"bench pibt  map {a['map']}  N {a['agents']}  steps {a['steps']}  seeds {a['seeds']}  "
          f"(all connected, ideal channel, deterministic moves; per-step minimum over {a['repeats']} repeats)")
    print(f"  every planner runs through {res['runner']}")
    hdr = f"  {'':10s} {'TNCT':>8s} {'plan ms mean':>13s} {'plan ms p99':>12s} {'run s (tables incl.)':>21s}"
    print(hdr)
    print(f"  {'ours':10s} {a['tnct']:8.1f} {a['plan_ms_mean']:13.3f} {a['plan_ms_p99']:12.3f} {a['run_plan_s']:21.3f}"
          f"   (tuned variant, as --controller pibt: aging-distance priority, best of 4 samples)")
    print(f"  {'ours plain':10s} {a['plain_tnct']:8.1f} {a['plain_plan_ms_mean']:13.3f} {a['plain_plan_ms_p99']:12.3f} "
          f"{a['plain_run_plan_s']:21.3f}   (elapsed priority, 1 sample: the paper's lifelong PIBT)")
    if "ref_tnct" in a:
        print(f"  {'pymapf':10s} {a['ref_tnct']:8.1f} {a['ref_plan_ms_mean']:13.3f} {a['ref_plan_ms_p99']:12.3f} "
              f"{a['ref_run_s']:21.3f}   (pymapf 0.9.0 pibt_step; tables {a['ref_tables_s']:.3f} s)")
    else:
        print(f"  pymapf     {res['reference']}")
    if "odrm_tnct" in a:
        print(f"  {'odrm-astar':10s} {a['odrm_tnct']:8.1f}")
    print("  checks: " + "  ".join(f"{k} {'ok' if v else 'FAIL'}" for k, v in res["checks"].items()))


def cmd_bench_pibt(args: argparse.Namespace) -> int:
    from services.experiments.planners import bench_pibt
    from services.experiments.pymapf_ref import ReferenceMissing

    try:
        res = bench_pibt(args.map, args.agents, args.seeds, args.steps, args.maps_dir, not args.no_reference,
                         not args.no_odrm, args.tau_ms, progress=args.verbose, repeats=args.repeats,
                         **_odrm_budget(args))
    except ReferenceMissing as e:
        print(f"cdc: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(res))
    else:
        _print_pibt(res)
    return 0


def _odrm_budget(args: argparse.Namespace) -> dict:
    """odrm-astar's budget flags, checked (a one-line error naming the flag)."""
    from cloud_server.odrm_astar import check_budget

    try:
        check_budget(args.odrm_budget, args.odrm_expansions)
    except ValueError as e:
        raise ValueError("--" + str(e).replace("_", "-", 1)) from None
    if args.tau_ms <= 0:
        raise ValueError(f"--tau-ms: must be positive, got {args.tau_ms}")
    return dict(odrm_budget=args.odrm_budget, odrm_expansions=args.odrm_expansions)


def _add_odrm_budget(p: argparse.ArgumentParser) -> None:
    from cloud_server.odrm_astar import BUDGETS, DEFAULT_EXPANSIONS

    p.add_argument("--odrm-budget", default="expansions", metavar="|".join(BUDGETS),
                   help="odrm-astar's budget per step: --odrm-expansions (reproducible) or --tau-ms wall-clock")
    p.add_argument("--odrm-expansions", type=int, default=DEFAULT_EXPANSIONS,
                   help="odrm-astar's expansion budget per step (with --odrm-budget expansions)")


def _print_odrm(res: dict) -> None:
    print(f"bench odrm  steps {res['steps']}  tau {res['budget']}  r_ch = 1, {res['link']}")
    if res["tnct"]:
        print(f"  {'map':18s} {'N':>4s} {'local-astar TNCT':>20s} {'odrm-astar TNCT':>20s} {'ran':>5s} {'t/o':>5s}  better")
        for r in res["tnct"]:
            print(f"  {r['map']:18s} {r['agents']:4d} {r['local_mean']:11.1f} ± {r['local_ci95']:5.1f}   "
                  f"{r['odrm_mean']:11.1f} ± {r['odrm_ci95']:5.1f}   {r['odrm_ran_frac']:5.2f} "
                  f"{r['odrm_timeout_frac']:5.2f}  {'yes' if r['odrm_better'] else 'NO'}")
        print("  (mean ± half-width of the 95 % t-interval over seeds; ran / t/o: fraction of steps ODrM* ran /"
              " hit the budget)")
    if res["scaling"]:
        print(f"  per-step time of odrm-astar, N = {res['scaling'][0]['agents']} (|V|: agents ODrM* planned, mean):")
        print(f"  {'map':18s} {'free':>6s} {'tau':>16s} {'r_ch':>5s} {'mean ms':>8s} {'p50':>7s} {'p90':>7s} {'p99':>7s} "
              f"{'|V|':>6s}")
        for r in res["scaling"]:
            print(f"  {r['map']:18s} {r['cells']:6d} {r['budget']:>16s} {r['rch']:5.2f} {r['step_ms_mean']:8.2f} "
                  f"{r['step_ms_p50']:7.2f} {r['step_ms_p90']:7.2f} {r['step_ms_p99']:7.2f} {r['planned_mean']:6.1f}")
    if res.get("plot"):
        print(f"  plot {res['plot']}")


def cmd_bench_odrm(args: argparse.Namespace) -> int:
    from services.experiments.planners import bench_odrm

    maps = tuple(args.maps.split(",")) if args.maps else BENCH_MAPS
    agents = tuple(int(x) for x in args.agents.split(","))
    rchs = tuple(float(x) for x in args.rch.split(","))
    if any(not 0.0 <= r <= 1.0 for r in rchs):
        raise ValueError("--rch: every value must be in [0, 1]")
    taus = tuple(float(x) for x in args.scaling_tau_ms.split(",")) if args.scaling_tau_ms else (args.tau_ms,)
    if any(t <= 0 for t in taus):
        raise ValueError("--scaling-tau-ms: every budget must be positive")
    budget = _odrm_budget(args)
    res = bench_odrm(maps, agents, args.seeds, args.steps, args.tau_ms, rchs, args.scaling_agents,
                     args.scaling_seeds, args.maps_dir, None if args.no_plot else args.plot, args.verbose,
                     tnct=not args.no_tnct, scaling=not args.no_scaling,
                     scaling_taus=taus if args.scaling_tau_ms else (), **budget)
    if args.json:
        print(json.dumps(res))
    else:
        _print_odrm(res)
    return 0


def add_bench_planners(bsub) -> None:
    p = bsub.add_parser("pibt", help="compiled PIBT vs pymapf's reference PIBT and odrm-astar (N=256)")
    p.add_argument("--map", default="random-64-64-20")
    p.add_argument("--maps-dir", default=None)
    p.add_argument("--agents", type=int, default=256)
    p.add_argument("--seeds", type=int, default=5, help="instances: seeds 0..S-1")
    p.add_argument("--steps", type=int, default=128)
    p.add_argument("--tau-ms", type=float, default=20.0,
                   help="odrm-astar wall-clock budget for the TNCT comparison (with --odrm-budget wall)")
    _add_odrm_budget(p)
    p.add_argument("--repeats", type=int, default=3,
                   help="timed repeats per instance; per-step minimum (rejects interference)")
    p.add_argument("--no-reference", action="store_true",
                   help="do not run pymapf (without this flag a missing pymapf is an error)")
    p.add_argument("--no-odrm", action="store_true", help="skip the odrm-astar TNCT comparison")
    p.add_argument("--json", action="store_true")
    p.add_argument("--verbose", action="store_true", help="print each seed's row to stderr")
    p.set_defaults(func=cmd_bench_pibt)

    q = bsub.add_parser("odrm", help="odrm-astar vs local-astar TNCT (r_ch=1) and per-step time vs r_ch, map")
    q.add_argument("--maps", default=None, help="comma-separated (default: " + ",".join(BENCH_MAPS) + ")")
    q.add_argument("--maps-dir", default=None)
    q.add_argument("--agents", default="64,128", help="comma-separated N for the TNCT table")
    q.add_argument("--seeds", type=int, default=10)
    q.add_argument("--steps", type=int, default=128)
    q.add_argument("--tau-ms", type=float, default=20.0, help="odrm-astar wall-clock budget (with --odrm-budget wall)")
    _add_odrm_budget(q)
    q.add_argument("--rch", default="0.25,0.5,0.75,1.0", help="comma-separated r_ch for the scaling figure")
    q.add_argument("--scaling-agents", type=int, default=128)
    q.add_argument("--scaling-seeds", type=int, default=2)
    q.add_argument("--scaling-tau-ms", default=None,
                   help="comma-separated wall-clock budgets for the scaling figure, one panel each "
                        "(default: one panel under the TNCT table's budget)")
    q.add_argument("--plot", default="runs/bench/odrm_scaling.png", help="PNG of the runtime-scaling figure")
    q.add_argument("--no-plot", action="store_true")
    q.add_argument("--no-tnct", action="store_true", help="only the scaling figure")
    q.add_argument("--no-scaling", action="store_true", help="only the TNCT table")
    q.add_argument("--json", action="store_true")
    q.add_argument("--verbose", action="store_true", help="print rows to stderr as they finish")
    q.set_defaults(func=cmd_bench_odrm)
