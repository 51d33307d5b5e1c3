"""The ``cdc`` command line: argument parsing and printing only (the work is in the library
packages). Each command group lives in its own module exposing ``register(subparsers)``, listed
in :mod:`services.cli.commands`; errors a user can cause raise :class:`UsageError` (or a
``ValueError`` subclass such as ``MapError``) and end as one line on stderr with exit 2."""
from __future__ import annotations

import argparse
import sys

from services.cli.errors import UsageError  # noqa: F401  (re-exported: `from services.cli import UsageError`)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cdc", description="CDC-MAPF: network-timed lifelong MAPF emulator")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    from services.cli.commands import GROUPS  # here, not at the top: `python -m services.cli.router` loads no group

    for group in GROUPS:
        group.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
    except KeyboardInterrupt:
        print("cdc: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError) as e:  # MapError, UsageError, ConfigError and file errors are ValueError/OSError
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"cdc: error: {msg}", file=sys.stderr)
        return 2
    except RuntimeError as e:  # a service run that failed (a child exited with an error): its one line
        from services.runner.service import ServiceError

        if not isinstance(e, ServiceError):
            raise
        print(f"cdc: error: {str(e).splitlines()[0] if str(e) else 'service run failed'}", file=sys.stderr)
        return 1
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
