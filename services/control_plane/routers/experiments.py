"""``/experiments``: submit, list, show, metrics, stop, delete, recording, animation, plot."""
from __future__ import annotations

import math
import shutil
import threading
from typing import Optional

from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse, StreamingResponse

from ..models import ExperimentConfig, ExperimentList, ExperimentOut, Status, StopOut
from ..store import TERMINAL
from . import ERR, R401, R404, R422, cp, dumps, not_found, require_token

router = APIRouter(prefix="/experiments", tags=["experiments"], dependencies=[Depends(require_token)],
                   responses=R401)

# OpenAPI links from a new experiment to what can be done with it (clients and stateful fuzzers follow them).
_EID = {"eid": "$response.body#/id"}
EXPERIMENT_LINKS = {name: {"operationId": op, "parameters": _EID} for name, op in (
    ("GetExperiment", "get_experiment"), ("GetMetrics", "get_metrics"), ("GetState", "get_state"),
    ("GetMap", "get_map"), ("GetRecording", "get_recording"), ("GetPlot", "get_plot"),
    ("GetAnimation", "get_animation"),
    ("StopExperiment", "stop_experiment"), ("DeleteExperiment", "delete_experiment"))}

_FIELDS = ("id", "status", "sweep_id", "cell", "created_at", "started_at", "finished_at", "updated_at", "tnct",
           "error", "pid")


def exp_json(row) -> str:
    """An experiment row as the ExperimentOut JSON text (the stored config JSON is spliced in as is)."""
    d = {k: row[k] for k in _FIELDS}
    steps = int(row["steps"])
    t = int(row["progress_t"])
    d["progress"] = {"t": t, "steps": steps, "fraction": (min(1.0, t / steps) if steps else
                                                          (1.0 if row["status"] == "completed" else 0.0))}
    d["stop_requested"] = bool(row["stop_requested"])
    s = dumps(d)
    return s[:-1] + ',"config":' + row["config"] + "}"


def exp_dict(d: dict) -> dict:
    steps = int(d["steps"])
    t = int(d["progress_t"])
    out = {k: d[k] for k in _FIELDS}
    out["progress"] = {"t": t, "steps": steps, "fraction": (min(1.0, t / steps) if steps else
                                                            (1.0 if d["status"] == "completed" else 0.0))}
    out["stop_requested"] = bool(d["stop_requested"])
    out["config"] = d["config"]
    return out


def _json(text: str, status: int = 200, headers: dict | None = None) -> Response:
    return Response(text, status_code=status, media_type="application/json", headers=headers)


@router.post("", status_code=201, response_model=ExperimentOut, operation_id="submit_experiment",
             responses={**R422, 201: {"links": EXPERIMENT_LINKS}},
             summary="Submit an experiment (it starts in the background)")
def submit(body: ExperimentConfig, request: Request):  # type: ignore[valid-type]
    c = cp(request)
    cfg = c.validator.experiment(body.model_dump())
    eid = c.store.create_experiment(cfg)
    c.dispatcher.wake()
    text = exp_json(c.store.get_experiment_raw(eid))
    # what the scale model predicts for this host (also in the result: summary.timing.warnings)
    text = text[:-1] + ',"warnings":' + dumps(_overload_warnings(cfg)) + "}"
    return _json(text, 201, {"Location": f"/experiments/{eid}"})


def _overload_warnings(cfg: dict) -> list[str]:
    """What the scale model predicts for a service run of ``cfg`` on this host (docs/scale.md)."""
    from services.runner.config import RunConfig
    from services.runner.scale_model import overload_warnings

    try:
        return overload_warnings(RunConfig.from_dict(cfg))
    except Exception:  # a prediction never fails a valid submission
        return []


@router.get("", response_model=ExperimentList, responses=R422, operation_id="list_experiments", summary="List experiments (newest first)")
def list_experiments(request: Request, status: Optional[Status] = None,
                     sweep_id: Optional[str] = Query(None, max_length=64),
                     limit: int = Query(50, ge=1, le=1000), offset: int = Query(0, ge=0, le=10**9)):
    items, total = cp(request).store.list_experiments(status, sweep_id, limit, offset)
    return {"items": [exp_dict(d) for d in items], "total": total, "limit": limit, "offset": offset}


@router.get("/{eid}", response_model=ExperimentOut, responses=R404, operation_id="get_experiment", summary="One experiment: status, progress, config")
async def get_experiment(eid: str, request: Request):
    # The hot path (polled by dashboards and clients): one primary-key read, no thread hop.
    row = request.app.state.cp.store.get_experiment_raw(eid)
    if row is None:
        raise not_found("experiment", eid)
    return _json(exp_json(row))


def partial_summary(exp: dict, series: list[dict]) -> dict:
    """A summary from the time series, for runs that never wrote one (e.g. service mode, interrupted)."""
    from services.runner.summary import PACKET_KEYS

    t = series[-1]["t"] + 1 if series else 0
    tnct = series[-1]["tnct"] if series else 0
    packets = {k: int(sum(r.get(k, 0) for r in series)) for k in PACKET_KEYS}
    cfg = exp["config"]
    return {"tnct": int(tnct), "throughput": tnct / max(t, 1), "steps": t, "agents": cfg.get("agents"),
            "map": cfg.get("map"), "seed": cfg.get("seed"), "controller": cfg.get("controller"),
            "mode": cfg.get("mode"), "events": None, "packets": packets, "config": cfg}


