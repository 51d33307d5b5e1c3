"""``cdc reproduce``: the paper's grids as sweeps (:mod:`.grids`), run by the one runner
(:class:`.sweeps.SweepRunner`), and the report of its claims (:mod:`.verdicts`, :mod:`.reports`,
:mod:`.figures`).

Sweeps are named ``reproduce/<part>/<group>``; running a part again resumes its sweeps, so an
interrupted reproduction picks up where it stopped. The report reads every ``reproduce/*`` sweep
of the store and the training part's logs, and writes the tables, one verdict per claim and the
figures in one go. ``training`` is not only a sweep (:mod:`.training`); ``service`` runs one cell
at a time whatever the workers say, so its deadlines are the machine's, not the queue's.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from services.experiments.figures import figures
from services.experiments.grids import part_sweeps
from services.experiments.reports import markdown
from services.experiments.sweeps import Log, SweepRunner, _quiet
from services.experiments.training import load_training, run_training
from services.experiments.verdicts import verdicts


def run_part(part: str, runner: SweepRunner, quick: bool = False, seeds: int | None = None,
             steps: int | None = None, iterations: int | None = None, log: Log = _quiet) -> int:
    """Run (or resume) one part; 1 when a sweep or a training did not complete, else 0."""
    if part == "training":
        return run_training(runner, quick, seeds, steps, iterations, log)
    workers = 1 if part == "service" else None  # service runs keep real time: one at a time
    return runner.run(part_sweeps(part, quick, seeds, steps), workers, log)


def _cell_row(store, name: str, c: dict) -> dict:
    r = dict(c["config"], tnct=int(c["tnct"]))
    if name.startswith("reproduce/runtime/"):
        ms = [row["step_ms"] for row in store.series(c["id"]) if row.get("step_ms") is not None]
        r["step_ms"] = float(np.median(ms[1:] if len(ms) > 1 else ms)) if ms else None
    if name.startswith("reproduce/service/") and r.get("mode") == "service":
        sm = store.summary(c["id"]) or {}
        pk = sm.get("packets") or {}
        r["deadline_misses"] = sm.get("deadline_misses")
        r["lost_deadline"] = pk.get("lost_deadline")
        r["attempted"] = pk.get("attempted")
        r["overhead_p50_ms"] = ((sm.get("latency") or {}).get("overhead") or {}).get("p50")
    return r


def _training_meta(tr: list[dict]) -> dict:
    return {f"reproduce/training/{t['run']}": {
        "id": "(training run)", "cells": t["iterations"],
        "counts": {"completed": t["last_iteration"] + 1} if t["done"] else
        {"completed": t["last_iteration"] + 1, "unfinished": 1}} for t in tr}


def load(data: Path, meta: dict | None = None) -> dict[str, list[dict]]:
    """Per sweep name: its completed cells as dicts (config fields, tnct, step_ms median);
    ``meta`` (if given) receives per sweep name its id and cell counts by status."""
    from services.control_plane.store import Store

    store = Store(f"sqlite:///{data / 'control_plane.sqlite'}", migrate=False)
    try:
        out: dict[str, list[dict]] = {}
        items, _ = store.list_sweeps(limit=10_000)
        for s in items:
            name = s.get("name") or ""
            if not name.startswith("reproduce/"):
                continue
            cells = store.sweep_cells(s["id"])
            if meta is not None:
                counts: dict = {}
                for c in cells:
                    counts[c["status"]] = counts.get(c["status"], 0) + 1
                meta[name] = {"id": s["id"], "cells": len(cells), "counts": counts}
            out[name] = [_cell_row(store, name, c) for c in cells if c["status"] == "completed"]
        tr = load_training(data)
        if tr:
            out["reproduce/training/runs"] = tr
            if meta is not None:
                meta.update(_training_meta(tr))
        return out
    finally:
        store.close()


def write_report(data_dir: Path, out: Path, figdir: Path | None = None) -> list[str]:
    """``out`` (markdown), ``out`` with ``.json`` (the sweeps' meta and every verdict) and the
    figures (default: ``img/results`` beside ``out``). Returns the figure files written."""
    if not (data_dir / "control_plane.sqlite").is_file():
        raise ValueError(f"--data-dir: no store in {data_dir} (run cdc reproduce tnct ... first)")
    meta: dict = {}
    data = load(data_dir, meta)
    if not data:
        raise ValueError(f"--data-dir: no reproduce/* sweep in {data_dir}")
    v = verdicts(data)
    figs = figures(data, figdir if figdir is not None else out.parent / "img" / "results")
    base = out.parent.resolve()
    rel = [str(Path(f).resolve().relative_to(base)) if Path(f).resolve().is_relative_to(base) else f for f in figs]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(markdown(v, rel, data_dir, meta))
    out.with_suffix(".json").write_text(json.dumps({"sweeps": meta, **v}, indent=1))
    return figs
