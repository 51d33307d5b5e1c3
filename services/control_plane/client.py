"""A client of the control plane's REST API (``cdc exp`` and ``cdc sweep`` use it): JSON calls,
the server-sent-events stream, waiting for an experiment or a sweep to finish, and the sweep
specs and run configs a client sends."""
from __future__ import annotations

import json
import time
import urllib.error
import urllib.request

TERMINAL = ("completed", "failed", "stopped", "interrupted")


class ApiError(ValueError):
    """A 4xx/5xx answer, or input a client must not send; printed as one line, exit code 2."""


class Client:
    def __init__(self, url: str, token: str | None):
        self.url = url.rstrip("/")
        self.token = token

    def call(self, method: str, path: str, body=None, raw: bool = False, timeout: float = 60.0):
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.url + path, data=data, method=method)
        if data is not None:
            req.add_header("Content-Type", "application/json")
        if self.token:
            req.add_header("Authorization", f"Bearer {self.token}")
        try:
            with urllib.request.urlopen(req, timeout=timeout) as r:
                payload = r.read()
                if raw:
                    return payload
                return json.loads(payload) if payload else None
        except urllib.error.HTTPError as e:
            text = e.read().decode(errors="replace")
            try:
                detail = json.loads(text).get("detail", text)
            except (json.JSONDecodeError, AttributeError):
                detail = text or e.reason
            raise ApiError(f"{detail} (HTTP {e.code})") from None
        except urllib.error.URLError as e:
            raise ApiError(f"cannot reach the control plane at {self.url} ({e.reason}); is `cdc serve` running?") \
                from None

    def stream(self, path: str):
        """Yield (event, data) from a server-sent-events endpoint."""
        req = urllib.request.Request(self.url + path, headers={"Accept": "text/event-stream"})
        if self.token:  # the live stream needs the token like every other endpoint
            req.add_header("Authorization", f"Bearer {self.token}")
        try:
            resp = urllib.request.urlopen(req, timeout=600)
        except urllib.error.HTTPError as e:
            raise ApiError(f"{e.reason} (HTTP {e.code})") from None
        except urllib.error.URLError as e:
            raise ApiError(f"cannot reach the control plane at {self.url} ({e.reason})") from None
        event, data = "message", []
        with resp:
            for raw in resp:
                line = raw.decode().rstrip("\n")
                if not line:
                    if data:
                        yield event, json.loads("\n".join(data))
                    event, data = "message", []
                elif line.startswith("event:"):
                    event = line[6:].strip()
                elif line.startswith("data:"):
                    data.append(line[5:].strip())

    def wait_experiment(self, eid: str, on_poll=None) -> dict:
        """Poll ``GET /experiments/{eid}`` (every 0.5 s) until it ends; ``on_poll(e)`` sees each answer."""
        while True:
            e = self.call("GET", f"/experiments/{eid}")
            if on_poll is not None:
                on_poll(e)
            if e["status"] in TERMINAL:
                return e
            time.sleep(0.5)

    def wait_sweep(self, s: dict, on_poll=None) -> dict:
        """Poll ``GET /sweeps/{id}`` (every 1 s) while the sweep ``s`` is queued or running."""
        while s["status"] in ("queued", "running"):
            time.sleep(1.0)
            s = self.call("GET", f"/sweeps/{s['id']}")
            if on_poll is not None:
                on_poll(s)
        return s


def submit_config(cfg) -> dict:
    """A RunConfig as the control plane takes it: without the fields only the server sets."""
    from services.control_plane.models import SERVER_ONLY

    d = cfg.to_dict()
    for k in SERVER_ONLY:
        d.pop(k, None)
    return d


def parse_grid(items: list[str]) -> dict:
    """``["FIELD=V1,V2,...", ...]`` as a sweep grid; each value read as JSON where it is JSON."""
    grid: dict = {}
    for item in items:
        if "=" not in item:
            raise ApiError(f"--grid: expected FIELD=V1,V2,..., got {item!r}")
        k, v = item.split("=", 1)
        k = k.strip().replace("-", "_")
        vals = []
        for s in v.split(","):
            s = s.strip()
            try:
                vals.append(json.loads(s))
            except json.JSONDecodeError:
                vals.append(s)
        grid[k] = vals
    return grid


def load_sweep_file(path: str, check: bool = True) -> dict:
    """A JSON sweep spec ``{"grid": {...}, "base": {...}}`` (``check=False``: as it is, for a server to judge)."""
    with open(path) as f:
        spec = json.load(f)
    if check and (not isinstance(spec, dict) or not isinstance(spec.get("grid"), dict)):
        raise ApiError(f"--file: {path}: expected {{\"grid\": {{...}}, \"base\": {{...}}}}")
    return spec
