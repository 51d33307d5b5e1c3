"""``/sweeps``: a grid of configs expanded into experiments that run through the same queue,
aggregated per cell (mean TNCT and its 95 % t-interval over the seeds)."""
from __future__ import annotations

import json
import math
from collections import Counter
from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from ..models import SweepIn, SweepList, SweepOut
from ..store import TERMINAL
from . import ERR, R401, R404, R422, cp, not_found, require_token
from .experiments import _remove_run_dir, finite

router = APIRouter(prefix="/sweeps", tags=["sweeps"], dependencies=[Depends(require_token)], responses=R401)
_SID = {"sid": "$response.body#/id"}
SWEEP_LINKS = {name: {"operationId": op, "parameters": _SID} for name, op in (
    ("GetSweep", "get_sweep"), ("GetSweepPlot", "get_sweep_plot"), ("StopSweep", "stop_sweep"),
    ("ResumeSweep", "resume_sweep"),
    ("DeleteSweep", "delete_sweep"))}
# Config values every cell reports (the plot's x axis, lines and panels), grid axes or not.
PARAMS = ("map", "agents", "controller", "rch", "mode", "steps")


def t_interval(values: list[float]) -> tuple[float, float | None, list[float] | None]:
    """mean, sample std, and mean ± t_{0.975,n-1} s / sqrt(n) (None for n < 2)."""
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, None, None
    from scipy.stats import t as student_t

    s = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    h = float(student_t.ppf(0.975, n - 1)) * s / math.sqrt(n)
    return mean, s, [mean - h, mean + h]


def sweep_status(counts: Counter) -> str:
    total = sum(counts.values())
    if counts.get("running"):
        return "running"
    if counts.get("queued"):
        return "running" if total - counts["queued"] else "queued"
    if counts.get("completed", 0) == total:
        return "completed"
    for st in ("failed", "interrupted", "stopped"):
        if counts.get(st):
            return st
    return "completed"


def aggregate(sweep: dict, rows: list[dict]) -> dict:
    axes = sweep["axes"]
    group_axes = [a for a in axes if a != "seed"]
    groups: dict[str, dict[str, Any]] = {}
    for r in rows:
        key = {a: r["config"].get(a) for a in group_axes}
        k = json.dumps(key, sort_keys=True)
        g = groups.setdefault(k, {"key": key, "tnct": [], "experiments": [], "statuses": Counter(),
                                  "params": {a: r["config"].get(a) for a in PARAMS}})
        g["experiments"].append(r["id"])
        g["statuses"][r["status"]] += 1
        if r["status"] == "completed":
            g["tnct"].append(float(r["tnct"]))
    cells = []
    for g in groups.values():
        c = {"key": g["key"], "params": g["params"], "n": len(g["tnct"]), "n_total": len(g["experiments"]), "tnct_mean": None,
             "tnct_std": None, "ci95": None, "experiments": g["experiments"], "statuses": dict(g["statuses"])}
        if g["tnct"]:
            c["tnct_mean"], c["tnct_std"], c["ci95"] = t_interval(g["tnct"])
        cells.append(c)
    counts = Counter(r["status"] for r in rows)
    return {"id": sweep["id"], "name": sweep.get("name"), "status": sweep_status(counts),
            "created_at": sweep["created_at"], "n_experiments": len(rows), "counts": dict(counts), "axes": axes,
            "spec": sweep["spec"], "cells": cells}


@router.post("", status_code=201, response_model=SweepOut, operation_id="submit_sweep",
             responses={**R422, 201: {"links": SWEEP_LINKS}}, summary="Submit a sweep: the grid's cartesian product, run through the queue")
def submit(body: SweepIn, request: Request):
    c = cp(request)
    axes, cells = c.validator.sweep(body.grid, body.base)
    sid, _ = c.store.create_sweep(body.name, {"grid": body.grid, "base": body.base}, axes, cells)
    c.dispatcher.wake()
    return JSONResponse(aggregate(c.store.get_sweep(sid), c.store.sweep_cells(sid)), status_code=201,
                        headers={"Location": f"/sweeps/{sid}"})


@router.get("", response_model=SweepList, responses=R422, operation_id="list_sweeps", summary="List sweeps (newest first)")
def list_sweeps(request: Request, limit: int = Query(50, ge=1, le=1000), offset: int = Query(0, ge=0, le=10**9)):
    store = cp(request).store
    items, total = store.list_sweeps(limit, offset)
    return {"items": [aggregate(s, store.sweep_cells(s["id"])) for s in items], "total": total, "limit": limit,
            "offset": offset}


@router.get("/{sid}", response_model=SweepOut, responses=R404, operation_id="get_sweep",
            summary="A sweep with the mean and 95% interval of TNCT per cell")
def get_sweep(sid: str, request: Request):
    store = cp(request).store
    s = store.get_sweep(sid)
    if s is None:
        raise not_found("sweep", sid)
    return JSONResponse(finite(aggregate(s, store.sweep_cells(sid))))


@router.get("/{sid}/plot.png", operation_id="get_sweep_plot", responses={**R404, 200: {"content": {"image/png": {}}}}, response_class=Response,
            summary="TNCT versus r_ch per controller (one panel per map / N)")
async def plot(sid: str, request: Request):
    store = cp(request).store
    s = await run_in_threadpool(store.get_sweep, sid)
    if s is None:
        raise not_found("sweep", sid)
    agg = aggregate(s, await run_in_threadpool(store.sweep_cells, sid))
    from ..plots import sweep_plot

    png = await run_in_threadpool(sweep_plot, agg, agg["cells"])
    return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})


@router.post("/{sid}/stop", operation_id="stop_sweep", responses={**R404, 409: ERR},
             summary="Stop every queued or running experiment of the sweep")
def stop(sid: str, request: Request):
    c = cp(request)
    if c.store.get_sweep(sid) is None:
        raise not_found("sweep", sid)
    rows = c.store.sweep_cells(sid)
    live = [r for r in rows if r["status"] not in TERMINAL]
    if not live:
        raise HTTPException(409, f"sweep {sid} has already finished")
    for r in live:
        if c.store.request_stop(r["id"]) == "running":
            c.dispatcher.stop(r["id"])
    return JSONResponse({"id": sid, "stopping": len(live)}, status_code=202)


@router.post("/{sid}/resume", operation_id="resume_sweep", responses={**R404, 409: ERR},
             summary="Re-queue every cell that ended without completing (failed, stopped, interrupted)")
def resume(sid: str, request: Request):
    c = cp(request)
    if c.store.get_sweep(sid) is None:
        raise not_found("sweep", sid)
    ids = c.store.requeue_unfinished(sid)
    if not ids:
        raise HTTPException(409, f"sweep {sid} has no cell to resume (each one completed, or is queued or running)")
    c.dispatcher.wake()
    return JSONResponse({"id": sid, "requeued": len(ids), "experiments": ids}, status_code=202)


@router.delete("/{sid}", status_code=204, operation_id="delete_sweep", responses={**R404, 409: ERR},
               summary="Delete a sweep and its experiments (not while one runs)")
def delete(sid: str, request: Request):
    c = cp(request)
    ids = [r["id"] for r in c.store.sweep_cells(sid)]
    res = c.store.delete_sweep(sid)
    if res == "missing":
        raise not_found("sweep", sid)
    if res == "running":
        raise HTTPException(409, f"sweep {sid} has a running experiment; stop it first")
    for eid in ids:
        _remove_run_dir(c.settings.data_dir, eid)
    return Response(status_code=204)
