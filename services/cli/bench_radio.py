"""``cdc bench radio``: time the UL schedulers (N = 256) and the SNR-field build
(:mod:`services.experiments.radio_bench`)."""
from __future__ import annotations

import argparse
import json

from services.experiments import radio_bench


def bench_radio(args) -> int:
    steps = int(getattr(args, "steps", 300) or 300)
    agents = int(getattr(args, "agents", 256) or 256)
    rows = radio_bench.run_bench(getattr(args, "maps_dir", None), agents, steps)
    print(json.dumps(rows) if getattr(args, "json", False) else radio_bench.format_table(rows))
    return 0


def add_bench_radio(bench_subparsers) -> argparse.ArgumentParser:
    p = bench_subparsers.add_parser("radio", help="time the UL schedulers (N=256) and the SNR-field build")
    p.add_argument("--json", action="store_true", help="print a JSON list of rows")
    p.add_argument("--steps", type=int, default=300, help="timed steps per scheduler (default 300)")
    p.add_argument("--agents", type=int, default=256, help="agents (default 256)")
    if not any(a.dest == "maps_dir" for a in p._actions):
        p.add_argument("--maps-dir", default=None, help="directory searched for map names")
    p.set_defaults(func=bench_radio)
    return p
