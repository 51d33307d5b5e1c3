"""The measurement behind ``cdc bench api``: control-plane read latency under load while an experiment runs.

1,000 ``GET /experiments/{id}`` from 50 concurrent keep-alive clients on loopback while a
service-mode experiment runs (batch mode where service mode is not installed), over two paths
of the same endpoint, with the same answer:

- the **fast path** (``GET /experiments/{id}``): the pure-ASGI middleware ``FastReads``
  (``services/control_plane/app.py``) answers it from the store without FastAPI's routing,
  dependency resolution or response validation — what the dashboard and clients poll;
- the **FastAPI route** (``GET /experiments/{id}?via=route``): a query string makes the
  middleware hand the request to FastAPI, so it goes through routing, dependencies and the
  response model like every other endpoint.

In service mode the rounds (one per path) are repeated (0.5 s apart) until the experiment ends,
so its whole run is under load. Pass when the fast path's p99 <= 50 ms, neither path has errors,
and the experiment's deadline-miss rate is no worse than in the same experiment without the load
(service mode; 1 percentage point of slack for noise). The route's p99 is reported beside the
target, not held to it. In batch mode there are no deadlines; the bench reports the step time
before and during the load instead (informational: batch results do not depend on timing).
"""
from __future__ import annotations

import dataclasses
import tempfile
import time

P99_LIMIT_MS = 50.0
MISS_SLACK = 0.01
ROUTE_QUERY = "?via=route"  # any query string: FastReads hands the request to FastAPI's route


@dataclasses.dataclass
class ApiBenchOptions:
    """What ``cdc bench api``'s flags set (the same names and defaults)."""
    url: str | None = None
    token: str | None = None
    maps_dir: str | None = None
    requests: int = 1000
    concurrency: int = 50
    mode: str = "auto"
    map: str = "random-32-32-20"
    agents: int = 32
    steps: int | None = None
    tpkt: float = 0.1
    controller: str = "local-astar"
    cold: bool = False
    once: bool = False
    pause: float = 0.5


def _wait(srv_call, eid: str, pred, timeout: float, what: str) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st, e = srv_call("GET", f"/experiments/{eid}")
        if st == 200 and pred(e):
            return e
        time.sleep(0.1)
    raise RuntimeError(f"bench api: experiment {eid} did not {what} within {timeout:.0f}s")


def _miss_rate(summary: dict) -> float | None:
    steps = summary.get("steps") or 0
    if "deadline_misses" not in summary or not steps:
        return None
    return float(summary["deadline_misses"]) / steps


def _step_ms(series: list[dict], t_from: int, t_to: int) -> dict | None:
    import numpy as np

    a = np.array([r["step_ms"] for r in series if "step_ms" in r and t_from <= r["t"] < t_to])
    if a.size == 0:
        return None
    return {"n": int(a.size), "p50": round(float(np.percentile(a, 50)), 3), "p99": round(float(np.percentile(a, 99)), 3),
            "mean": round(float(a.mean()), 3)}


def _finished_row(call, eid: str, timeout: float) -> dict:
    """Wait for a service-mode experiment to end; its deadline-miss row."""
    _wait(call, eid, lambda e: e["status"] not in ("queued", "running"), timeout, "finish")
    _, m = call("GET", f"/experiments/{eid}/metrics")
    return {"id": eid, "status": m["status"], "deadline_miss_rate": _miss_rate(m),
            "deadline_misses": m.get("deadline_misses"), "tnct": m.get("tnct")}


def _repeat_rounds(opts: ApiBenchOptions, base: str, call, eid: str, totals: dict) -> int:
    """Keep the experiment under load to its end: repeat the rounds (after a pause), each path's
    results added to its first round's (``totals``: path -> load result); the number of rounds."""
    from services.control_plane.loadgen import run_load

    rounds = 1
    while True:
        time.sleep(opts.pause)
        _, e = call("GET", f"/experiments/{eid}")
        if e["status"] != "running":
            break
        for path, total in totals.items():
            r = run_load(base, path, opts.requests, opts.concurrency, preconnect=not opts.cold)
            total.latencies_s += r.latencies_s
            total.errors += r.errors
            for k, v in r.statuses.items():
                total.statuses[k] = total.statuses.get(k, 0) + v
            total.wall_s += r.wall_s
        rounds += 1
    return rounds