@router.get("/{eid}/metrics", responses=R404, operation_id="get_metrics",
            summary="The run summary (as `cdc run --json` prints it) plus the per-step time series")
def metrics(eid: str, request: Request, after_t: int = Query(-1, ge=-1, le=10**9,
                                                             description="only series rows with t > after_t")):
    store = cp(request).store
    exp = store.get_experiment(eid)
    if exp is None:
        raise not_found("experiment", eid)
    series = store.series(eid, after_t)
    summary = store.summary(eid)
    if summary is None:
        summary = partial_summary(exp, series if after_t < 0 else store.series(eid))
    out = dict(summary)
    out.update({"id": eid, "status": exp["status"], "final": exp["status"] == "completed",
                "progress": exp_dict(exp)["progress"], "series": series})
    return JSONResponse(finite(out))


def finite(obj):
    """JSON has no NaN/Infinity: such values (e.g. an undefined rate) become null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [finite(v) for v in obj]
    return obj


@router.post("/{eid}/stop", response_model=StopOut, operation_id="stop_experiment",
             responses={**R404, 409: ERR, 202: {"model": StopOut}},
             summary="Stop a queued or running experiment (409 if it has finished)")
def stop(eid: str, request: Request):
    c = cp(request)
    before = c.store.request_stop(eid)
    if before is None:
        raise not_found("experiment", eid)
    if before in TERMINAL:
        raise HTTPException(409, f"experiment {eid} has already finished (status {before})")
    if before == "queued":
        return JSONResponse({"id": eid, "status": "stopped", "detail": "stopped before it started"})
    c.dispatcher.stop(eid)
    return JSONResponse({"id": eid, "status": "running", "detail": "stop requested; the run writes its summary "
                                                                    "and ends 'stopped'"}, status_code=202)


@router.delete("/{eid}", status_code=204, operation_id="delete_experiment", responses={**R404, 409: ERR},
               summary="Delete an experiment and its files (not while it runs)")
def delete(eid: str, request: Request):
    c = cp(request)
    before = c.store.delete_experiment(eid)
    if before is None:
        raise not_found("experiment", eid)
    if before == "running":
        raise HTTPException(409, f"experiment {eid} is running; stop it first")
    _remove_run_dir(c.settings.data_dir, eid)
    return Response(status_code=204)


def _remove_run_dir(data_dir, eid: str) -> None:
    d = (data_dir / eid).resolve()
    if d.parent == data_dir.resolve() and d.is_dir():
        shutil.rmtree(d, ignore_errors=True)


@router.get("/{eid}/recording", operation_id="get_recording", responses={**R404, 200: {"content": {"application/octet-stream": {}}}},
            response_class=FileResponse, summary="The run's MCAP recording")
def recording(eid: str, request: Request):
    c = cp(request)
    if c.store.get_experiment(eid, config=False) is None:
        raise not_found("experiment", eid)
    path = c.settings.data_dir / eid / "recording.mcap"
    if not path.is_file():
        raise HTTPException(404, f"experiment {eid} has no recording (yet)")
    size = path.stat().st_size  # a running experiment's file grows: serve what exists now

    def chunks(n: int = 1 << 16):
        left = size
        with open(path, "rb") as f:
            while left > 0:
                b = f.read(min(n, left))
                if not b:
                    break
                left -= len(b)
                yield b

    return StreamingResponse(chunks(), media_type="application/octet-stream",
                             headers={"Content-Length": str(size),
                                      "Content-Disposition": f'attachment; filename="{eid}.mcap"'})


_RENDER_LOCK = threading.Lock()  # one animation renders at a time (CPU-bound; the others wait for it)


@router.get("/{eid}/animation.gif", operation_id="get_animation",
            responses={**R404, 409: ERR, 200: {"content": {"image/gif": {}}}}, response_class=FileResponse,
            summary="The finished run animated (map, robots coloured by link state, goals, completed tasks): "
                    "rendered once from its recording, as `cdc recording render` does")
def animation(eid: str, request: Request):
    from services.recorder.mcap_writer import RecordingError
    from services.recorder.render import render

    c = cp(request)
    exp = c.store.get_experiment(eid, config=False)
    if exp is None:
        raise not_found("experiment", eid)
    if exp["status"] not in TERMINAL:
        raise HTTPException(409, f"experiment {eid} is {exp['status']}: its animation is rendered once it has finished")
    rec = c.settings.data_dir / eid / "recording.mcap"
    if not rec.is_file():
        raise HTTPException(404, f"experiment {eid} has no recording")
    gif = rec.with_name("animation.gif")
    with _RENDER_LOCK:
        if not gif.is_file() or gif.stat().st_mtime < rec.stat().st_mtime:
            try:
                render(rec, gif)
            except RecordingError as e:  # e.g. a run stopped before its first step
                raise HTTPException(404, f"experiment {eid}: {str(e).split(': ', 1)[-1]}") from None
    return FileResponse(gif, media_type="image/gif", headers={"Cache-Control": "no-store"})


@router.get("/{eid}/plot.png", operation_id="get_plot", responses={**R404, 200: {"content": {"image/png": {}}}}, response_class=Response,
            summary="TNCT over time (and packets per step when a channel is modelled)")
async def plot(eid: str, request: Request):
    c = cp(request)
    exp = await run_in_threadpool(c.store.get_experiment, eid)
    if exp is None:
        raise not_found("experiment", eid)
    series = await run_in_threadpool(c.store.series, eid)
    from ..plots import experiment_plot

    png = await run_in_threadpool(experiment_plot, exp, series)
    return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})
