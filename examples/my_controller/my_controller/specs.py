"""The plugin's registrations: one ``ControllerSpec`` per entry point (pyproject.toml)."""
from __future__ import annotations

from services.runner.controllers import ControllerSpec

from .edge import GreedyEdge


def _reroute_cloud() -> type:
    # Imported when a cloud is wanted, never by the processes that only validate a config.
    from .cloud import RerouteCloud

    return RerouteCloud


GREEDY = ControllerSpec("greedy", GreedyEdge, None, "example plugin: greedy shortest-path edge, no communication")
GREEDY_REROUTE = ControllerSpec("greedy-reroute", GreedyEdge, _reroute_cloud,
                                "example plugin: greedy edge; the cloud reroutes only robots in conflict")
