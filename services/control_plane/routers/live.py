"""Live view: a server-sent-events stream of per-step state, read from the store (so it works for
runs in worker processes), plus what the dashboard needs (map, latest frame, maps, controllers)."""
from __future__ import annotations

import asyncio
import json

from fastapi import APIRouter, Depends, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, StreamingResponse

from services.mapf.maps import maps_search_path

from ..store import TERMINAL
from . import R401, R404, authorized, cp, dumps, not_found, require_token

router = APIRouter(tags=["live"], dependencies=[Depends(require_token)], responses=R401)
# Liveness only: the one endpoint open without the token (what it tells an anonymous caller is
# that the server is up, its schema version and whether it wants a token).
health_router = APIRouter(tags=["live"])


def map_payload(grid) -> dict:
    rows = ["".join("@" if b else "." for b in row) for row in grid.obstacles.tolist()]
    return {"name": grid.name, "height": grid.height, "width": grid.width, "rows": rows}


def _sse(event: str, data: str, ident: int | None = None) -> str:
    head = f"id: {ident}\n" if ident is not None else ""
    return f"{head}event: {event}\ndata: {data}\n\n"


@router.get("/experiments/{eid}/map", responses=R404, operation_id="get_map", summary="The experiment's map: rows of '.' (free) and '@'")
def experiment_map(eid: str, request: Request):
    c = cp(request)
    exp = c.store.get_experiment(eid)
    if exp is None:
        raise not_found("experiment", eid)
    return JSONResponse(map_payload(c.validator.maps.get(exp["config"]["map"])))


@router.get("/experiments/{eid}/state", responses=R404, operation_id="get_state",
            summary="The latest live frame: t, positions and goals as [row, col], connected agent ids, counters")
def state(eid: str, request: Request):
    c = cp(request)
    exp = c.store.get_experiment(eid, config=False)
    if exp is None:
        raise not_found("experiment", eid)
    lf = c.store.live_frame(eid)
    frame = json.loads(lf[1]) if lf else None
    return JSONResponse({"id": eid, "status": exp["status"], "progress_t": exp["progress_t"], "steps": exp["steps"],
                         "frame": frame})


@router.get("/experiments/{eid}/stream", operation_id="stream_experiment", responses={**R404, 200: {"content": {"text/event-stream": {}}}},
            response_class=StreamingResponse,
            summary="Server-sent events: 'init' (map, config), 'state' per new step, 'end' when finished")
async def stream(eid: str, request: Request,
                 max_rows: int = Query(2000, ge=1, le=100_000, description="series rows per event at most")):
    c = cp(request)
    store = c.store
    exp = await run_in_threadpool(store.get_experiment, eid)
    if exp is None:
        raise not_found("experiment", eid)
    grid = await run_in_threadpool(c.validator.maps.get, exp["config"]["map"])
    poll = c.settings.stream_poll_s

    async def gen():
        init = {"id": eid, "status": exp["status"], "config": exp["config"], "map": map_payload(grid)}
        yield _sse("init", dumps(init))
        last_frame_t = -1
        last_series_t = -1
        sent_status = None
        while True:
            if await request.is_disconnected():
                return
            row = await run_in_threadpool(store.get_experiment_raw, eid)
            if row is None:
                yield _sse("end", dumps({"id": eid, "status": "deleted"}))
                return
            status = row["status"]
            lf = await run_in_threadpool(store.live_frame, eid)
            rows = await run_in_threadpool(store.series, eid, last_series_t, max_rows)
            if rows:
                last_series_t = rows[-1]["t"]
            new_frame = lf is not None and lf[0] != last_frame_t
            if new_frame or rows or status != sent_status:
                head = {"status": status, "progress_t": int(row["progress_t"]), "steps": int(row["steps"]),
                        "tnct": int(row["tnct"])}
                frame_text = lf[1] if (lf is not None) else "null"
                data = dumps(head)[:-1] + ',"frame":' + frame_text + ',"series":' + dumps(rows) + "}"
                yield _sse("state", data, lf[0] if lf else None)
                if lf is not None:
                    last_frame_t = lf[0]
                sent_status = status
            if status in TERMINAL and not rows:
                yield _sse("end", dumps({"id": eid, "status": status}))
                return
            await asyncio.sleep(poll)

    return StreamingResponse(gen(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


@router.get("/maps", operation_id="list_maps", summary="Map names available in the maps directories")
def maps(request: Request):
    c = cp(request)
    names: set[str] = set()
    for d in maps_search_path(c.settings.maps_dir):
        try:
            names.update(p.stem for p in d.glob("*.map") if p.is_file())
        except OSError:
            continue
    return {"maps": sorted(names), "generators": ["gen:random:HxW:DENSITY[:seed=S]", "gen:maze:HxW[:CORRIDOR][:seed=S]",
                                                  "gen:empty:HxW"]}


@router.get("/controllers", operation_id="list_controllers", summary="Controllers this installation offers")
def controllers():
    from services.runner.controllers import CONTROLLERS, PluginError

    from ..configs import service_mode_available

    # Listing loads every plugin: a broken one is listed with its one-line error, never a 500
    # that would hide the good ones.
    out = []
    try:
        names = list(CONTROLLERS)
    except PluginError as e:  # the entry points themselves clash: the project's own table still lists
        names = CONTROLLERS.builtin_names()
        out_error = str(e)
    else:
        out_error = None
    for name in names:
        try:
            s = CONTROLLERS[name]
            out.append({"name": s.name, "cloud": s.cloud is not None, "summary": s.summary})
        except PluginError as e:
            out.append({"name": name, "cloud": None, "summary": "", "error": str(e)})
    body = {"controllers": out, "modes": ["batch", "service"] if service_mode_available() else ["batch"]}
    if out_error:
        body["error"] = out_error
    return body


@health_router.get("/health", operation_id="health",
                   summary="Liveness, store schema version; with the token (or none configured) also what runs")
def health(request: Request):
    c = cp(request)
    out = {"ok": True, "schema_version": c.store.version(), "auth": bool(c.settings.token)}
    if authorized(request):
        out.update(running=c.dispatcher.running(), max_parallel=c.settings.max_parallel)
    return out
