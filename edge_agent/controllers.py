"""The on-board controllers by name: the table an edge process resolves ``--local NAME`` through.

Plain imports, so a reader and the floors contract see every class an edge can run; each is a
NumPy-only module of this package (the ``edge-numpy-only`` contract), so importing the table
pulls in nothing heavy, and an edge constructs (loads the weights of) only the one it runs.
The registry of whole controllers (edge plus cloud side) lives a floor higher, in
``services/runner/controllers.py``, and names these same classes; ``edge_agent`` never
imports it.

An edge controller registered by a plugin (the ``cdc.controllers`` entry points) is not in
this table: the launcher passes it as ``module:Class`` and the edge imports just that module.
"""
from __future__ import annotations

import importlib

from .astar_follow import AStarFollow
from .local_astar import AStarPlain, LocalAStar
from .local_follow import LocalFollow
from .local_gru import LocalGru, LocalGruNoIL
from .stay import Stay

EDGE_CONTROLLERS: dict[str, type] = {
    "local-astar": LocalAStar,
    "astar-plain": AStarPlain,
    "astar-follow": AStarFollow,
    "local-gru": LocalGru,
    "local-gru-noil": LocalGruNoIL,
    "local-follow": LocalFollow,
    "stay": Stay,
}


def edge_ref(cls: type) -> str:
    """What ``--local`` says for edge class ``cls``: its name here, else ``module:Class``."""
    for name, known in EDGE_CONTROLLERS.items():
        if known is cls:
            return name
    return f"{cls.__module__}:{cls.__qualname__}"


def resolve(ref: str) -> type:
    """The edge class ``--local`` names (a name in :data:`EDGE_CONTROLLERS`, or a plugin's
    ``module:Class``); ``ValueError`` or ``ImportError`` with a one-line reason otherwise."""
    if ref in EDGE_CONTROLLERS:
        return EDGE_CONTROLLERS[ref]
    if ":" not in ref:
        raise ValueError(f"--local: unknown edge controller {ref!r} (known: {', '.join(EDGE_CONTROLLERS)}, "
                         f"or module:Class)")
    mod, _, qual = ref.partition(":")
    obj = importlib.import_module(mod)
    for part in qual.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            raise ValueError(f"--local: {mod} has no {qual!r}")
    if not isinstance(obj, type):
        raise ValueError(f"--local: {ref} is not a class")
    return obj
