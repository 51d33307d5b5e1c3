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

    def make_cloud(self, run=None, **kwargs):
        """The cloud controller; ``run`` (a RunConfig) gives its ``tau_ms`` and, to a controller
        that models the radio (``configure``), the run's radio settings."""
        if self.cloud is None:
            return None
        if run is not None:
            kwargs.setdefault("tau_ms", run.tau_ms)
        ctl = _load(self.cloud)(**kwargs)
        if run is not None and hasattr(ctl, "configure"):
            ctl.configure(run)
        return ctl

    @property
    def allocates_dl(self) -> bool:
        """The cloud side ranks the DL candidates itself (the channel then defers its DL grant)."""
        return self.cloud is not None and bool(getattr(_load(self.cloud), "allocates", False))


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
    ControllerSpec("hybrid", "edge_agent.local_gru:LocalGru", "cloud_server.hybrid:Hybrid",
                   "the paper's method: local-gru on board, the cloud's residual Δℓ and event-aware DL allocation"),
    ControllerSpec("hybrid-snr", "edge_agent.local_gru:LocalGru", "cloud_server.hybrid:HybridSnr",
                   "hybrid with the DL granted by SNR rank instead of the event-aware score (same checkpoint)"),
    ControllerSpec("hybrid-noeem", "edge_agent.local_gru:LocalGru", "cloud_server.hybrid:HybridNoEem",
                   "ablation: the cloud residual without the event estimator and the belief (own checkpoint)"),
]


CONTROLLERS = {s.name: s for s in _ALL}
