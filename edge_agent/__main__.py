"""``python -m edge_agent``: the edge process's own light entry point.

It parses only what an edge needs and imports only the ground floor (bus, map, NumPy
controllers): no JIT, no scipy, no web stack, so an edge process stays small (the launcher and
``cdc edge`` both start edges through here).
"""
from __future__ import annotations

import argparse
import gc
import json
import signal
import sys
from pathlib import Path


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m edge_agent", description="CDC-MAPF edge process")
    p.add_argument("--endpoint", required=True)
    p.add_argument("--run-id", required=True)
    p.add_argument("--config", required=True, help="resolved run config (JSON): map, maps_dir, seed, agents")
    p.add_argument("--edge-index", type=int, required=True)
    p.add_argument("--agents", required=True, help="agent ids hosted, e.g. 0-15")
    p.add_argument("--local", required=True,
                   help="edge controller: a name in edge_agent/controllers.py, or a plugin's module:Class")
    p.add_argument("--cloud-mode", choices=["none", "override", "residual"], default="none")
    p.add_argument("--tpkt", type=float, required=True)
    p.add_argument("--air-s", type=float, default=1e-3)
    p.add_argument("--time-dilation", type=float, default=None)
    p.add_argument("--lockstep", action="store_true")
    p.add_argument("--ul-content", choices=["paper", "intents", "positions"], default="paper")
    p.add_argument("--sender-hidden", action="store_true", help="intents ULs carry the sender's own h_t")
    p.add_argument("--bus-config", default=None)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    from services.bus.keys import Keys, edge_partition, parse_agent_range
    from services.bus.node import Node
    from services.bus.lifeline import follow_launcher
    from services.bus.session import BusConfig, open_session
    from services.bus.timing import StepTiming
    from services.mapf.maps import resolve_map

    from services.mapf.controller import ControllerError

    from .controllers import resolve
    from .process import run_edge

    try:
        cfg = json.loads(Path(args.config).read_text())
        agents = parse_agent_range(args.agents)
        if agents.stop > int(cfg["agents"]):
            raise ValueError(f"--agents: {args.agents} outside 0-{int(cfg['agents']) - 1}")
        # Every edge's agents (the world's split), so d2d knows which edge hosts a FOV peer.
        parts = edge_partition(int(cfg["agents"]), int(cfg.get("edge_processes", 1)))
        grid = resolve_map(cfg["map"], cfg.get("maps_dir"))
        controller = resolve(args.local)()
    except (ValueError, OSError, KeyError, ImportError, AttributeError) as e:
        print(f"edge: error: {e}", file=sys.stderr)
        return 2
    timing = StepTiming(tpkt=args.tpkt, lockstep=args.lockstep, air_s=args.air_s, dilation=args.time_dilation)
    follow_launcher()  # a killed launcher leaves no edge behind (services/bus/lifeline.py)
    session = open_session(BusConfig(mode="client", connect=[args.endpoint], config_file=args.bus_config))
    node = Node(session, Keys(args.run_id), "edge")

    def on_term(signum, frame):
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, on_term)
    stats: dict = {}
    # Everything built so far lives for the whole run: keep it out of the cyclic GC's scans, so
    # a full collection mid-run does not stall a step for milliseconds.
    gc.collect()
    gc.freeze()
    try:
        stats = run_edge(node, args.edge_index, agents, controller, grid, int(cfg["seed"]), timing,
                         has_cloud=args.cloud_mode != "none", cloud_mode=args.cloud_mode, parts=parts,
                         ul_content=args.ul_content, sender_hidden=args.sender_hidden)
    except ControllerError as e:  # its reset raised
        stats = {"fatal": str(e)}
    finally:
        try:
            node.publish_final(f"edge/{args.edge_index}", stats=_lite(stats))
        finally:
            node.close()
            session.close()
    if stats.get("fatal"):  # the controller failed: one line, and an exit status the launcher reports
        print(f"edge: error: {stats['fatal']}", file=sys.stderr)
        return 3
    return 0


def _lite(stats: dict) -> dict:
    """Final report: per-step samples only for DL latency (the launcher aggregates those)."""
    out = {}
    for k, v in stats.items():
        if isinstance(v, list) and k != "dl_latency_s":
            v = {"n": len(v), "mean": (sum(v) / len(v)) if v else 0.0, "max": max(v) if v else 0.0}
        out[k] = v
    return out


if __name__ == "__main__":
    sys.exit(main())
