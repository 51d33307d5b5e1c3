"""Controller registry: one explicit table, a name -> the edge controller and (optionally) the cloud controller.

The top floor composes here; ``edge_agent`` and ``cloud_server`` never import each other.

How the table is wired, and why:

- **Edge classes are imported directly.** They are NumPy-only modules of ``edge_agent`` (the
  ``edge-numpy-only`` contract), cheap to import.
- **Cloud classes are reached through one small factory each** (``_hybrid()`` runs
  ``from cloud_server.hybrid import Hybrid`` and returns the class): still plain imports that a
  reader and the floors contract see, but run only when a cloud controller is wanted. They pull
  in numba (reservation, PIBT) or torch (hybrid), while this module is imported by every process
  that validates a run config (world, channel, launcher, CLI, REST); none of those should pay
  for torch because ``hybrid`` is in the table.
- **An edge process never imports this module.** The launcher gives it the edge class's name in
  ``edge_agent/controllers.py`` (``--local NAME``, :attr:`ControllerSpec.edge_ref`), which the
  edge resolves through that table, and the cloud's ``mode`` read from the cloud *class*
  (:attr:`ControllerSpec.cloud_mode`: importing its module, never building it, so no
  checkpoint is loaded per edge).

Every entry's module exists, so a missing one is an error (tests/test_registry.py), never a
silently absent controller.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from edge_agent.controllers import edge_ref
from edge_agent.local_astar import AStarPlain, LocalAStar
from edge_agent.local_gru import LocalGru, LocalGruNoIL
from edge_agent.stay import Stay


@dataclass(frozen=True)
class ControllerSpec:
    name: str
    edge: type  # the on-board controller class
    cloud: Callable[[], type] | None = None  # imports and returns the cloud class; None: no communication
    summary: str = ""

    def make_edge(self):
        return self.edge()

    def cloud_class(self) -> type | None:
        return None if self.cloud is None else self.cloud()

    def make_cloud(self, run=None, **kwargs):
        """The cloud controller; ``run`` (a RunConfig) gives its ``tau_ms`` and, to a controller
        that models the radio (``configure``), the run's radio settings."""
        if self.cloud is None:
            return None
        if run is not None:
            kwargs.setdefault("tau_ms", run.tau_ms)
        ctl = self.cloud_class()(**kwargs)
        if run is not None and hasattr(ctl, "configure"):
            ctl.configure(run)
        return ctl

    @property
    def cloud_mode(self) -> str:
        """How an edge applies the DL: the cloud class's ``mode`` ("override" | "residual"), or
        "none" without a cloud side."""
        return "none" if self.cloud is None else self.cloud_class().mode

    @property
    def edge_ref(self) -> str:
        """What the edge process gets as ``--local`` (resolved by ``edge_agent/controllers.py``)."""
        return edge_ref(self.edge)

    @property
    def allocates_dl(self) -> bool:
        """The cloud side ranks the DL candidates itself (the channel then defers its DL grant)."""
        return self.cloud is not None and bool(getattr(self.cloud_class(), "allocates", False))


# The cloud classes, each imported when first asked for (numba, torch: see the module docstring).
def _reservation() -> type:
    from cloud_server.reservation import ReservationPlanner

    return ReservationPlanner


def _odrm_astar() -> type:
    from cloud_server.odrm_astar import OdrmAStar

    return OdrmAStar


def _pibt() -> type:
    from cloud_server.pibt_controller import PibtController

    return PibtController


def _hybrid() -> type:
    from cloud_server.hybrid import Hybrid

    return Hybrid


def _hybrid_snr() -> type:
    from cloud_server.hybrid import HybridSnr

    return HybridSnr


def _hybrid_noeem() -> type:
    from cloud_server.hybrid import HybridNoEem

    return HybridNoEem


_ALL = [
    ControllerSpec("local-astar", LocalAStar, None,
                   "follow a shortest path (BFS/A*); no communication"),
    ControllerSpec("astar-plain", AStarPlain, None,
                   "the paper's local A* exactly: next move on the shortest path, no penalty, no escape"),
    ControllerSpec("local-gru", LocalGru, None,
                   "on-board CNN-GRU policy (behaviour cloning, then actor-critic); NumPy inference"),
    ControllerSpec("local-gru-noil", LocalGruNoIL, None,
                   "the CNN-GRU trained by actor-critic from scratch (the paper's no-imitation ablation)"),
    ControllerSpec("stay", Stay, None,
                   "every robot stays, no computation: measures the emulator's own floor"),
    ControllerSpec("reserve-astar", LocalAStar, _reservation,
                   "cloud: shortest paths with a one-step reservation table for connected agents"),
    ControllerSpec("odrm-astar", LocalAStar, _odrm_astar,
                   "paper's communication-aware ODrM*+A* baseline (eq. 14)"),
    ControllerSpec("pibt", LocalAStar, _pibt,
                   "cloud: priority inheritance with backtracking over connected agents"),
    ControllerSpec("hybrid", LocalGru, _hybrid,
                   "the paper's method: local-gru on board, the cloud's residual Δℓ and event-aware DL allocation"),
    ControllerSpec("hybrid-snr", LocalGru, _hybrid_snr,
                   "hybrid with the DL granted by SNR rank instead of the event-aware score (same checkpoint)"),
    ControllerSpec("hybrid-noeem", LocalGru, _hybrid_noeem,
                   "ablation: the cloud residual without the event estimator and the belief (own checkpoint)"),
]


CONTROLLERS = {s.name: s for s in _ALL}
