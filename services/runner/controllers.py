"""Controller registry: a name -> the edge controller and (optionally) the cloud controller.

The top floor composes here; ``edge_agent`` and ``cloud_server`` never import each other.
Controllers are imported when first made (an edge process loads only its own); every entry's
module exists, so a missing one is an error (tests/test_registry.py), never a silently absent
controller.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass


@dataclass(frozen=True)
class ControllerSpec:
    name: str
    edge: str  # "module:Class"
    cloud: str | None = None  # "module:Class" or None for controllers without communication
    summary: str = ""

    def make_edge(self):
        return _load(self.edge)()

    def make_cloud(self, **kwargs):
        return None if self.cloud is None else _load(self.cloud)(**kwargs)


def _load(ref: str):
    mod, cls = ref.split(":")
    return getattr(importlib.import_module(mod), cls)


_ALL = [
    ControllerSpec("local-astar", "edge_agent.local_astar:LocalAStar", None,
                   "follow a shortest path (BFS/A*); no communication"),
    ControllerSpec("astar-plain", "edge_agent.local_astar:AStarPlain", None,
                   "the paper's local A* exactly: next move on the shortest path, no penalty, no escape"),
    ControllerSpec("local-gru", "edge_agent.local_gru:LocalGru", None,
                   "on-board CNN-GRU policy (behaviour cloning, then actor-critic); NumPy inference"),
    ControllerSpec("local-gru-noil", "edge_agent.local_gru:LocalGruNoIL", None,
                   "the CNN-GRU trained by actor-critic from scratch (the paper's no-imitation ablation)"),
    ControllerSpec("stay", "edge_agent.stay:Stay", None,
                   "every robot stays, no computation: measures the emulator's own floor"),
    ControllerSpec("reserve-astar", "edge_agent.local_astar:LocalAStar", "cloud_server.reservation:ReservationPlanner",
                   "cloud: shortest paths with a one-step reservation table for connected agents"),
    ControllerSpec("odrm-astar", "edge_agent.local_astar:LocalAStar", "cloud_server.odrm_astar:OdrmAStar",
                   "paper's communication-aware ODrM*+A* baseline (eq. 14)"),
    ControllerSpec("pibt", "edge_agent.local_astar:LocalAStar", "cloud_server.pibt_controller:PibtController",
                   "cloud: priority inheritance with backtracking over connected agents"),
]


CONTROLLERS = {s.name: s for s in _ALL}