def _checks(out: dict, requests: int, baseline: dict | None) -> dict:
    lat = out["load"]["latency_ms"]
    checks = {"p99_le_50ms": lat["p99"] is not None and lat["p99"] <= P99_LIMIT_MS,
              "no_errors": out["load"]["errors"] == 0 and out["load"]["requests"] == requests,
              "route_no_errors": out["load_route"]["errors"] == 0
              and out["load_route"]["requests"] == requests,
              "experiment_ran_during_load": bool(out["ran_during_load"])}
    if "all_rounds" in out:
        a = out["all_rounds"]
        checks["all_rounds_p99_le_50ms"] = a["latency_ms"]["p99"] is not None and \
            a["latency_ms"]["p99"] <= P99_LIMIT_MS
        checks["all_rounds_no_errors"] = a["errors"] == 0 and out["all_rounds_route"]["errors"] == 0
    if out["mode"] == "service":
        b, l = baseline["deadline_miss_rate"], out["loaded"]["deadline_miss_rate"]
        checks["deadline_misses_no_worse"] = (b is not None and l is not None and l <= b + MISS_SLACK)
    return checks


def run_bench(opts: ApiBenchOptions) -> dict:
    from services.control_plane.configs import service_mode_available
    from services.control_plane.loadgen import run_load
    from services.control_plane.serverproc import ServerProcess, http_json

    mode = opts.mode
    if mode == "auto":
        mode = "service" if service_mode_available() else "batch"
    steps = opts.steps or (100 if mode == "service" else 200_000)
    cfg = {"map": opts.map, "agents": opts.agents, "steps": steps, "controller": opts.controller, "mode": mode,
           "seed": 0}
    if mode == "service":
        cfg["tpkt"] = opts.tpkt

    srv = None
    tmp = None
    if opts.url:
        base, token = opts.url, opts.token
    else:
        tmp = tempfile.TemporaryDirectory(prefix="cdc-bench-api-")
        srv = ServerProcess(f"{tmp.name}/runs", maps_dir=opts.maps_dir, token=opts.token).start()
        base, token = srv.url, opts.token

    def call(method, path, body=None):
        return http_json(base, method, path, body, token)

    out: dict = {"mode": mode, "config": cfg, "requests": opts.requests, "concurrency": opts.concurrency,
                 "preconnect": not opts.cold}
    try:
        baseline = None
        if mode == "service":
            st, e0 = call("POST", "/experiments", cfg)
            if st != 201:
                raise RuntimeError(f"bench api: submit failed ({st}): {e0}")
            baseline = out["baseline"] = _finished_row(call, e0["id"], steps * opts.tpkt * 4 + 120)

        st, e1 = call("POST", "/experiments", cfg)
        if st != 201:
            raise RuntimeError(f"bench api: submit failed ({st}): {e1}")
        eid = e1["id"]
        warm = 5 if mode == "service" else 300
        e = _wait(call, eid, lambda e: e["status"] == "running" and e["progress"]["t"] >= warm, 120, "start running")
        t_start = e["progress"]["t"]
        fast_path, route_path = f"/experiments/{eid}", f"/experiments/{eid}{ROUTE_QUERY}"
        load = run_load(base, fast_path, opts.requests, opts.concurrency, preconnect=not opts.cold)
        route = run_load(base, route_path, opts.requests, opts.concurrency, preconnect=not opts.cold)
        _, e = call("GET", f"/experiments/{eid}")
        t_end = e["progress"]["t"]
        out["load"] = dict(load.summary(), path="GET /experiments/{id} (fast path: FastReads, no FastAPI routing)")
        out["load_route"] = dict(route.summary(), path="GET /experiments/{id}?via=route (the FastAPI route)")
        out["ran_during_load"] = e["status"] == "running" and t_end > t_start
        out["steps_during_load"] = [t_start, t_end]
        if mode == "service" and not opts.once:
            rounds = _repeat_rounds(opts, base, call, eid, {fast_path: load, route_path: route})
            out["all_rounds"] = dict(load.summary(), rounds=rounds)
            out["all_rounds_route"] = dict(route.summary(), rounds=rounds)
        if mode == "batch":
            call("POST", f"/experiments/{eid}/stop")
            _wait(call, eid, lambda e: e["status"] not in ("queued", "running"), 60, "stop")
            _, m1 = call("GET", f"/experiments/{eid}/metrics")
            series = m1["series"]
            n = max(1, t_end - t_start)
            out["step_ms_before_load"] = _step_ms(series, max(0, t_start - n), t_start)
            out["step_ms_during_load"] = _step_ms(series, t_start, t_end)
        else:
            out["loaded"] = _finished_row(call, eid, steps * opts.tpkt * 4 + 120)
        out["checks"] = _checks(out, opts.requests, baseline)
        out["pass"] = all(out["checks"].values())
        return out
    finally:
        if srv is not None:
            srv.stop()
        if tmp is not None:
            tmp.cleanup()


