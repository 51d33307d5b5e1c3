"""``cdc reproduce tnct|runtime|ablation|training|allocator|service|all|report``: the paper's
grids as sweeps, and its claims tested on paired per-seed differences (``all``: every part in
order, then the report).

Argument parsing and printing only: the grids, the runner, the verdicts, the report and the
figures are :mod:`services.experiments`. Each part is one or more sweeps in the store of
``--data-dir`` (default ``runs/reproduce``), run by the control plane's own queue without a server
(:mod:`services.control_plane.sweep_run`) on the process pool or on Ray. Sweeps are named
``reproduce/<part>/<group>``; running a part again resumes its sweeps (completed cells are kept, unfinished ones run), so an interrupted
reproduction picks up where it stopped. ``report`` reads every ``reproduce/*`` sweep and writes
the tables, one verdict per claim and the figures (PNG + SVG) in one go.

Settings, reported beside each other:

* ``default``: our defaults (``submodular-ul``, the joint greedy; blocklength over one slot);
* ``literal``: the paper to the letter (``submodular-ul-paper``, ``--radio blocklength=tpkt``).

Controllers without communication (``astar-plain``, ``local-astar``, ``local-gru``, ...) do not
depend on r_ch or on the radio, so they run once per map, N and seed (their sweep has r_ch = 0)
and the report uses that value at every r_ch and in both settings.

Two parts are not only sweeps: ``training`` runs two cloud trainings (``cdc train cloud`` with
and without EEM + belief, in ``<data-dir>/training/<name>``; resumable from their checkpoints, a
finished one is kept) and then the local baselines on the same evaluation seeds; ``service``
runs sample cells in batch and in service mode side by side (real processes, T_pkt = 100 ms,
one run at a time whatever ``--workers`` says, so the deadlines are the machine's, not the
queue's).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path


def _log(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _runner(args):
    from services.experiments.sweeps import SweepRunner

    return SweepRunner(Path(args.data_dir), args.maps_dir, args.backend, args.ray_address, args.workers)


def cmd_report(args) -> int:
    from services.experiments.reproduce import write_report

    t0 = time.monotonic()
    out = Path(args.out)
    figs = write_report(Path(args.data_dir), out, Path(args.figures) if args.figures else None)
    print(f"{out} ({len(figs)} figure files, {time.monotonic() - t0:.1f} s)")
    return 0


def _check(args) -> None:
    if args.seeds is not None and args.seeds < 2:
        raise ValueError(f"--seeds: at least 2 for a paired interval, got {args.seeds}")
    if args.steps is not None and args.steps < 1:
        raise ValueError(f"--steps: >= 1, got {args.steps}")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers: >= 1, got {args.workers}")
    if getattr(args, "iterations", None) is not None and args.iterations < 1:
        raise ValueError(f"--iterations: >= 1, got {args.iterations}")
    if args.part in ("training", "all") and args.steps is not None:
        from services.experiments.grids import training_plan
        from services.train.cloud import CloudConfig

        rollout = training_plan(args.quick)["runs"]["hybrid"].get("rollout", CloudConfig.rollout)
        if args.steps % rollout:
            raise ValueError(f"--steps: the training part needs a multiple of {rollout}, got {args.steps}")


def cmd_part(args) -> int:
    from services.experiments.grids import PARTS
    from services.experiments.reproduce import run_part

    _check(args)
    runner = _runner(args)

    def part(name: str) -> int:
        return run_part(name, runner, args.quick, args.seeds, args.steps, getattr(args, "iterations", None), _log)

    if args.part != "all":
        return part(args.part)
    # every part in order, then the report; each part resumes, so an interrupted `all` picks up where it stopped
    rc, walls = 0, {}
    for name in PARTS:
        t0 = time.monotonic()
        _log(f"== reproduce {name}")
        rc = max(rc, part(name))
        walls[name] = round(time.monotonic() - t0, 1)
    _log("reproduce all: " + ", ".join(f"{k} {v:.0f} s" for k, v in walls.items())
         + f"; total {sum(walls.values()) / 60:.1f} min")
    return max(rc, cmd_report(args))


def register(sub) -> None:
    p = sub.add_parser("reproduce", help="the paper's grids as resumable sweeps, and the report of its claims")
    ps = p.add_subparsers(dest="reproduce_command", metavar="PART")
    ps.required = True
    for part, hlp in (("tnct", "TNCT grid: 5 maps x N 32-256 x r_ch 0-1 x 6 controllers x 5 seeds, both settings"),
                      ("runtime", "per-step time vs r_ch, N=256, 32x32 and 64x64 (hybrid, odrm-astar)"),
                      ("ablation", "hybrid / hybrid-noeem / local-gru / local-gru-noil on random-64-64-20, N=256"),
                      ("training", "cloud training curves, hybrid and hybrid-noeem on random-64-64-20 (eval N=256)"),
                      ("allocator", "UL allocators under the same budget (hybrid, N=128)"),
                      ("service", "sample cells in batch and service mode (T_pkt 100 ms, one run at a time)"),
                      ("all", "every part above in order (each resumes), then the report")):
        q = ps.add_parser(part, help=hlp)
        q.add_argument("--data-dir", default="runs/reproduce")
        q.add_argument("--maps-dir", default=None)
        q.add_argument("--backend", default="pool", choices=["pool", "ray"])
        q.add_argument("--ray-address", default=None)
        q.add_argument("--workers", type=int, default=None)
        q.add_argument("--seeds", type=int, default=None, help="seeds 0..S-1 (default 5)")
        q.add_argument("--steps", type=int, default=None, help="steps per episode (default 128)")
        q.add_argument("--quick", action="store_true", help="a tiny grid on generated maps (tests, smoke)")
        if part in ("training", "all"):
            q.add_argument("--iterations", type=int, default=None, help="updates per training run (default 600)")
        if part == "all":
            q.add_argument("--out", default="docs/results.md")
            q.add_argument("--figures", default=None, help="figure directory (default: img/results beside --out)")
        q.set_defaults(func=cmd_part, part=part)
    q = ps.add_parser("report", help="tables, verdicts and figures from the stored sweeps")
    q.add_argument("--data-dir", default="runs/reproduce")
    q.add_argument("--out", default="docs/results.md")
    q.add_argument("--figures", default=None, help="figure directory (default: img/results beside --out)")
    q.set_defaults(func=cmd_report)
