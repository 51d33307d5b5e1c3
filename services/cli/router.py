"""``cdc router``: a standalone Zenoh router process (:mod:`services.bus.router`).

It prints one ready line on stdout once it listens (with ``--connect``: once the link to that
router is up; none within ``--connect-timeout`` is an error, exit 2), then runs until SIGTERM or
SIGINT and closes cleanly. A ``--bus-config`` JSON5 file (``deploy/profiles``) adds TLS and
access control.
"""
from __future__ import annotations

import signal
import sys
import threading


def register(sub) -> None:
    p = sub.add_parser("router", help="a standalone zenoh router (for multi-host / namespace deployments)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 or tls/10.0.0.1:7447 (repeatable; "
                        "default: the bus config's listen/endpoints)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another router to peer with (a mesh's hub router), e.g. tls/10.0.0.1:7447 (repeatable)")
    p.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                   help="with --connect: give up (exit 2) when no router answers within S seconds")
    p.add_argument("--bus-config", default=None, help="zenoh JSON5 config (TLS, access control) from deploy/")
    p.set_defaults(func=cmd_router)


def cmd_router(args) -> int:
    from services.bus.router import router_config, run_router

    bus = router_config(args.listen, args.connect, args.connect_timeout, args.bus_config)
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    run_router(bus, args.connect_timeout, stop, lambda line: print(line, flush=True))
    print("cdc router: closed", file=sys.stderr, flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m services.cli.router``: the same command without loading every CLI group."""
    import argparse

    parser = argparse.ArgumentParser(prog="cdc")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["router", *(sys.argv[1:] if argv is None else argv)])
    try:
        return args.func(args)
    except (ValueError, OSError) as e:
        print(f"cdc: error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