def format_report(r: dict) -> str:
    lat = r["load"]["latency_ms"]
    rl = r["load_route"]["latency_ms"]
    lines = [f"cdc bench api: {r['requests']} GET /experiments/{{id}} per path at {r['concurrency']} concurrent "
             f"clients, {r['mode']}-mode experiment running",
             "  fast path         GET /experiments/{id}: the pure-ASGI FastReads middleware, no FastAPI routing",
             f"  latency ms        p50 {lat['p50']}  p90 {lat['p90']}  p99 {lat['p99']}  max {lat['max']}  "
             f"(limit p99 <= {P99_LIMIT_MS:g})",
             f"  throughput        {r['load']['rps']} req/s  errors {r['load']['errors']}  statuses {r['load']['statuses']}",
             "  FastAPI route     GET /experiments/{id}?via=route: routing, dependencies, response model",
             f"  latency ms        p50 {rl['p50']}  p90 {rl['p90']}  p99 {rl['p99']}  max {rl['max']}  "
             f"(reported beside the limit, not held to it)",
             f"  throughput        {r['load_route']['rps']} req/s  errors {r['load_route']['errors']}  "
             f"statuses {r['load_route']['statuses']}",
             f"  experiment        steps {r['steps_during_load'][0]}..{r['steps_during_load'][1]} during the load "
             f"(ran during load: {r['ran_during_load']})"]
    if "all_rounds" in r:
        a = r["all_rounds"]
        al = a["latency_ms"]
        lines.append(f"  whole run         {a['rounds']} rounds, {a['requests']} requests: p50 {al['p50']}  "
                     f"p99 {al['p99']}  max {al['max']}  errors {a['errors']}  (fast path)")
        b = r["all_rounds_route"]
        bl = b["latency_ms"]
        lines.append(f"                    {b['requests']} requests: p50 {bl['p50']}  p99 {bl['p99']}  max {bl['max']}  "
                     f"errors {b['errors']}  (FastAPI route)")
    if r["mode"] == "service":
        lines.append(f"  deadline misses   without load {r['baseline']['deadline_miss_rate']}  "
                     f"with load {r['loaded']['deadline_miss_rate']}")
    else:
        lines.append(f"  step ms (batch)   before load {r.get('step_ms_before_load')}  during {r.get('step_ms_during_load')}"
                     "  (batch mode has no deadlines)")
    lines.append("  checks            " + "  ".join(f"{k} {'ok' if v else 'FAIL'}" for k, v in r["checks"].items()))
    lines.append(f"  result            {'PASS' if r['pass'] else 'FAIL'}")
    return "\n".join(lines)
