"""The control plane's FastAPI application: ``create_app(settings)``.

Routers: :mod:`.routers.experiments`, :mod:`.routers.sweeps`, :mod:`.routers.live` (stream,
dashboard support); the dashboard itself is ``static/`` served at ``/``. On start the store is
migrated, leftovers of a dead control plane are reaped (see :mod:`.dispatcher`) and the queue starts.
"""
from __future__ import annotations

import fcntl
import json
import re
import gc
import logging
import os
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from .configs import ConfigValidator, FieldError
from .routers import token_ok
from .dispatcher import ExperimentDispatcher
from .executors import make_executor
from .settings import Settings
from .store import Store

STATIC = Path(__file__).parent / "static"
log = logging.getLogger("cdc.control_plane")


class State:
    """What the routers share (``request.app.state.cp``)."""

    def __init__(self, settings: Settings, start_dispatcher: bool = True):
        self.settings = settings
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        self._lock_file = None
        self.store = Store(settings.db_url)
        self.validator = ConfigValidator(settings)
        try:
            executor = make_executor(settings) if start_dispatcher else None
        except BaseException:
            self.store.close()
            raise
        if settings.max_parallel is None:  # "as many as the backend has CPUs" (the Ray default)
            settings.max_parallel = executor.cpus() if executor is not None else 1
        self.dispatcher = ExperimentDispatcher(settings, self.store, executor=executor)
        self.start_dispatcher = start_dispatcher

    def acquire_data_dir(self) -> None:
        """One control plane per data directory and per store (a second would reap the first one's runs)."""
        f = open(self.settings.data_dir / "control_plane.lock", "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            raise RuntimeError(f"another control plane is using {self.settings.data_dir}") from None
        try:
            self.store.acquire_exclusive()  # PostgreSQL: one control plane per database, too
        except BaseException:
            f.close()
            raise
        f.seek(0)
        f.truncate()
        f.write(str(os.getpid()))
        f.flush()
        self._lock_file = f

    def start(self) -> None:
        if self._lock_file is None:
            self.acquire_data_dir()
        if self.start_dispatcher:
            self.dispatcher.start()

    def stop(self) -> None:
        if self.start_dispatcher:
            self.dispatcher.shutdown(grace_s=self.settings.stop_grace_s)
        self.store.close()
        if self._lock_file is not None:
            self._lock_file.close()
            self._lock_file = None


_EXP_PATH = re.compile(r"^/experiments/([A-Za-z0-9_\-]{1,64})$")


def _bearer_of(scope) -> str | None:
    for k, v in scope.get("headers") or ():
        if k == b"authorization":
            scheme, _, cred = v.decode("latin-1").partition(" ")
            return cred.strip() if scheme.lower() == "bearer" else None
    return None


class FastReads:
    """Pure-ASGI fast path for ``GET /experiments/{id}``, the endpoint clients and dashboards poll.

    It answers exactly what the FastAPI route (which stays, for the schema and as the fallback)
    would, without routing, dependency resolution or response validation: at 50 concurrent
    clients on a 2-core machine that is the difference between a p99 of ~100 ms and ~20 ms.
    A request with a query string (the route takes none, so the answer is the same) goes through
    FastAPI's routing: ``cdc bench api`` measures both paths.
    """

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and scope["method"] == "GET":
            m = _EXP_PATH.match(scope["path"])
            if m is not None and not scope.get("query_string"):
                from .routers.experiments import exp_json

                cp = scope["app"].state.cp
                if cp.settings.token and not token_ok(cp.settings.token, _bearer_of(scope)):
                    await self.app(scope, receive, send)  # the route answers the 401
                    return
                eid = m.group(1)
                row = cp.store.get_experiment_raw(eid)
                if row is None:
                    status = 404
                    body = json.dumps({"detail": f"no experiment {eid!r}", "field": None, "errors": []}).encode()
                else:
                    status, body = 200, exp_json(row).encode()
                await send({"type": "http.response.start", "status": status,
                            "headers": [(b"content-type", b"application/json"),
                                        (b"content-length", str(len(body)).encode())]})
                await send({"type": "http.response.body", "body": body})
                return
        await self.app(scope, receive, send)


def _field_from_loc(loc) -> str:
    parts = [str(x) for x in loc]
    if parts and parts[0] in ("body", "query", "path", "header"):
        kind, parts = parts[0], parts[1:]
        if not parts or (kind == "body" and parts[0].isdigit()):
            return "body" if kind == "body" else kind
    if "[key]" in parts:  # a dict key that is itself the problem ("radio.<key>.[key]"): name the dict
        parts = parts[:max(0, parts.index("[key]") - 1)]
    parts = [p if len(p) <= 40 and p.isprintable() else f"{p[:24]!r}..." for p in parts]
    return ".".join(parts) or "body"


def _validation_message(field: str, err: dict) -> str:
    kind = err.get("type")
    if kind == "json_invalid":
        ctx = (err.get("ctx") or {}).get("error")
        return f"malformed JSON{f' ({ctx})' if ctx else ''}"
    if kind == "extra_forbidden":
        return "unknown field"
    if kind == "string_pattern_mismatch":
        from .models import PATTERN_HINTS

        hint = PATTERN_HINTS.get(field.split(".")[0])
        if hint:
            return hint
    msg = " ".join(str(err.get("msg", "invalid")).split())[:300]
    loc = [str(x) for x in err.get("loc", ())]
    if "[key]" in loc and loc.index("[key]") >= 1:
        key = loc[loc.index("[key]") - 1]
        return f"key {key[:32]!r}{'...' if len(key) > 32 else ''}: {msg}"
    return msg


def error_body(field: str | None, message: str, errors: list[dict] | None = None) -> dict:
    return {"detail": message, "field": field, "errors": errors or ([{"field": field, "message": message}]
                                                                     if field else [])}


def create_app(settings: Settings | None = None, start_dispatcher: bool = True) -> FastAPI:
    settings = settings or Settings()
    cp = State(settings, start_dispatcher=start_dispatcher)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        cp.start()
        # Everything allocated so far lives as long as the server: keep it out of the GC's way.
        gc.collect()
        gc.freeze()
        try:
            yield
        finally:
            cp.stop()

    app = FastAPI(title="CDC-MAPF control plane", version="1",
                  description="Experiments, sweeps and live views of the CDC-MAPF emulator. When the control plane "
                              "has a token, every endpoint but `GET /health` needs "
                              "`Authorization: Bearer <token>`.",
                  lifespan=lifespan)
    app.state.cp = cp

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        items = []
        for err in exc.errors()[:20]:
            field = _field_from_loc(err.get("loc", ()))
            items.append({"field": field, "message": f"{field}: {_validation_message(field, err)}"})
        first = items[0] if items else {"field": "body", "message": "body: invalid request"}
        return JSONResponse(error_body(first["field"], first["message"], items), status_code=422)

    @app.exception_handler(FieldError)
    async def _field_error(request: Request, exc: FieldError):
        return JSONResponse(error_body(exc.field, exc.message), status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        if exc.status_code == 400 and str(exc.detail).startswith("There was an error parsing the body"):
            # FastAPI's answer to a body json cannot take apart (e.g. nested thousands deep)
            msg = "body: cannot be parsed (malformed, or nested too deeply)"
            return JSONResponse(error_body("body", msg), status_code=422)
        return JSONResponse({"detail": str(exc.detail), "field": None, "errors": []}, status_code=exc.status_code,
                            headers=getattr(exc, "headers", None))

    from .routers import experiments, live, metrics, sweeps

    app.include_router(experiments.router)
    app.include_router(sweeps.router)
    app.include_router(live.router)
    app.include_router(live.health_router)
    app.include_router(metrics.router)

    app.add_middleware(FastReads)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/", include_in_schema=False)
    async def index():
        return FileResponse(STATIC / "index.html", media_type="text/html")

    @app.get("/dashboard", include_in_schema=False)
    async def dashboard():
        return RedirectResponse("/")

    return app
