"""``cdc bench hybrid``: the paper's method against its baselines under the same FBL channel.

Every run is a real batch episode (``BatchRun``: 128 steps, stochastic kernel, FBL channel), every
controller on the same seeds 0..S-1, so each claim is tested on per-seed (paired) differences
beside the marginal means with 95 % t-intervals. Parts (each a list of cells):

- ``grid``: ``hybrid``, ``odrm-astar``, ``pibt`` at every r_ch in ``--rch`` (r_ch = 0 only for
  ``hybrid``: there it is ``local-gru`` with a silent link), and ``local-gru`` (no link, once per
  map and N) on every map and N.
- ``ablation``: ``hybrid-noeem`` at r_ch = 0.5 on every map and N (``--ablation-dl-share``: both
  controllers under a binding DL budget ``C_DL = max(1, round(share · K_o))`` instead of the
  default ``C_DL = K_o``; then the ablation's ``hybrid`` episodes are its own, not the grid's).
- ``allocator``: ``hybrid`` (the event-aware score) vs ``hybrid-snr`` (SNR rank) at r_ch ∈
  {0.25, 0.5}, N in ``--allocator-agents`` (default 64, 128), with a DL budget that binds: ``C_DL = max(1, round(dl_share · K_o))`` RBs
  (``--dl-share``, default 0.25; with the default budget C_DL = K_o every UL-delivered agent gets
  its DL, since a hidden-state UL loses ~half its packets, and no allocator could differ).
- ``timing``: the cloud's compute per step (the wall time of ``plan``, context build included),
  at N = 256, r_ch = 1, on random-32-32-20 and random-64-64-20: ``hybrid`` over every seed's full
  episode (the grid's episodes when the grid runs them), ``odrm-astar`` over 3 seeds of
  ``--timing-steps`` (default 32) steps
  with its budget ``--timing-tau-ms`` (default 1000 ms: the 20 ms default caps ODrM*'s time by
  construction and would hide how it grows with the map).

``--channel ideal`` runs every episode on the lossless channel (no FBL loss on UL or DL, the same
grants): with ``--only hybrid`` it bounds what any smaller UL could give the hybrid (a smaller UL
can at best lose nothing). The report's header names the channel.

Every episode is a cell of a sweep in the store of ``--data-dir`` (default ``runs/bench-hybrid``),
run by the control plane's queue on the process pool or on Ray (``--backend``), named by its
controllers and the cloud checkpoint's SHA-256, so a rerun (or an interrupted run) resumes and
runs only the cells that did not complete. ``--workers`` cells run at once (torch and BLAS one
thread each). Argument parsing and printing only: the job lists, the runner and the report are
:mod:`services.experiments` (:mod:`~services.experiments.grids`, :mod:`~services.experiments.hybrid`,
:mod:`~services.experiments.reports`).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from services.experiments.grids import BENCH_MAPS, HYBRID_AGENTS, HYBRID_PARTS, PAPER_RCH


def _log(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def parse_agents_rch(agents_text: str, rch_text: str) -> tuple[tuple[int, ...], tuple[float, ...]]:
    """``--agents`` and ``--rch`` of a grid bench: positive integers and values in [0, 1]."""
    from services.cli.errors import UsageError

    try:
        agents = tuple(int(s) for s in agents_text.split(",") if s)
        rch = tuple(float(s) for s in rch_text.split(",") if s)
    except ValueError:
        raise UsageError("--agents / --rch: comma-separated numbers") from None
    if not agents or min(agents) < 1:
        raise UsageError(f"--agents: positive integers, got {agents_text!r}")
    if not rch or min(rch) < 0 or max(rch) > 1:
        raise UsageError(f"--rch: values in [0, 1], got {rch_text!r}")
    return agents, rch


def _check(args) -> tuple:
    """The parsed flags: (maps, agents, rch, parts, seeds, allocator N); a bad one is a UsageError naming it."""
    from services.cli.errors import UsageError
    from services.mapf.maps import resolve_map
    from services.runner.config import CHANNELS

    maps = tuple(s for s in args.maps.split(",") if s) if args.maps else BENCH_MAPS
    agents, rch = parse_agents_rch(args.agents, args.rch)
    if args.seeds < 2:
        raise UsageError(f"--seeds: need at least 2 seeds for an interval, got {args.seeds}")
    if not 0 < args.dl_share <= 1:
        raise UsageError(f"--dl-share: in (0, 1], got {args.dl_share}")
    if args.channel not in CHANNELS:
        raise UsageError(f"--channel: one of {', '.join(CHANNELS)}, got {args.channel!r}")
    if args.ablation_dl_share is not None and not 0 < args.ablation_dl_share <= 1:
        raise UsageError(f"--ablation-dl-share: in (0, 1], got {args.ablation_dl_share}")
    parts = tuple(s for s in args.parts.split(",") if s)
    if set(parts) - set(HYBRID_PARTS) or not parts:
        raise UsageError(f"--parts: {', '.join(HYBRID_PARTS)}; got {args.parts!r}")
    if args.workers < 1:
        raise UsageError(f"--workers: >= 1, got {args.workers}")
    for m in maps:
        resolve_map(m, args.maps_dir)
    if args.first_seed < 0:
        raise UsageError(f"--first-seed: >= 0, got {args.first_seed}")
    try:
        alloc_n = tuple(int(s) for s in args.allocator_agents.split(",") if s)
    except ValueError:
        raise UsageError(f"--allocator-agents: comma-separated integers, got {args.allocator_agents!r}") from None
    if args.timing_steps < 2:
        raise UsageError(f"--timing-steps: >= 2, got {args.timing_steps}")
    return maps, agents, rch, parts, list(range(args.first_seed, args.first_seed + args.seeds)), alloc_n


def cmd_bench_hybrid(args: argparse.Namespace) -> int:
    from services.cli.errors import UsageError
    from services.experiments.grids import hybrid_jobs
    from services.experiments.hybrid import checkpoints, report, run_hybrid
    from services.experiments.reports import hybrid_tables
    from services.experiments.sweeps import SweepRunner

    maps, agents, rch, parts, seeds, alloc_n = _check(args)
    jobs = hybrid_jobs(parts, maps, agents, rch, seeds, args.steps, args.maps_dir, args.dl_share, args.timing_tau_ms,
                       args.timing_steps, alloc_n, args.channel, args.ablation_dl_share)
    if args.only:
        keep = set(s for s in args.only.split(",") if s)
        jobs = [j for j in jobs if j["controller"] in keep]
    try:
        ckpt = checkpoints({j["controller"] for j in jobs})
    except FileNotFoundError as e:
        raise UsageError(str(e)) from None
    runner = SweepRunner(Path(args.data_dir), args.maps_dir, args.backend, args.ray_address, args.workers)
    rc, results = run_hybrid(jobs, runner, ckpt, _log if args.verbose else (lambda _: None))
    if rc:
        _log(f"cdc bench hybrid: {len(jobs) - len(results)} of {len(jobs)} episodes did not complete "
             f"(see the sweeps in {args.data_dir}); reporting the others")
    out = report(jobs, results, ckpt, seeds)
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))
    print(json.dumps(out) if args.json else hybrid_tables(out))
    return rc


def add_bench_hybrid(bsub) -> None:
    p = bsub.add_parser("hybrid", help="hybrid vs odrm-astar / local-gru / pibt, its ablation, DL allocators, cloud time")
    p.add_argument("--maps", default=None, help="comma-separated (default: " + ",".join(BENCH_MAPS) + ")")
    p.add_argument("--maps-dir", default=None)
    p.add_argument("--agents", default=",".join(str(n) for n in HYBRID_AGENTS))
    p.add_argument("--rch", default=",".join(f"{r:g}" for r in PAPER_RCH))
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--first-seed", type=int, default=0, help="seeds first .. first+S-1 (model selection: 100)")
    p.add_argument("--steps", type=int, default=128)
    p.add_argument("--parts", default="grid,ablation,allocator,timing")
    p.add_argument("--dl-share", type=float, default=0.25, help="allocator part: C_DL = round(share * K_o) RBs")
    p.add_argument("--ablation-dl-share", type=float, default=None,
                   help="ablation part: a binding DL budget C_DL = round(share * K_o) RBs (default: C_DL = K_o)")
    p.add_argument("--channel", default="fbl",
                   help="every episode's channel (ideal: no packet loss; an upper bound for a smaller UL)")
    p.add_argument("--timing-tau-ms", type=float, default=1000.0, help="timing part: odrm-astar's plan budget")
    p.add_argument("--timing-steps", type=int, default=32, help="timing part: steps per episode (3 seeds)")
    p.add_argument("--allocator-agents", default="64,128", help="allocator part: the N it runs at")
    p.add_argument("--workers", type=int, default=2, help="episodes at once")
    p.add_argument("--backend", default="pool", choices=["pool", "ray"])
    p.add_argument("--ray-address", default=None)
    p.add_argument("--only", default=None, help="run only these controllers' episodes (e.g. to fill the store)")
    p.add_argument("--data-dir", default="runs/bench-hybrid",
                   help="the sweep store: a rerun resumes, completed episodes are never run twice")
    p.add_argument("--out", default=None, help="also write the report JSON here")
    p.add_argument("--json", action="store_true")
    p.add_argument("--verbose", action="store_true")
    p.set_defaults(func=cmd_bench_hybrid)
