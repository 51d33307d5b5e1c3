"""``cdc bench api``: control-plane read latency under load while an experiment runs (the fast
path and the FastAPI route of ``GET /experiments/{id}``; the measurement, its checks and its
report: :mod:`services.experiments.api_bench`)."""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys

from services.experiments import api_bench


def add_bench_api(bench_subparsers) -> argparse.ArgumentParser:
    p = bench_subparsers.add_parser("api", help="REST read latency at 50 concurrent clients while an experiment runs")
    p.add_argument("--url", default=None, help="use this running control plane (default: start one in a temp dir)")
    p.add_argument("--token", default=None, help="API token of that control plane")
    p.add_argument("--maps-dir", default=None)
    p.add_argument("--requests", type=int, default=1000)
    p.add_argument("--concurrency", type=int, default=50)
    p.add_argument("--mode", choices=["auto", "service", "batch"], default="auto",
                   help="experiment mode (auto: service if installed, else batch)")
    p.add_argument("--map", default="random-32-32-20")
    p.add_argument("--agents", type=int, default=32)
    p.add_argument("--steps", type=int, default=None,
                   help="horizon (default: 100 in service mode; 200000 in batch mode, stopped after the load)")
    p.add_argument("--tpkt", type=float, default=0.1)
    p.add_argument("--controller", default="local-astar")
    p.add_argument("--cold", action="store_true", help="open each client's connection inside the timed window")
    p.add_argument("--once", action="store_true",
                   help="one round of requests only (default: repeat the round, with --pause between rounds, "
                        "until the experiment ends, so the whole run is under load)")
    p.add_argument("--pause", type=float, default=0.5, help="seconds between rounds (default 0.5)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench_api)
    return p


def cmd_bench_api(args) -> int:
    fields = {f.name for f in dataclasses.fields(api_bench.ApiBenchOptions)}
    r = api_bench.run_bench(api_bench.ApiBenchOptions(**{k: v for k, v in vars(args).items() if k in fields}))
    print(json.dumps(r) if args.json else api_bench.format_report(r))
    return 0 if r["pass"] else 1


def main(argv: list[str] | None = None) -> int:
    """``python -m services.cli.bench_api`` (the same as ``cdc bench api``)."""
    ap = argparse.ArgumentParser(prog="cdc bench")
    sub = ap.add_subparsers(dest="bench")
    add_bench_api(sub)
    args = ap.parse_args(["api", *(argv if argv is not None else sys.argv[1:])])
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
