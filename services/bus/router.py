"""A standalone Zenoh router (mode router, scouting off), behind ``cdc router``.

Used where the router must outlive (or be restarted independently of) the launcher: across
network namespaces or hosts (``deploy/netns.py``), and for the router-restart fault. With
``connect`` it is a host router of a mesh: it dials another router (the hub's) and is ready only
once that link is up; a hub it cannot reach within ``connect_timeout`` is an error, not a router
that silently serves its host alone."""
from __future__ import annotations

import json
import threading
from typing import Callable

from services.bus.session import BusConfig, open_session


def router_config(listen: list[str], connect: list[str], connect_timeout: float,
                  config_file: str | None) -> BusConfig:
    if not listen and not config_file:
        raise ValueError("router: give --listen ENDPOINT (or a --bus-config with listen/endpoints)")
    if connect_timeout <= 0:
        raise ValueError(f"router: --connect-timeout must be > 0, got {connect_timeout}")
    extra = {"connect/exit_on_failure": True, "connect/timeout_ms": int(connect_timeout * 1000)} if connect else {}
    return BusConfig(mode="router", listen=list(listen), connect=list(connect), config_file=config_file,
                     extra=extra)


def run_router(bus: BusConfig, connect_timeout: float, stop: threading.Event,
               on_ready: Callable[[str], None]) -> None:
    """Open the router, call ``on_ready`` with its ready line, and serve until ``stop`` is set."""
    listening = json.loads(bus.to_zenoh().get_json("listen/endpoints"))
    if isinstance(listening, dict):
        listening = listening.get("router", [])
    try:
        session = open_session(bus)
    except ConnectionError:
        if bus.connect:
            raise ConnectionError(f"router: no router reachable at {', '.join(bus.connect)} within "
                                  f"{connect_timeout:g} s") from None
        raise
    try:
        peers = f" connected={','.join(str(z) for z in session.info.routers_zid())}" if bus.connect else ""
        on_ready(f"cdc router: ready zid={session.info.zid()} listen={','.join(map(str, listening))}{peers}")
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
