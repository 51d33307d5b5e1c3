"""Service-mode process entry points: ``cdc world|edge|channel|cloud`` (the role processes,
:mod:`services.roles`) and ``cdc launch`` (router and every process of one experiment)."""
from __future__ import annotations

import argparse
import json

from services.runner.flags import add_run_flags, config_from_args, config_from_profile


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--endpoint", required=True, help="router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--run-id", required=True)
    p.add_argument("--config", required=True, help="resolved run config (JSON)")
    p.add_argument("--bus-config", default=None, help="zenoh JSON5 config (TLS, access control) from deploy/")


def cmd_world(args) -> int:
    from services.roles import run_world_role

    run_world_role(args.config, args.endpoint, args.run_id, args.bus_config)
    return 0


def cmd_edge(args) -> int:
    from services.roles import run_edge_role

    return run_edge_role(args.config, args.endpoint, args.run_id, args.edge_index, args.agents, args.bus_config)


def cmd_channel(args) -> int:
    from services.roles import run_channel_role

    run_channel_role(args.config, args.endpoint, args.run_id, args.bus_config)
    return 0


def cmd_cloud(args) -> int:
    from services.roles import run_cloud_role

    run_cloud_role(args.config, args.endpoint, args.run_id, args.bus_config)
    return 0


def cmd_launch(args) -> int:
    from services.runner.service import run_service
    from services.runner.summary import format_summary

    if args.profile:
        cfg = config_from_profile(args.profile)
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

    p = sub.add_parser("launch", help="start router and all processes of one experiment (service mode)")
    add_run_flags(p, mode_default="service")
    p.add_argument("--profile", default=None, help="launch profile JSON from deploy/ (its 'config' object)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_launch)
