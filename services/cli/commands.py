"""The ``cdc`` command groups: one explicit table of imported modules, each with
``register(subparsers)``. Add a new group here (an import and a row)."""
from __future__ import annotations

from services.cli import (bench, exp, expert, radio, recording, reproduce, router, run, serve, service,
                          train)

GROUPS = (run, bench, radio, expert, serve, exp, service, router, recording, train, reproduce)
