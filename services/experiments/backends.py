"""``cdc bench sweep``: one sweep on the process pool and on a one-node Ray cluster, same run
(:func:`compare_backends`). Each backend's sweep goes through the one runner's entry point
(:func:`services.control_plane.sweep_run.run_sweep`) on a fresh store of its own.

Reported: the wall time of each sweep from the call to the last cell's end (connect included),
the median cell time (the store's claim → finish), the Ray / pool ratio, and whether every cell's
TNCT and per-step rows are identical (they must be: the same seeded code runs on both). The Ray
cluster is a ``ray start --head`` on loopback started and stopped here (by PID) unless an address
is given; its start is not timed, the driver's connect and probe are.
"""
from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path

from services.experiments.grids import BENCH_MAPS

DEFAULT_MAPS = BENCH_MAPS


def _cells(data_dir: Path, sid: str) -> dict[str, dict]:
    """Per cell key: its TNCT, its per-step rows (timing fields dropped) and its claim → finish seconds."""
    from services.control_plane.store import Store

    store = Store(f"sqlite:///{data_dir / 'control_plane.sqlite'}", migrate=False)
    try:
        sweep = store.get_sweep(sid)
        out = {}
        for r in store.sweep_cells(sid):
            key = json.dumps({a: r["config"].get(a) for a in sweep["axes"]}, sort_keys=True)
            e = store.get_experiment(r["id"], config=False)
            rows = [{k: v for k, v in row.items() if k != "step_ms"} for row in store.series(r["id"])]
            out[key] = {"status": r["status"], "tnct": r["tnct"], "rows": rows,
                        "cell_s": (e["finished_at"] or 0) - (e["started_at"] or 0)}
        return out
    finally:
        store.close()


def _one(backend: str, grid: dict, base: dict, workers: int, maps_dir, ray_address, root: Path) -> dict:
    from services.control_plane.settings import Settings
    from services.control_plane.sweep_run import run_sweep

    data = root / backend
    settings = Settings(data_dir=data, maps_dir=maps_dir, backend=backend, max_parallel=workers,
                        ray_address=ray_address if backend == "ray" else None).check()
    t0 = time.monotonic()
    agg = run_sweep(settings, grid=grid, base=base, name=f"bench-{backend}")
    wall = time.monotonic() - t0
    cells = _cells(data, agg["id"])
    return {"backend": backend, "wall_s": round(wall, 2), "cells_wall_s": agg["wall_s"], "counts": agg["counts"],
            "cell_s_median": round(statistics.median(c["cell_s"] for c in cells.values()), 3), "cells": cells}


def compare_backends(grid: dict, base: dict, workers: int, maps_dir=None, ray_address=None,
                     ray_first: bool = False) -> dict:
    """The same sweep on both backends, ``workers`` cells at once on each."""
    order = ["pool", "ray"] if not ray_first else ["ray", "pool"]
    with tempfile.TemporaryDirectory(prefix="cdc-bench-sweep-") as tmp:
        root = Path(tmp)
        head = None
        address = ray_address
        if address is None:
            from services.control_plane.executors.ray import LocalRayHead

            head = LocalRayHead(num_cpus=workers).__enter__()
            address = head.address
        try:
            res = {b: _one(b, grid, base, workers, maps_dir, address, root) for b in order}
        finally:
            if head is not None:
                head.__exit__()
    pool, ray = res["pool"], res["ray"]
    same = sum(1 for k, c in pool["cells"].items() if k in ray["cells"] and c["status"] == "completed" and
               ray["cells"][k]["status"] == "completed" and c["tnct"] == ray["cells"][k]["tnct"] and
               c["rows"] == ray["cells"][k]["rows"])
    return {"order": order, "ray_cluster": "given" if ray_address else "local head (bench-started, 1 node)",
            "backends": {b: {k: v for k, v in r.items() if k != "cells"} for b, r in res.items()},
            "ray_over_pool_wall": round(ray["wall_s"] / pool["wall_s"], 3),
            "ray_over_pool_cell_median": round(ray["cell_s_median"] / pool["cell_s_median"], 3),
            "identical_cells": same, "tnct_by_cell": {k: c["tnct"] for k, c in pool["cells"].items()}}
