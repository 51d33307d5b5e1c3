"""The timings behind ``cdc bench radio``: the UL schedulers and the SNR-field build.

Scheduling is timed as one :meth:`AirInterface.grants` call (fading draw, message sizes and the
scheduler: everything the channel does before the UL is sent) for N = 256 agents on
random-64-64-20, at r_ch = 0.25 and 1.0 (C_UL = K_o RBs), over ``--steps`` steps with fresh
random positions each step (after a warm-up; the garbage collector is paused while timing). Targets: ``submodular-ul`` <= 2 ms per step
(median and p99 are reported); the den312d SNR field <= 0.5 s per build (after the one-off
numba compilation, reported separately as ``first_ms``).
"""
from __future__ import annotations

import gc
import time

import numpy as np

from services.mapf import rng as streams

SCHED_MAP = "random-64-64-20"
FIELD_MAP = "den312d"
SCHED_TARGET_MS = 2.0
FIELD_TARGET_MS = 500.0


def _resolve(name: str, maps_dir):
    from services.mapf.grid import MapError
    from services.mapf.maps import resolve_map, shared_maps_dir

    try:
        return resolve_map(name, maps_dir)
    except MapError:
        # the benchmark maps ship in shared/maps beside the repository checkout
        shared = shared_maps_dir()
        if shared and (shared / f"{name}.map").is_file():
            return resolve_map(name, shared)
        raise


def bench_schedulers(grid, agents: int = 256, steps: int = 300, rchs=(0.25, 1.0), schedulers=None,
                     seed: int = 0) -> list[dict]:
    from channel_emulator.air import AirInterface, fov_peers
    from channel_emulator.schedulers import SCHEDULERS

    rows = []
    prng = np.random.default_rng([seed, streams.BENCH_RADIO_POSITIONS])
    warm = 20
    pos_all = [prng.choice(grid.free_cells, agents, replace=False) for _ in range(steps + warm)]
    csr = [fov_peers(grid, p) for p in pos_all]
    for name in schedulers or list(SCHEDULERS):
        for rch in rchs:
            air = AirInterface(grid, None, name, rch, agents, seed=seed)
            rng = np.random.default_rng([seed, streams.BENCH_RADIO_DRAWS])
            times = np.empty(steps)
            delivered = attempted = 0
            gc.collect()
            gc_was = gc.isenabled()
            gc.disable()  # a collector pause is not scheduling time
            for t in range(steps + warm):
                ptr, peers = csr[t]
                t0 = time.perf_counter()
                g = air.grants(t, pos_all[t], ptr, peers, rng)
                dt = time.perf_counter() - t0
                ul = air.uplink(g, rng)
                if t >= warm:
                    times[t - warm] = dt
                    attempted += ul.attempted
                    delivered += ul.delivered_count
            if gc_was:
                gc.enable()
            ms = times * 1e3
            rows.append({
                "bench": "schedule", "scheduler": name, "map": grid.name, "agents": agents, "rch": rch,
                "c_ul": air.c_ul, "steps": steps,
                "median_ms": round(float(np.median(ms)), 4), "p99_ms": round(float(np.percentile(ms, 99)), 4),
                "target_ms": SCHED_TARGET_MS if name == "submodular-ul" else None,
                "ul_delivered_per_step": round(delivered / steps, 2),
                "ul_delivery_rate": round(delivered / attempted, 4) if attempted else None,
            })
    return rows


def bench_field(grid, builds: int = 10) -> dict:
    from services.radio.config import RadioConfig
    from services.radio.snr_field import SnrField

    cfg = RadioConfig()
    t0 = time.perf_counter()
    SnrField(grid, cfg, 0)
    first = time.perf_counter() - t0
    ts = []
    for s in range(builds):
        t0 = time.perf_counter()
        SnrField(grid, cfg, s + 1)
        ts.append(time.perf_counter() - t0)
    ms = np.array(ts) * 1e3
    return {"bench": "snr_field", "map": grid.name, "cells": grid.size, "builds": builds,
            "median_ms": round(float(np.median(ms)), 3), "max_ms": round(float(ms.max()), 3),
            "first_ms": round(first * 1e3, 1), "target_ms": FIELD_TARGET_MS}


def run_bench(maps_dir, agents: int = 256, steps: int = 300) -> list[dict]:
    """The scheduler rows on random-64-64-20 and the den312d SNR-field row."""
    if steps < 1 or agents < 1:
        from services.radio.config import RadioConfigError

        raise RadioConfigError("--steps/--agents: must be >= 1")
    rows = bench_schedulers(_resolve(SCHED_MAP, maps_dir), agents, steps)
    rows.append(bench_field(_resolve(FIELD_MAP, maps_dir)))
    return rows


def format_table(rows: list[dict]) -> str:
    lines = [f"{'bench':<10} {'scheduler / map':<22} {'N':>4} {'rch':>5} {'median ms':>10} {'p99/max ms':>11} "
             f"{'target':>7}  note"]
    for r in rows:
        if r["bench"] == "schedule":
            ok = "" if r["target_ms"] is None else ("ok" if r["p99_ms"] <= r["target_ms"] else "SLOW")
            lines.append(f"{'schedule':<10} {r['scheduler']:<22} {r['agents']:>4} {r['rch']:>5.2f} "
                         f"{r['median_ms']:>10.3f} {r['p99_ms']:>11.3f} "
                         f"{'' if r['target_ms'] is None else r['target_ms']:>7}  "
                         f"{ok} UL delivered/step {r['ul_delivered_per_step']}")
        else:
            ok = "ok" if r["max_ms"] <= r["target_ms"] else "SLOW"
            lines.append(f"{'snr_field':<10} {r['map']:<22} {'':>4} {'':>5} {r['median_ms']:>10.3f} "
                         f"{r['max_ms']:>11.3f} {r['target_ms']:>7}  {ok} first build (incl. JIT) {r['first_ms']} ms")
    return "\n".join(lines)
