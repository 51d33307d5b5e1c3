"""Zenoh session factory: router / peer / client from one config, explicit endpoints only.

Embedded default: the coordinating process (the launcher) opens a router on a free loopback
port; every other process connects to it as a client. Multicast and gossip scouting are off,
so nothing is discovered beyond the endpoints given (and no traffic leaves loopback).
Shared memory is off (see :meth:`BusConfig.to_zenoh`).
Reliable messages use ``CongestionControl.BLOCK`` (the default, DROP, loses messages silently
under load).
"""
from __future__ import annotations

import json
import os
import socket
from dataclasses import dataclass, field

import zenoh


@dataclass
class BusConfig:
    mode: str = "client"  # router | peer | client
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    # Optional raw JSON5 overrides (path -> JSON value), e.g. TLS or access control from deploy/.
    extra: dict[str, object] = field(default_factory=dict)
    config_file: str | None = None

    def to_zenoh(self) -> "zenoh.Config":
        c = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        c.insert_json5("mode", json.dumps(self.mode))
        if self.listen:
            c.insert_json5("listen/endpoints", json.dumps(self.listen))
        if self.connect:
            c.insert_json5("connect/endpoints", json.dumps(self.connect))
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("scouting/gossip/enabled", "false")
        # Zenoh's shared-memory transport is on by default and moves every message above 3 KB
        # through a 16 MB pool that each receiver maps: with 64 edge processes that is 16 MB of
        # RSS per edge for no gain at our message sizes (a few KB), so it is off.
        c.insert_json5("transport/shared_memory/enabled", "false")
        for k, v in self.extra.items():
            c.insert_json5(k, json.dumps(v))
        return c


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _check_runtime_env() -> None:
    # An empty ZENOH_RUNTIME makes zenoh.open() panic (PanicException is not an Exception).
    if "ZENOH_RUNTIME" in os.environ and not os.environ["ZENOH_RUNTIME"].strip():
        del os.environ["ZENOH_RUNTIME"]


def open_session(cfg: BusConfig) -> "zenoh.Session":
    _check_runtime_env()
    try:
        return zenoh.open(cfg.to_zenoh())
    except BaseException as e:  # pyo3 PanicException derives from BaseException
        if isinstance(e, (KeyboardInterrupt, SystemExit)):
            raise
        raise ConnectionError(f"bus: cannot open a zenoh {cfg.mode} session "
                              f"(connect={cfg.connect}, listen={cfg.listen}): {e}") from None


def open_router(port: int | None = None, host: str = "127.0.0.1") -> tuple["zenoh.Session", str]:
    port = port or free_port(host)
    endpoint = f"tcp/{host}:{port}"
    return open_session(BusConfig(mode="router", listen=[endpoint])), endpoint


def client(endpoint: str, config_file: str | None = None) -> "zenoh.Session":
    return open_session(BusConfig(mode="client", connect=[endpoint], config_file=config_file))


BLOCK = zenoh.CongestionControl.BLOCK
