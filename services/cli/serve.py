"""``cdc serve``: the control plane (REST API, queue, dashboard) on 127.0.0.1 by default."""
from __future__ import annotations

from services.control_plane.serve import add_serve_args, cmd_serve


def register(sub) -> None:
    p = sub.add_parser("serve", help="start the control plane (REST API, experiment queue, dashboard)")
    add_serve_args(p)
    p.set_defaults(func=cmd_serve)
