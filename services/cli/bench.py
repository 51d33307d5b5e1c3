"""``cdc bench ...``: benchmarks that measure real work and print tables (``--json`` for rows).

Each benchmark family lives in its own module exposing ``add_bench_<name>(bench_subparsers)``,
listed in one explicit table here (the measurements are in :mod:`services.experiments`).
"""
from __future__ import annotations

from services.cli import (bench_api, bench_env, bench_hybrid, bench_local, bench_planners, bench_plan,
                          bench_plugin, bench_pogema, bench_radio, bench_service, bench_sim, bench_sweep)

FAMILIES = (bench_sim.add_bench_sim, bench_radio.add_bench_radio, bench_planners.add_bench_planners,
            bench_service.add_bench_service, bench_api.add_bench_api, bench_local.add_bench_local,
            bench_hybrid.add_bench_hybrid, bench_plan.add_bench_plan, bench_sweep.add_bench_sweep,
            bench_pogema.add_bench_pogema, bench_env.add_bench_env, bench_plugin.add_bench_plugin)


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks (sim, radio, pibt, odrm, service, api, local, hybrid, plan, sweep, pogema, env, plugin)")
    bsub = p.add_subparsers(dest="bench", metavar="BENCH")
    bsub.required = True
    for add_family in FAMILIES:
        add_family(bsub)
