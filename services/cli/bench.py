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
]


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks (sim, radio, pibt, odrm, service, api)")
    bsub = p.add_subparsers(dest="bench", metavar="BENCH")
    bsub.required = True
    for mod, fn in FAMILIES:
        try:
            m = importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name == mod:
                continue
            raise
        add = getattr(m, fn, None)
        if add is not None:  # a family still being written registers nothing
            add(bsub)
