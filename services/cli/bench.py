"""``cdc bench ...``: benchmarks that measure real work and print tables (``--json`` for rows).

Each benchmark family lives in its own module exposing ``add_bench_<name>(bench_subparsers)``.
"""
from __future__ import annotations

import importlib

FAMILIES = [
    ("services.cli.bench_sim", "add_bench_sim"),
    ("services.cli.bench_radio", "add_bench_radio"),
    ("services.cli.bench_planners", "add_bench_planners"),
    ("services.cli.bench_service", "add_bench_service"),
    ("services.cli.bench_api", "add_bench_api"),
    ("services.cli.bench_local", "add_bench_local"),
    ("services.cli.bench_hybrid", "add_bench_hybrid"),
    ("services.cli.bench_sweep", "add_bench_sweep"),
    ("services.cli.bench_pogema", "add_bench_pogema"),
    ("services.cli.bench_env", "add_bench_env"),
]


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks (sim, radio, pibt, odrm, service, api, local, hybrid, sweep, pogema, env)")
    bsub = p.add_subparsers(dest="bench", metavar="BENCH")
    bsub.required = True
    for mod, fn in FAMILIES:  # every family exists: a missing module or function is an error
        getattr(importlib.import_module(mod), fn)(bsub)
