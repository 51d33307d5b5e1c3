"""``cdc bench plan``: ``hybrid-plan`` against ``local-gru`` and the cloud baselines, at an equal DL budget.

The grid (defaults: issue 22's must-reach grid) is maps × N × r_ch × seeds, 128 steps, FBL
channel. Variants (:data:`services.experiments.plan.VARIANTS`): ``local-gru`` (no cloud, once per
map × N × seed: the r_ch-0 column of every r_ch), ``hybrid-plan`` (every r_ch),
``hybrid-plan-snr`` (r_ch 0.25 and 0.5), ``hybrid-plan-scatter`` (r_ch 0.5, 0.75 and 1), ``pibt``, ``pibt+local-gru`` (``pibt`` over local-gru
with intent ULs), ``odrm-astar`` — every cloud variant under ``hybrid-plan``'s radio
(``dl_budget = "binding"``) — and ``pibt-full-dl`` (``pibt`` under ``dl_budget = "k_o"``, the
labelled full-DL reference). odrm-astar's cells run last.

Every episode is a cell of a sweep in the store of ``--data-dir``; a cell completed in any earlier
``cdc bench plan`` run of that store is never run again, so ``--maps``, ``--agents``, ``--rch``,
``--seeds`` and ``--only`` fill the grid piece by piece, and ``--no-run`` reports what the store
holds. The report lists the requested grid's cells that have no result; a verdict that needs them
is "undecided". Argument parsing and printing only: the work is :mod:`services.experiments.plan`.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _log(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _list(flag: str, text: str, conv, what: str) -> tuple:
    from services.cli.errors import UsageError

    try:
        out = tuple(conv(s.strip()) for s in text.split(",") if s.strip())
    except ValueError:
        raise UsageError(f"{flag}: comma-separated {what}, got {text!r}") from None
    if not out:
        raise UsageError(f"{flag}: empty list")
    return out


def parse_seeds(text: str) -> tuple[int, ...]:
    """``--seeds``: a range ``A-B`` or a comma-separated list of non-negative integers."""
    from services.cli.errors import UsageError

    t = text.strip()
    if "-" in t.lstrip("-") and "," not in t and not t.startswith("-"):
        a, _, b = t.partition("-")
        try:
            lo, hi = int(a), int(b)
        except ValueError:
            raise UsageError(f"--seeds: a range A-B or comma-separated integers, got {text!r}") from None
        if hi < lo:
            raise UsageError(f"--seeds: empty range {text!r}")
        seeds = tuple(range(lo, hi + 1))
    else:
        seeds = _list("--seeds", t, int, "integers")
    if min(seeds) < 0:
        raise UsageError(f"--seeds: non-negative integers, got {text!r}")
    if len(set(seeds)) != len(seeds):
        raise UsageError(f"--seeds: repeated seed in {text!r}")
    return seeds


def _check(args) -> tuple:
    """The parsed flags: (maps, agents, rch, seeds, only); a bad one is a UsageError naming it."""
    from services.cli.errors import UsageError
    from services.experiments.plan import PLAN_AGENTS, PLAN_MAPS, PLAN_RCH, VARIANTS
    from services.mapf.maps import resolve_map

    maps = _list("--maps", args.maps, str, "map names") if args.maps is not None else PLAN_MAPS
    agents = _list("--agents", args.agents, int, "integers") if args.agents is not None else PLAN_AGENTS
    rch = _list("--rch", args.rch, float, "numbers") if args.rch is not None else PLAN_RCH
    seeds = parse_seeds(args.seeds)
    if min(agents) < 1:
        raise UsageError(f"--agents: positive integers, got {args.agents!r}")
    if min(rch) < 0 or max(rch) > 1:
        raise UsageError(f"--rch: values in [0, 1], got {args.rch!r}")
    if len(seeds) < 2:
        raise UsageError(f"--seeds: need at least 2 seeds for an interval, got {args.seeds!r}")
    if args.steps < 1:
        raise UsageError(f"--steps: >= 1, got {args.steps}")
    if args.workers < 1:
        raise UsageError(f"--workers: >= 1, got {args.workers}")
    only = None
    if args.only is not None:
        only = set(_list("--only", args.only, str, "variant names"))
        bad = sorted(only - set(VARIANTS))
        if bad:
            raise UsageError(f"--only: unknown variant {bad[0]!r} (known: {', '.join(VARIANTS)})")
    for m in maps:
        try:
            resolve_map(m, args.maps_dir)
        except ValueError as e:
            raise UsageError(f"--maps: {str(e).splitlines()[0]}") from None
    return maps, agents, rch, seeds, only


def cmd_bench_plan(args: argparse.Namespace) -> int:
    from services.cli.errors import UsageError
    from services.experiments.plan import jobs, report, resolved, run_plan, tables
    from services.experiments.sweeps import SweepRunner

    maps, agents, rch, seeds, only = _check(args)
    js = jobs(maps, agents, rch, seeds, args.steps, only, onboard=args.onboard)
    if not js:
        raise UsageError("--only / --rch: no episode in this grid (hybrid-plan-snr runs at r_ch 0.25, 0.5 only; "
                         "hybrid-plan-scatter at 0.5, 0.75, 1 only; "
                         "the cloud baselines at r_ch > 0 only)")
    try:
        for j in js:
            resolved(j["cell"])
    except ValueError as e:
        line = str(e).splitlines()[0]
        raise UsageError(f"--onboard: {line.removeprefix('local: ')}" if line.startswith("local:")
                         else f"--only: {line}") from None
    runner = SweepRunner(Path(args.data_dir), args.maps_dir, "pool", None, args.workers)
    rc, results = run_plan(js, runner, _log if args.verbose else (lambda _: None), run=not args.no_run)
    missing = len(js) - sum(1 for j in js if json.dumps(j["cell"], sort_keys=True) in results)
    if missing:
        _log(f"cdc bench plan: {missing} of {len(js)} episodes have no result"
             f"{'' if args.no_run else f' (see the sweeps in {args.data_dir})'}; the report names them")
    out = report(js, results, maps, agents, rch, seeds, onboard=args.onboard)
    text = tables(out)
    if args.out:
        dest = Path(args.out)
        md = dest.with_suffix(".md") if dest.suffix != ".md" else dest.with_name(dest.name + ".md")
        dest.write_text(json.dumps(out, indent=1))
        md.write_text(text + "\n")
    print(json.dumps(out) if args.json else text)
    return rc


def add_bench_plan(bsub) -> None:
    from services.experiments.plan import PLAN_AGENTS, PLAN_MAPS, PLAN_RCH

    p = bsub.add_parser("plan", help="hybrid-plan vs local-gru / pibt / pibt+local-gru / odrm-astar at equal DL budget")
    p.add_argument("--maps", default=None, help="comma-separated (default: " + ",".join(PLAN_MAPS) + ")")
    p.add_argument("--maps-dir", default="../shared/maps")
    p.add_argument("--agents", default=None, help="comma-separated (default: " + ",".join(map(str, PLAN_AGENTS)) + ")")
    p.add_argument("--rch", default=None, help="comma-separated (default: " + ",".join(f"{r:g}" for r in PLAN_RCH) + ")")
    p.add_argument("--seeds", default="0-9", help="a range A-B or a comma-separated list (default 0-9)")
    p.add_argument("--steps", type=int, default=128)
    p.add_argument("--only", default=None, help="run and report only these variants (comma-separated)")
    p.add_argument("--workers", type=int, default=1, help="episodes at once")
    p.add_argument("--onboard", default=None, metavar="NAME",
                   help="the on-board controller under the hybrid-plan variants (default: its own, local-gru); "
                        "the baselines are unchanged, so the same store reports both")
    p.add_argument("--data-dir", default="runs/bench-plan",
                   help="the sweep store: completed episodes are never run twice, whatever grid ran them")
    p.add_argument("--no-run", action="store_true", help="report the stored results only; run nothing")
    p.add_argument("--out", default=None, help="also write the report JSON here (and the markdown beside it, .md)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--verbose", action="store_true")
    p.set_defaults(func=cmd_bench_plan)
