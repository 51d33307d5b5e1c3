"""Service-mode process entry points: ``cdc world|edge|channel|cloud`` and ``cdc launch``.

Each role process connects to the run's router as a zenoh client, declares its subscribers,
announces a liveliness token and runs until the run ends or a ``quit`` arrives; SIGTERM closes
the session cleanly. Its final statistics go out on the run's ``metrics`` key.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--endpoint", required=True, help="router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--run-id", required=True)
    p.add_argument("--config", required=True, help="resolved run config (JSON)")
    p.add_argument("--bus-config", default=None, help="zenoh JSON5 config (TLS, access control) from deploy/")


def _setup(args):
    from services.bus.keys import Keys
    from services.bus.node import Node
    from services.bus.session import BusConfig, open_session
    from services.runner.config import RunConfig
    from services.runner.service import timing_for

    try:
        cfg = RunConfig.from_dict(json.loads(Path(args.config).read_text())).validate()
    except json.JSONDecodeError as e:
        raise ValueError(f"{args.config}: not valid JSON ({e.msg})") from None
    session = open_session(BusConfig(mode="client", connect=[args.endpoint], config_file=args.bus_config))
    node = Node(session, Keys(args.run_id), args.role)

    def on_term(signum, frame):
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, on_term)
    return cfg, node, session, timing_for(cfg)


def _finish(node, session, source: str, stats: dict) -> None:
    try:
        node.publish(node.keys.metrics, "metrics", t=-1, source=source, final=True, stats=stats)
    finally:
        node.close()
        session.close()


def cmd_world(args) -> int:
    from services.world.process import run_world

    cfg, node, session, timing = _setup(args)
    try:
        run_world(node, cfg, timing)
    finally:
        node.close()
        session.close()
    return 0


def cmd_edge(args) -> int:
    from edge_agent.__main__ import main as edge_main
    from services.runner.config import RunConfig
    from services.runner.service import edge_argv

    cfg = RunConfig.from_dict(json.loads(Path(args.config).read_text())).validate()
    return edge_main(edge_argv(cfg, args.config, args.endpoint, args.run_id, args.edge_index, args.agents,
                               args.bus_config))


def cmd_channel(args) -> int:
    from channel_emulator.process import run_channel
    from edge_agent.core import hidden_dim as hidden_dim_of
    from services.mapf.maps import resolve_map
    from services.runner.controllers import CONTROLLERS

    cfg, node, session, timing = _setup(args)
    grid = resolve_map(cfg.map, cfg.maps_dir)
    spec = CONTROLLERS[cfg.controller]
    hidden_dim = hidden_dim_of(CONTROLLERS[cfg.edge_controller].make_edge())  # what the edges upload
    stats = {}
    try:
        stats = run_channel(node, cfg, grid, timing, spec.cloud is not None, hidden_dim, spec.allocates_dl)
    finally:
        _finish(node, session, "channel", stats)
    return 0


def cmd_cloud(args) -> int:
    from cloud_server.process import run_cloud
    from services.mapf.maps import resolve_map
    from services.runner.controllers import CONTROLLERS

    cfg, node, session, timing = _setup(args)
    grid = resolve_map(cfg.map, cfg.maps_dir)
    spec = CONTROLLERS[cfg.controller]
    if spec.cloud is None:
        raise ValueError(f"controller: {cfg.controller} has no cloud side")
    from edge_agent.core import hidden_dim as hidden_dim_of

    hidden_dim = hidden_dim_of(CONTROLLERS[cfg.edge_controller].make_edge())  # the belief keeps what edges upload
    stats = {}
    try:
        stats = run_cloud(node, spec.make_cloud(cfg), grid, cfg.agents, cfg.seed, cfg.steps,
                          hidden_dim=hidden_dim, timing=timing)
    finally:
        _finish(node, session, "cloud", _lite(stats))
    return 0


def _lite(stats: dict) -> dict:
    """Final report without per-step sample lists, except compact percentiles."""
    from services.runner.summary import percentiles_ms

    out = {}
    for k, v in stats.items():
        out[k] = v if k in ("dl_latency_s", "controller") else percentiles_ms(v) if isinstance(v, list) else v
    return out


def cmd_launch(args) -> int:
    from services.cli.run import config_from_args
    from services.runner.service import run_service
    from services.runner.summary import format_summary

    if args.profile:
        prof = json.loads(Path(args.profile).read_text())
        from services.runner.config import RunConfig

        cfg = RunConfig.from_dict({**prof.get("config", {}), "mode": "service"}).validate()
    else:
        args.mode = "service"
        cfg = config_from_args(args)
    summary = run_service(cfg, progress=not args.json)
    print(json.dumps(summary) if args.json else format_summary(summary))
    return 0


def register(sub) -> None:
    for name, fn, help_ in (("world", cmd_world, "service mode: the world (ground truth, step clock)"),
                            ("channel", cmd_channel, "service mode: the channel emulator (MAC/PHY)"),
                            ("cloud", cmd_cloud, "service mode: the cloud controller")):
        p = sub.add_parser(name, help=help_)
        _common(p)
        p.set_defaults(func=fn, role=name)
    p = sub.add_parser("edge", help="service mode: an edge process hosting agents")
    _common(p)
    p.add_argument("--edge-index", type=int, required=True)
    p.add_argument("--agents", required=True, help="agent ids hosted, e.g. 0-15")
    p.set_defaults(func=cmd_edge, role="edge")
    from services.cli.run import add_run_flags

    p = sub.add_parser("launch", help="start router and all processes of one experiment (service mode)")
    add_run_flags(p, mode_default="service")
    p.add_argument("--profile", default=None, help="launch profile JSON from deploy/ (its 'config' object)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_launch)
