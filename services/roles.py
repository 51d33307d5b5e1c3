"""The service-mode role processes behind ``cdc world|edge|channel|cloud``.

Each role process connects to the run's router as a zenoh client, declares its subscribers,
announces a liveliness token and runs until the run ends or a ``quit`` arrives; SIGTERM closes
the session cleanly. Its final statistics go out on the run's ``metrics`` key.
"""
from __future__ import annotations

import json
import signal
from pathlib import Path


def _connect(config_path: str, endpoint: str, run_id: str, role: str, bus_config: str | None):
    """(config, node, session, timing) of one role process; SIGTERM then ends it cleanly."""
    from services.bus.keys import Keys
    from services.bus.lifeline import follow_launcher
    from services.bus.node import Node
    from services.bus.session import BusConfig, open_session
    from services.runner.config import RunConfig
    from services.runner.service import timing_for

    follow_launcher()

    try:
        cfg = RunConfig.from_dict(json.loads(Path(config_path).read_text())).validate()
    except json.JSONDecodeError as e:
        raise ValueError(f"{config_path}: not valid JSON ({e.msg})") from None
    session = open_session(BusConfig(mode="client", connect=[endpoint], config_file=bus_config))
    node = Node(session, Keys(run_id), role)

    def on_term(signum, frame):
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, on_term)
    return cfg, node, session, timing_for(cfg)


def _finish(node, session, source: str, stats: dict) -> None:
    try:
        node.publish_final(source, stats=stats)
    finally:
        node.close()
        session.close()


def _as_percentiles(stats: dict, keys) -> dict:
    """``stats`` with the sample lists under ``keys`` replaced by their percentiles (ms): a
    1,000-step run's UL latencies are 64,000 samples, the report needs four numbers."""
    from services.runner.summary import percentiles_ms

    return {k: percentiles_ms(v) if k in keys and isinstance(v, list) else v for k, v in stats.items()}


def _lite(stats: dict) -> dict:
    """Final report without per-step sample lists, except compact percentiles."""
    return _as_percentiles(stats, [k for k in stats if k not in ("dl_latency_s", "controller")])


def run_world_role(config_path: str, endpoint: str, run_id: str, bus_config: str | None = None) -> None:
    from services.world.process import run_world

    cfg, node, session, timing = _connect(config_path, endpoint, run_id, "world", bus_config)
    try:
        run_world(node, cfg, timing)
    finally:
        node.close()
        session.close()


def run_edge_role(config_path: str, endpoint: str, run_id: str, edge_index: int, agents: str,
                  bus_config: str | None = None) -> int:
    from edge_agent.__main__ import main as edge_main
    from services.runner.config import RunConfig
    from services.runner.service import edge_argv

    cfg = RunConfig.from_dict(json.loads(Path(config_path).read_text())).validate()
    return edge_main(edge_argv(cfg, config_path, endpoint, run_id, edge_index, agents, bus_config))


def run_channel_role(config_path: str, endpoint: str, run_id: str, bus_config: str | None = None) -> None:
    from channel_emulator.process import run_channel
    from edge_agent.core import hidden_dim as hidden_dim_of
    from services.mapf.maps import resolve_map
    from services.runner.controllers import CONTROLLERS

    cfg, node, session, timing = _connect(config_path, endpoint, run_id, "channel", bus_config)
    grid = resolve_map(cfg.map, cfg.maps_dir)
    spec = CONTROLLERS[cfg.controller]
    from edge_agent.core import ul_hidden_dim

    # what the edges upload per row under the run's UL content (the scheduling size)
    hidden_dim = ul_hidden_dim(cfg.ul_content, hidden_dim_of(CONTROLLERS[cfg.edge_controller].make_edge()),
                               spec.reads_sender_hidden)
    stats = {}
    try:
        stats = run_channel(node, cfg, grid, timing, spec.cloud is not None, hidden_dim, spec.allocates_dl)
    finally:
        _finish(node, session, "channel", _as_percentiles(stats, ("ul_latency_s", "cloud_latency_s")))


def run_cloud_role(config_path: str, endpoint: str, run_id: str, bus_config: str | None = None) -> None:
    from cloud_server.process import run_cloud
    from services.mapf.maps import resolve_map
    from services.runner.controllers import CONTROLLERS

    cfg, node, session, timing = _connect(config_path, endpoint, run_id, "cloud", bus_config)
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
