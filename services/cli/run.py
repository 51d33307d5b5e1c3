"""``cdc run``: one experiment, batch or service mode, with a summary table or JSON."""
from __future__ import annotations

import argparse
import json

from services.api import run
from services.runner.flags import add_run_flags, config_from_args


def cmd_run(args: argparse.Namespace) -> int:
    from services.runner.summary import format_summary

    cfg = config_from_args(args)
    summary = run(cfg, progress=not args.json, metrics_port=args.metrics_port,
                  metrics_linger_s=args.metrics_linger).raw
    if args.json:
        print(json.dumps(summary))
    else:
        print(format_summary(summary))
        if cfg.record and not summary.get("recording"):
            print(f"  recording         {cfg.record}")
        for k in ("recording", "plot", "run_dir"):
            if summary.get(k):
                print(f"  {k:<17} {summary[k]}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("run", help="run one experiment and print its summary")
    add_run_flags(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--metrics-port", type=int, default=None, metavar="PORT",
                   help="service mode: serve Prometheus metrics on 127.0.0.1:PORT (0: any free port, "
                        "written to <run_dir>/metrics.json; docs/metrics.md)")
    p.add_argument("--metrics-linger", type=float, default=0.0, metavar="S",
                   help="with --metrics-port: at the end, serve until one scrape of the final values (at most S s)")
    p.set_defaults(func=cmd_run)
