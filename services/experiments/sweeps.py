"""The one runner every experiment's grid goes through: named sweeps in the control plane's store
of a data directory, run by its own queue without a server
(:func:`services.control_plane.sweep_run.run_sweep`) on the process pool or on Ray.

A sweep is ``{"name", "grid", "base"}`` (the store's spec: a grid of run-config axes over a base
run config). Running a list of sweeps again resumes each (completed cells are kept, unfinished
ones run), so every experiment is resumable and runs on either backend. A name already in the
store with another spec is refused (other flags than the stored run's), never mixed in.

Jobs that are not a cartesian product (``cdc bench hybrid``'s episode list) are packed into
sweeps by :func:`as_sweeps`: cells that differ only in the map and seed form one sweep, then
sweeps that differ in one axis only (r_ch, controller, N) are merged into one over that axis.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

Log = Callable[[str], None]


def _quiet(_: str) -> None:
    pass


@dataclass
class SweepRunner:
    """Where and how sweeps run: the store's data directory, the maps, the backend and how many cells at once."""

    data_dir: Path
    maps_dir: str | None = None
    backend: str = "pool"
    ray_address: str | None = None
    workers: int | None = None

    def settings(self, cells: int, workers: int | None = None):
        from services.control_plane.settings import Settings

        return Settings(data_dir=Path(self.data_dir), maps_dir=self.maps_dir, backend=self.backend,
                        ray_address=self.ray_address, max_parallel=workers if workers is not None else self.workers,
                        max_sweep_cells=max(cells, 1000)).check()

    def stored(self, name: str, settings=None) -> dict | None:
        """The newest sweep of that name in the store (None when it holds none)."""
        from services.control_plane.store import Store

        store = Store((settings or self.settings(0)).db_url)
        try:
            items, _ = store.list_sweeps(limit=10_000)
            return next((s for s in items if s.get("name") == name), None)
        finally:
            store.close()

    def run(self, sweeps: list[dict], workers: int | None = None, log: Log = _quiet,
            skip_complete: bool = False) -> int:
        """Run (or resume) every sweep in order; 1 when a sweep did not complete, else 0.
        ``skip_complete``: a stored sweep whose cells all completed is not opened again."""
        from services.control_plane.sweep_run import run_sweep

        data = Path(self.data_dir)
        data.mkdir(parents=True, exist_ok=True)
        rc = 0
        for sw in sweeps:
            n = math.prod(len(v) for v in sw["grid"].values())
            settings = self.settings(n, workers)
            have = self.stored(sw["name"], settings)
            if have is not None and have["spec"] != {"grid": sw["grid"], "base": sw["base"]}:
                raise ValueError(f"--data-dir: {data} already holds {sw['name']} with another grid "
                                 f"(other flags than this run's); use another --data-dir")
            if have is not None and skip_complete and _complete(settings, have["id"], n):
                continue
            log(f"{sw['name']}: {n} cells{' (resuming ' + have['id'] + ')' if have else ''}")
            if have is not None:
                agg = run_sweep(settings, resume=have["id"])
            else:
                agg = run_sweep(settings, grid=sw["grid"], base=sw["base"], name=sw["name"])
            log(f"{sw['name']}: {agg['counts']} in {agg['wall_s']:.0f} s")
            if agg["status"] != "completed":
                rc = 1
        return rc


def _complete(settings, sid: str, n: int) -> bool:
    from services.control_plane.store import Store

    store = Store(settings.db_url)
    try:
        cells = store.sweep_cells(sid)
        return len(cells) == n and all(c["status"] == "completed" for c in cells)
    finally:
        store.close()


def stored_cells(data_dir: Path, prefix: str, summary: bool = False,
                 names: set[str] | None = None) -> dict[str, list[dict]]:
    """Per sweep name starting with ``prefix`` (and in ``names``, if given): its cells (``id``,
    ``status``, ``config``, ``tnct`` and, with ``summary``, the run's stored summary). The newest
    sweep of a name wins."""
    from services.control_plane.store import Store

    out: dict[str, list[dict]] = {}
    if not (Path(data_dir) / "control_plane.sqlite").is_file():
        return out
    store = Store(f"sqlite:///{Path(data_dir) / 'control_plane.sqlite'}", migrate=False)
    try:
        items, _ = store.list_sweeps(limit=10_000)
        for s in items:
            name = s.get("name") or ""
            if not name.startswith(prefix) or name in out or (names is not None and name not in names):
                continue
            cells = store.sweep_cells(s["id"])
            if summary:
                cells = [dict(c, summary=store.summary(c["id"]) if c["status"] == "completed" else None)
                         for c in cells]
            out[name] = cells
        return out
    finally:
        store.close()


def _frozen(d: dict) -> str:
    return json.dumps(d, sort_keys=True)


def _merge_axis(sweeps: list[dict], axis: str) -> list[dict]:
    """Merge sweeps whose grids are equal and whose bases differ only in ``axis`` into one sweep over it."""
    groups: dict[str, list[dict]] = {}
    for sw in sweeps:
        if axis not in sw["base"]:
            groups.setdefault(_frozen({"solo": id(sw)}), []).append(sw)
            continue
        rest = {k: v for k, v in sw["base"].items() if k != axis}
        groups.setdefault(_frozen({"base": rest, "grid": sw["grid"], "tag": sw["tag"]}), []).append(sw)
    out = []
    for group in groups.values():
        if len(group) == 1:
            out.append(group[0])
            continue
        first = group[0]
        base = {k: v for k, v in first["base"].items() if k != axis}
        out.append({"tag": first["tag"], "grid": {axis: [sw["base"][axis] for sw in group], **first["grid"]},
                    "base": base})
    return out


def as_sweeps(jobs: list[dict], name: Callable[[dict], str], tag: Callable[[dict], str] = lambda j: "",
              axes: tuple[str, ...] = ("rch", "controller", "agents")) -> list[dict]:
    """Pack run-config cells (dicts of :class:`~services.runner.config.RunConfig` fields) into
    sweeps that hold exactly those cells: one per set of cells differing only in map and seed
    (over a full map × seed product; else one per map), merged along ``axes`` where the rest is
    equal. ``tag(job)``: jobs of different tags never share a sweep; ``name(sweep)`` names each
    (it gets the sweep's ``tag``, ``grid`` and ``base``)."""
    groups: dict[str, dict] = {}
    for j in jobs:
        base = {k: v for k, v in j.items() if k not in ("map", "seed")}
        g = groups.setdefault(_frozen({"base": base, "tag": tag(j)}), {"tag": tag(j), "base": base, "cells": []})
        g["cells"].append((j["map"], j["seed"]))
    sweeps = []
    for g in groups.values():
        maps = list(dict.fromkeys(m for m, _ in g["cells"]))
        seeds = list(dict.fromkeys(s for _, s in g["cells"]))
        if len(set(g["cells"])) == len(maps) * len(seeds):
            sweeps.append({"tag": g["tag"], "grid": {"map": maps, "seed": seeds}, "base": g["base"]})
        else:  # not a full product: one sweep per map over its own seeds
            for m in maps:
                ss = [s for mm, s in g["cells"] if mm == m]
                sweeps.append({"tag": g["tag"], "grid": {"map": [m], "seed": ss}, "base": g["base"]})
    for axis in axes:
        sweeps = _merge_axis(sweeps, axis)
    return [{"name": name(sw), "grid": sw["grid"], "base": sw["base"]} for sw in sweeps]
