"""``cdc exp ...`` and ``cdc sweep ...``: the control plane's REST actions from the command line.

They talk to a running ``cdc serve`` at ``--url`` (default ``$CDC_URL`` or http://127.0.0.1:8000),
with ``--token`` / ``$CDC_API_TOKEN`` for control planes that require one.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

from services.control_plane.client import ApiError, Client, load_sweep_file, parse_grid, submit_config
from services.control_plane.settings import DEFAULT_PORT
from services.runner.flags import add_run_flags, config_from_args


def _client(args) -> Client:
    return Client(args.url, args.token or os.environ.get("CDC_API_TOKEN"))


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", default=os.environ.get("CDC_URL", f"http://127.0.0.1:{DEFAULT_PORT}"),
                   help="control plane URL (default $CDC_URL or http://127.0.0.1:%d)" % DEFAULT_PORT)
    p.add_argument("--token", default=None, help="API token (default $CDC_API_TOKEN)")
    p.add_argument("--json", action="store_true", help="print the JSON answer")


def _print_json(obj) -> None:
    print(json.dumps(obj, indent=2))


def _exp_line(e: dict) -> str:
    c = e.get("config") or {}
    p = e["progress"]
    return (f"{e['id']:<15} {e['status']:<12} {p['t']:>6}/{p['steps']:<6} {e['tnct']:>6}  "
            f"{str(c.get('map'))[:28]:<28} {c.get('agents', ''):>5}  {c.get('controller', '')!s:<13} "
            f"{c.get('rch', '')!s:>5} {c.get('mode', '')}")


_HEADER = f"{'id':<15} {'status':<12} {'progress':>13} {'TNCT':>6}  {'map':<28} {'N':>5}  {'controller':<13} " \
          f"{'r_ch':>5} mode"


def _run_config(args) -> dict:
    if args.maps_dir:
        raise ApiError("--maps-dir: the control plane has its own maps directory (cdc serve --maps-dir)")
    if args.record:
        raise ApiError("--record: the control plane records every run to <data-dir>/<id>/recording.mcap")
    return submit_config(config_from_args(args))


def _wait_exp(cl: Client, eid: str, quiet: bool) -> dict:
    last = None
    tty = not quiet and sys.stderr.isatty()

    def on_poll(e: dict) -> None:
        nonlocal last
        if tty and (e["status"], e["progress"]["t"]) != last:
            last = (e["status"], e["progress"]["t"])
            print(f"\r{eid} {e['status']:<11} {e['progress']['t']}/{e['progress']['steps']}  TNCT {e['tnct']}",
                  end="", file=sys.stderr, flush=True)

    e = cl.wait_experiment(eid, on_poll)
    if tty:
        print(file=sys.stderr)
    return e


# -- cdc exp ----------------------------------------------------------------------------------------
def cmd_submit(args) -> int:
    cl = _client(args)
    e = cl.call("POST", "/experiments", _run_config(args))
    if args.wait:
        e = _wait_exp(cl, e["id"], args.json)
    if args.json:
        _print_json(e)
    else:
        print(e["id"] if not args.wait else _exp_line(e))
    return 0 if not args.wait or e["status"] == "completed" else 1


def cmd_list(args) -> int:
    from urllib.parse import urlencode

    q = {"limit": args.limit, "offset": args.offset}
    if args.status:
        q["status"] = args.status
    if args.sweep:
        q["sweep_id"] = args.sweep
    d = _client(args).call("GET", "/experiments?" + urlencode(q))
    if args.json:
        _print_json(d)
        return 0
    print(_HEADER)
    for e in d["items"]:
        print(_exp_line(e))
    print(f"({len(d['items'])} of {d['total']}, offset {d['offset']})")
    return 0


def cmd_show(args) -> int:
    e = _client(args).call("GET", f"/experiments/{args.id}")
    if args.json:
        _print_json(e)
        return 0
    print(_HEADER)
    print(_exp_line(e))
    if e.get("error"):
        print(f"error: {e['error']}")
    print("config: " + json.dumps(e["config"]))
    return 0


def cmd_metrics(args) -> int:
    m = _client(args).call("GET", f"/experiments/{args.id}/metrics")
    if args.json:
        _print_json(m)
        return 0
    from services.runner.summary import format_summary

    if m.get("events"):
        print(format_summary(m))
    else:
        print(f"TNCT {m['tnct']}  steps {m['steps']}  throughput {m['throughput']:.3f}  packets {m.get('packets')}")
    print(f"  status            {m['status']}  ({len(m['series'])} per-step rows)")
    return 0


def cmd_stop(args) -> int:
    d = _client(args).call("POST", f"/experiments/{args.id}/stop")
    if args.wait and d["status"] == "running":
        e = _wait_exp(_client(args), args.id, True)
        d = {"id": args.id, "status": e["status"], "detail": "stopped"}
    _print_json(d) if args.json else print(f"{d['id']}: {d['detail']}")
    return 0


def cmd_delete(args) -> int:
    _client(args).call("DELETE", f"/experiments/{args.id}")
    print(f"{args.id}: deleted")
    return 0


def _download(args, path: str, suffix: str, timeout: float = 60.0) -> tuple[str, int]:
    data = _client(args).call("GET", path, raw=True, timeout=timeout)
    out = args.output or f"{args.id}{suffix}"
    with open(out, "wb") as f:
        f.write(data)
    return out, len(data)


def cmd_recording(args) -> int:
    out, n = _download(args, f"/experiments/{args.id}/recording", ".mcap", timeout=300)
    print(f"{out} ({n} bytes)")
    return 0


def cmd_plot(args) -> int:
    print(_download(args, f"/experiments/{args.id}/plot.png", ".png")[0])
    return 0


def cmd_watch(args) -> int:
    status = None
    for event, d in _client(args).stream(f"/experiments/{args.id}/stream"):
        if event == "state":
            status = d["status"]
            f = d.get("frame") or {}
            p = f.get("packets") or {}
            conn = f.get("connected")
            extra = f"  link {len(conn)}/{len(f.get('positions', []))}" if conn is not None else ""
            pk = f"  packets {p.get('delivered', 0)}/{p.get('attempted', 0)}" if p else ""
            print(f"{args.id} {status:<11} t {d['progress_t']}/{d['steps']}  TNCT {d['tnct']}{pk}{extra}", flush=True)
        elif event == "end":
            status = d["status"]
            print(f"{args.id} {status}")
            break
    return 0 if status == "completed" else 1


# -- cdc sweep --------------------------------------------------------------------------------------
def _sweep_line(s: dict) -> str:
    c = s["counts"]
    return f"{s['id']:<15} {s['status']:<12} {c.get('completed', 0):>4}/{s['n_experiments']:<4} {s.get('name') or ''}"


def _print_sweep(s: dict) -> None:
    print(f"sweep {s['id']}  {s['status']}  {s.get('name') or ''}  counts {s['counts']}")
    axes = [a for a in s["axes"] if a != "seed"]
    print("  ".join(f"{a:>18}" for a in axes) + f"  {'n':>5}  {'TNCT mean':>10}  95% CI")
    for c in s["cells"]:
        ci = f"[{c['ci95'][0]:.1f}, {c['ci95'][1]:.1f}]" if c["ci95"] else "-"
        mean = f"{c['tnct_mean']:.2f}" if c["tnct_mean"] is not None else "-"
        print("  ".join(f"{str(c['key'].get(a))[:18]:>18}" for a in axes) +
              f"  {c['n']:>2}/{c['n_total']:<2}  {mean:>10}  {ci}")


def cmd_sweep_submit(args) -> int:
    if args.file:
        spec = load_sweep_file(args.file, check=False)
    else:
        grid = parse_grid(args.grid)
        if not grid:
            raise ApiError("--grid: give at least one FIELD=V1,V2,... (or --file SPEC.json)")
        base = {k: v for k, v in _run_config(args).items() if k not in grid}
        spec = {"grid": grid, "base": base}
    if args.name:
        spec["name"] = args.name
    cl = _client(args)
    s = cl.call("POST", "/sweeps", spec)
    if args.wait:
        tty = not args.json and sys.stderr.isatty()

        def on_poll(s: dict) -> None:
            if tty:
                print(f"\r{s['id']} {s['status']:<10} {s['counts'].get('completed', 0)}/{s['n_experiments']}",
                      end="", file=sys.stderr, flush=True)

        s = cl.wait_sweep(s, on_poll)
        if tty:
            print(file=sys.stderr)
    if args.json:
        _print_json(s)
    elif args.wait:
        _print_sweep(s)
    else:
        print(f"{s['id']} ({s['n_experiments']} experiments)")
    return 0 if not args.wait or s["status"] == "completed" else 1


def _sweep_inputs(args) -> tuple[dict | None, dict | None]:
    """(grid, base) of ``cdc sweep run`` from --file or --grid and the run flags; (None, None) with --resume."""
    if args.resume is not None:
        if args.grid or args.file:
            raise ApiError("--resume: a resumed sweep keeps its grid; drop --grid / --file")
        return None, None
    if args.file:
        spec = load_sweep_file(args.file)
        return spec["grid"], spec.get("base") or {}
    grid = parse_grid(args.grid)
    if not grid:
        raise ApiError("--grid: give at least one FIELD=V1,V2,... (or --file SPEC.json, or --resume ID)")
    if args.record:
        raise ApiError("--record: every cell is recorded to <data-dir>/<id>/recording.mcap")
    return grid, {k: v for k, v in submit_config(config_from_args(args)).items() if k not in grid}


def cmd_sweep_run(args) -> int:
    """Run a sweep here, without a server, on the process pool or on Ray (services/control_plane/sweep_run.py)."""
    from services.api import run_grid

    grid, base = _sweep_inputs(args)
    if args.workers is not None and args.workers < 1:
        raise ApiError(f"--workers: must be >= 1, got {args.workers}")
    tty = sys.stderr.isatty() and not args.json

    def progress(agg: dict) -> None:
        if tty:
            c = agg["counts"]
            print(f"\r{agg['id']} {c.get('completed', 0)}/{agg['n_experiments']} completed"
                  f"{'  ' + str({k: v for k, v in c.items() if k != 'completed'}) if len(c) > 1 else ''}",
                  end="", file=sys.stderr, flush=True)

    agg, settings = run_grid(grid, base, name=args.name, resume=args.resume, data_dir=args.data_dir,
                             maps_dir=args.maps_dir, backend=args.backend, workers=args.workers,
                             ray_address=args.ray_address, db_url=args.db_url or os.environ.get("CDC_DB_URL") or None,
                             progress=progress)
    if tty:
        print(file=sys.stderr)
    if args.json:
        _print_json(agg)
    else:
        _print_sweep(agg)
        b = agg["backend"]
        print(f"{agg['n_experiments']} cells in {agg['wall_s']:.1f} s on {b['backend']}"
              f"{' at ' + b['ray_address'] if b.get('ray_address') else ''} with {settings.max_parallel} at once"
              f"{'; resumed ' + str(agg['resumed']) + ' unfinished cells' if agg.get('resumed') is not None else ''}"
              f"  (store {settings.data_dir})")
    return 0 if agg["status"] == "completed" else 1


def cmd_sweep_resume(args) -> int:
    d = _client(args).call("POST", f"/sweeps/{args.id}/resume")
    _print_json(d) if args.json else print(f"{args.id}: re-queued {d['requeued']} unfinished experiments")
    return 0


def cmd_sweep_list(args) -> int:
    d = _client(args).call("GET", f"/sweeps?limit={args.limit}&offset={args.offset}")
    if args.json:
        _print_json(d)
        return 0
    for s in d["items"]:
        print(_sweep_line(s))
    print(f"({len(d['items'])} of {d['total']})")
    return 0


def cmd_sweep_show(args) -> int:
    s = _client(args).call("GET", f"/sweeps/{args.id}")
    _print_json(s) if args.json else _print_sweep(s)
    return 0


def cmd_sweep_stop(args) -> int:
    d = _client(args).call("POST", f"/sweeps/{args.id}/stop")
    _print_json(d) if args.json else print(f"{args.id}: stopping {d['stopping']} experiments")
    return 0


def cmd_sweep_delete(args) -> int:
    _client(args).call("DELETE", f"/sweeps/{args.id}")
    print(f"{args.id}: deleted")
    return 0


def cmd_sweep_plot(args) -> int:
    print(_download(args, f"/sweeps/{args.id}/plot.png", ".png")[0])
    return 0


def register(sub) -> None:
    _register_exp(sub)
    _register_sweep(sub)


def _register_exp(sub) -> None:
    exp = sub.add_parser("exp", help="experiments on a running control plane (cdc serve)")
    es = exp.add_subparsers(dest="exp_command", metavar="ACTION")
    es.required = True

    p = es.add_parser("submit", help="POST /experiments (the cdc run flags)")
    add_run_flags(p)
    _common(p)
    p.add_argument("--wait", action="store_true", help="wait until it finishes")
    p.set_defaults(func=cmd_submit)

    p = es.add_parser("list", help="GET /experiments")
    _common(p)
    p.add_argument("--status", choices=["queued", "running", "completed", "failed", "stopped", "interrupted"])
    p.add_argument("--sweep", default=None, help="only this sweep's experiments")
    p.add_argument("--limit", type=int, default=50)
    p.add_argument("--offset", type=int, default=0)
    p.set_defaults(func=cmd_list)

    for name, fn, hlp in (("show", cmd_show, "GET /experiments/ID"),
                          ("metrics", cmd_metrics, "GET /experiments/ID/metrics"),
                          ("delete", cmd_delete, "DELETE /experiments/ID"),
                          ("watch", cmd_watch, "follow GET /experiments/ID/stream until the run ends")):
        p = es.add_parser(name, help=hlp)
        p.add_argument("id")
        _common(p)
        p.set_defaults(func=fn)

    p = es.add_parser("stop", help="POST /experiments/ID/stop")
    p.add_argument("id")
    _common(p)
    p.add_argument("--wait", action="store_true", help="wait until it has stopped")
    p.set_defaults(func=cmd_stop)

    for name, fn, hlp in (("recording", cmd_recording, "GET /experiments/ID/recording (MCAP)"),
                          ("plot", cmd_plot, "GET /experiments/ID/plot.png")):
        p = es.add_parser(name, help=hlp)
        p.add_argument("id")
        p.add_argument("-o", "--output", default=None)
        _common(p)
        p.set_defaults(func=fn)


def _grid_flags(p: argparse.ArgumentParser, example: str) -> None:
    p.add_argument("--grid", action="append", default=[], metavar="FIELD=V1,V2,...",
                   help=f"a grid axis, {example} (repeatable)")
    p.add_argument("--file", default=None, help="a JSON sweep spec {\"grid\": {...}, \"base\": {...}} instead")
    p.add_argument("--name", default=None)


def _register_sweep(sub) -> None:
    sw = sub.add_parser("sweep", help="sweeps on a running control plane (cdc serve)")
    ss = sw.add_subparsers(dest="sweep_command", metavar="ACTION")
    ss.required = True
    p = ss.add_parser("submit", help="POST /sweeps: --grid FIELD=V1,V2 ... over a base config (the cdc run flags)")
    add_run_flags(p)
    _common(p)
    _grid_flags(p, "e.g. --grid rch=0.25,0.5,1 --grid map=random-32-32-20,maze-32-32-2")
    p.add_argument("--wait", action="store_true", help="wait until every cell has finished")
    p.set_defaults(func=cmd_sweep_submit)

    p = ss.add_parser("run", help="run a sweep here without a server, on the process pool or on Ray "
                                  "(resumable: --resume ID runs only the cells that did not complete)")
    add_run_flags(p)
    _grid_flags(p, "as for submit")
    p.add_argument("--resume", default=None, metavar="SWEEP_ID", help="finish a sweep an earlier run left unfinished")
    p.add_argument("--backend", default="pool", choices=["pool", "ray"],
                   help="worker processes on this host (pool, default) or Ray tasks (ray)")
    p.add_argument("--ray-address", default=None, metavar="HOST:PORT",
                   help="with --backend ray: a running cluster's head ('auto': this host's); default a local Ray")
    p.add_argument("--workers", type=int, default=None, metavar="K",
                   help="cells at once (default: this host's cores on the pool, the cluster's CPUs on Ray)")
    p.add_argument("--data-dir", default="runs", help="the store and the runs' files (default ./runs/, "
                                                        "the same as cdc serve's)")
    p.add_argument("--db-url", default=None, metavar="URL", help="SQLAlchemy URL of the store (default $CDC_DB_URL, "
                                                                 "else SQLite in the data dir)")
    p.add_argument("--json", action="store_true", help="print the sweep's JSON (cells, counts, wall time)")
    p.set_defaults(func=cmd_sweep_run)

    p = ss.add_parser("resume", help="POST /sweeps/ID/resume: re-queue the cells that did not complete")
    p.add_argument("id")
    _common(p)
    p.set_defaults(func=cmd_sweep_resume)

    p = ss.add_parser("list", help="GET /sweeps")
    _common(p)
    p.add_argument("--limit", type=int, default=50)
    p.add_argument("--offset", type=int, default=0)
    p.set_defaults(func=cmd_sweep_list)
    for name, fn, hlp in (("show", cmd_sweep_show, "GET /sweeps/ID (mean TNCT and 95%% CI per cell)"),
                          ("stop", cmd_sweep_stop, "POST /sweeps/ID/stop"),
                          ("delete", cmd_sweep_delete, "DELETE /sweeps/ID")):
        p = ss.add_parser(name, help=hlp)
        p.add_argument("id")
        _common(p)
        p.set_defaults(func=fn)
    p = ss.add_parser("plot", help="GET /sweeps/ID/plot.png")
    p.add_argument("id")
    p.add_argument("-o", "--output", default=None)
    _common(p)
    p.set_defaults(func=cmd_sweep_plot)
