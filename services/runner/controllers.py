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

- **Plugins** (other packages' controllers) come in through the ``cdc.controllers`` entry-point
  group: ``my-ctl = my_pkg.module:SPEC``, ``SPEC`` a :class:`ControllerSpec` built like the
  entries below (its edge an edge controller class, its cloud a function returning the cloud
  class; the two interfaces are ``EdgeController`` and ``CloudController`` in
  ``services/mapf/controller.py``). :data:`CONTROLLERS` lists them beside the project's own;
  reading the entry points imports no plugin, and a built-in name never reads them. A plugin is
  imported and checked when first looked up; a broken one (import error, not a spec, a class
  lacking part of its interface) is a one-line :class:`PluginError` naming it. Its edge class is
  not in ``edge_agent``'s table, so edges get it as ``--local module:Class``.

Every entry's module exists, so a missing one is an error (tests/test_registry.py), never a
silently absent controller.
"""
from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Callable

import numpy as np

from edge_agent.astar_follow import AStarFollow
from edge_agent.controllers import edge_ref
from edge_agent.local_astar import AStarPlain, LocalAStar
from edge_agent.local_follow import LocalFollow
from edge_agent.local_gru import LocalGru, LocalGruNoIL
from edge_agent.stay import Stay
from services.mapf.controller import CloudController, EdgeController
from services.mapf.grid import ConfigError

if TYPE_CHECKING:
    from importlib.metadata import EntryPoint

PLUGIN_GROUP = "cdc.controllers"
CLOUD_MODES = ("override", "residual")


@dataclass(frozen=True)
class ControllerSpec:
    name: str
    edge: type  # the on-board controller class
    cloud: Callable[[], type] | None = None  # imports and returns the cloud class; None: no communication
    summary: str = ""
    # What a UL carries when the run does not say (RunConfig.ul_content None), and the radio
    # parameters the controller ships with (under the run's own ``radio``). Data in the table, not
    # read from the cloud class: validating a config never imports a cloud module (torch, numba).
    default_ul_content: str = "paper"
    radio_defaults: Mapping = field(default_factory=dict)
    # The cloud class's attributes that the launcher and the channel read ("mode", "allocates",
    # "reads_sender_hidden"), stated in the table so that those processes need not import the cloud
    # module (hybrid's pulls in torch: 2-3 s of CPU per process at the start of a service run). A
    # trait not stated is read from the class; tests/test_registry.py holds stated == the class's.
    cloud_traits: Mapping = field(default_factory=dict)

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

    def cloud_trait(self, name: str, default=None):
        """The cloud class's attribute ``name``: as the table states it, else read from the class."""
        if name in self.cloud_traits:
            return self.cloud_traits[name]
        return getattr(self.cloud_class(), name, default)

    @property
    def cloud_mode(self) -> str:
        """How an edge applies the DL: the cloud class's ``mode`` ("override" | "residual"), or
        "none" without a cloud side."""
        return "none" if self.cloud is None else self.cloud_trait("mode")

    @property
    def edge_ref(self) -> str:
        """What the edge process gets as ``--local`` (resolved by ``edge_agent/controllers.py``)."""
        return edge_ref(self.edge)

    @property
    def reads_sender_hidden(self) -> bool:
        """Under ``ul_content="intents"`` the UL carries the sender's own h_t only for a cloud
        class that reads it (its ``reads_sender_hidden``)."""
        return self.cloud is not None and bool(self.cloud_trait("reads_sender_hidden", False))

    @property
    def allocates_dl(self) -> bool:
        """The cloud side ranks the DL candidates itself (the channel then defers its DL grant)."""
        return self.cloud is not None and bool(self.cloud_trait("allocates", False))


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


def _plan_defaults(allocates: bool = True) -> dict:
    """What every hybrid-plan variant ships with: intent ULs and a DL budget that binds,
    C_DL = min(K_o, round(dl_share N)) (a fresh dict per spec: no spec shares another's)."""
    return {"default_ul_content": "intents", "radio_defaults": {"dl_budget": "binding"},
            "cloud_traits": _traits("override", allocates)}


def _traits(mode: str, allocates: bool = False) -> dict:
    """The cloud traits of a built-in controller (none of the project's reads the sender's h_t)."""
    return {"mode": mode, "allocates": allocates, "reads_sender_hidden": False}


def _hybrid_plan() -> type:
    from cloud_server.hybrid_plan import HybridPlan

    return HybridPlan


def _hybrid_plan_snr() -> type:
    from cloud_server.hybrid_plan import HybridPlanSnr

    return HybridPlanSnr


def _hybrid_plan_scatter() -> type:
    from cloud_server.hybrid_plan import HybridPlanScatter

    return HybridPlanScatter


def _hybrid_plan_resid() -> type:
    from cloud_server.hybrid_plan import HybridPlanResid

    return HybridPlanResid


def _hybrid_plan_noresid() -> type:
    from cloud_server.hybrid_plan import HybridPlanNoResid

    return HybridPlanNoResid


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
    ControllerSpec("astar-follow", AStarFollow, None,
                   "Follower's on-board planner alone: per-step re-planning with static (centrality) and dynamic "
                   "(agents seen) cell costs"),
    ControllerSpec("local-gru", LocalGru, None,
                   "on-board CNN-GRU policy (behaviour cloning, then actor-critic); NumPy inference"),
    ControllerSpec("local-gru-noil", LocalGruNoIL, None,
                   "the CNN-GRU trained by actor-critic from scratch (the paper's no-imitation ablation)"),
    ControllerSpec("local-follow", LocalFollow, None,
                   "on-board CNN-GRU reading astar-follow's plan as a fourth FOV channel (a learned follower); "
                   "NumPy inference"),
    ControllerSpec("stay", Stay, None,
                   "every robot stays, no computation: measures the emulator's own floor"),
    ControllerSpec("reserve-astar", LocalAStar, _reservation,
                   "cloud: shortest paths with a one-step reservation table for connected agents",
                   cloud_traits=_traits("override")),
    ControllerSpec("odrm-astar", LocalAStar, _odrm_astar,
                   "paper's communication-aware ODrM*+A* baseline (eq. 14)", cloud_traits=_traits("override")),
    ControllerSpec("pibt", LocalAStar, _pibt,
                   "cloud: priority inheritance with backtracking over connected agents", cloud_traits=_traits("override")),
    ControllerSpec("hybrid", LocalGru, _hybrid,
                   "the paper's method: local-gru on board, the cloud's residual Δℓ and event-aware DL allocation",
                   cloud_traits=_traits("residual", allocates=True)),
    ControllerSpec("hybrid-snr", LocalGru, _hybrid_snr,
                   "hybrid with the DL granted by SNR rank instead of the event-aware score (same checkpoint)",
                   cloud_traits=_traits("residual")),
    ControllerSpec("hybrid-noeem", LocalGru, _hybrid_noeem,
                   "ablation: the cloud residual without the event estimator and the belief (own checkpoint)",
                   cloud_traits=_traits("residual", allocates=True)),
    ControllerSpec("hybrid-plan", LocalGru, _hybrid_plan,
                   "local-gru on board; the cloud plans on its belief (PIBT, intents as moving obstacles) and "
                   "overrides the top C_DL disagreeing agents (intent ULs, binding DL budget)",
                   **_plan_defaults()),
    ControllerSpec("hybrid-plan-snr", LocalGru, _hybrid_plan_snr,
                   "hybrid-plan with the DL granted by SNR rank instead of the disagreement score",
                   **_plan_defaults(allocates=False)),
    ControllerSpec("hybrid-plan-scatter", LocalGru, _hybrid_plan_scatter,
                   "ablation of hybrid-plan's clustered DLs: every candidate ranked by its own disagreement alone",
                   **_plan_defaults()),
    ControllerSpec("hybrid-plan-resid", LocalGru, _hybrid_plan_resid,
                   "hybrid-plan with a learned residual on top of the plan (may keep, change or drop each planned "
                   "DL action; the action mask still applies)",
                   **_plan_defaults()),
    ControllerSpec("hybrid-plan-noresid", LocalGru, _hybrid_plan_noresid,
                   "ablation of hybrid-plan-resid: the planner alone (hybrid-plan's behaviour)",
                   **_plan_defaults()),
]


class PluginError(ConfigError):
    """A controller plugin that cannot be used: one line naming it and what is wrong."""


def _lacks(cls, interface) -> list[str]:
    """The members of protocol ``interface`` (attributes and methods) that class ``cls`` lacks."""
    names = [*getattr(interface, "__annotations__", {}), *vars(interface)]
    return [n for n in dict.fromkeys(names) if not n.startswith("_") and not hasattr(cls, n)]


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0]}" if text else type(e).__name__


def _checked_cloud(where: str, factory: Callable[[], type]) -> Callable[[], type]:
    """``factory`` with its result checked: a plugin's cloud class is imported only when wanted."""

    def cloud() -> type:
        try:
            cls = factory()
        except Exception as e:
            raise PluginError(f"{where}: its cloud class cannot be imported ({_first_line(e)})") from None
        if not isinstance(cls, type):
            raise PluginError(f"{where}: its cloud function must return a class, got {type(cls).__name__}")
        lacks = _lacks(cls, CloudController)
        if lacks:
            raise PluginError(f"{where}: cloud class {cls.__qualname__} lacks {', '.join(lacks)}")
        if cls.mode not in CLOUD_MODES:
            raise PluginError(f"{where}: cloud class {cls.__qualname__} has mode {cls.mode!r}, "
                              f"not one of {', '.join(CLOUD_MODES)}")
        return cls

    return cloud


def _probe_edge(where: str, cls: type) -> None:
    """One step of a plugin's edge class on a 4x4 map with 3 agents, so a constructor or a
    return that is wrong in every step (a wrong shape, actions instead of logits, NaN) is a
    :class:`PluginError` at validation (a 422 over REST), not a failed run. A return that goes
    wrong only later is still caught at run time (``ControllerError``, ``edge_agent/core.py``)."""
    from edge_agent.core import local_logits
    from services.mapf.controller import ControllerError
    from services.mapf.env import EnvConfig, LifelongEnv
    from services.mapf.maps import empty_map

    grid = empty_map(4, 4)
    env = LifelongEnv(grid, EnvConfig(agents=3, steps=2, seed=0, fov=3))
    try:
        edge = cls()
        edge.reset(grid, np.arange(3), env.cache, 0)
        local_logits(edge, env.observe())
    except ControllerError as e:
        raise PluginError(f"{where}: on a 4x4 test map, {str(e).split(': ', 1)[-1]}") from None
    except Exception as e:  # noqa: BLE001 - the constructor or reset of a plugin may raise anything
        raise PluginError(f"{where}: edge class {cls.__qualname__} fails on a 4x4 test map "
                          f"({_first_line(e)})") from None


def load_plugin(ep: EntryPoint) -> ControllerSpec:
    """The :class:`ControllerSpec` entry point ``ep`` names, checked (:class:`PluginError` if not)."""
    where = f"controller: plugin {ep.name!r} ({ep.value})"
    try:
        spec = ep.load()
    except Exception as e:
        raise PluginError(f"{where}: cannot be imported ({_first_line(e)})") from None
    if not isinstance(spec, ControllerSpec):
        raise PluginError(f"{where}: must name a ControllerSpec (services/runner/controllers.py), "
                          f"got {type(spec).__name__}")
    if spec.name != ep.name:
        raise PluginError(f"{where}: its ControllerSpec is named {spec.name!r}")
    if not isinstance(spec.edge, type):
        raise PluginError(f"{where}: its edge must be a class, got {type(spec.edge).__name__}")
    lacks = _lacks(spec.edge, EdgeController)
    if lacks:
        raise PluginError(f"{where}: edge class {spec.edge.__qualname__} lacks {', '.join(lacks)}")
    _probe_edge(where, spec.edge)
    if spec.cloud is None:
        return spec
    if not callable(spec.cloud):
        raise PluginError(f"{where}: its cloud must be a function returning the cloud class or None")
    return replace(spec, cloud=_checked_cloud(where, spec.cloud))


class Registry(Mapping):
    """The project's table, then the plugins of entry-point group ``group``, by name."""

    def __init__(self, builtin: list[ControllerSpec], group: str = PLUGIN_GROUP):
        self._builtin = {s.name: s for s in builtin}
        self._group = group
        self._entry_points: dict[str, EntryPoint] | None = None
        self._plugins: dict[str, ControllerSpec] = {}

    def builtin_names(self) -> list[str]:
        """The project's own controllers (reads no entry point)."""
        return list(self._builtin)

    def plugin_entry_points(self) -> dict[str, EntryPoint]:
        """The group's entry points by name, read once; imports none of them."""
        if self._entry_points is None:
            import importlib.metadata  # ~40 ms: only a name outside the project's table reads the entry points

            found: dict[str, EntryPoint] = {}
            for ep in importlib.metadata.entry_points(group=self._group):
                if ep.name in self._builtin:
                    raise PluginError(f"controller: plugin {ep.name!r} ({ep.value}): the name is a built-in "
                                      f"controller's")
                if ep.name in found and found[ep.name].value != ep.value:
                    raise PluginError(f"controller: plugin {ep.name!r}: registered twice "
                                      f"({found[ep.name].value}, {ep.value})")
                found[ep.name] = ep
            self._entry_points = found
        return self._entry_points

    def __getitem__(self, name: str) -> ControllerSpec:
        spec = self._builtin.get(name) or self._plugins.get(name)
        if spec is None:
            ep = self.plugin_entry_points()[name]  # KeyError: no such controller
            spec = self._plugins[name] = load_plugin(ep)
        return spec

    def __contains__(self, name) -> bool:
        return name in self._builtin or name in self.plugin_entry_points()

    def __iter__(self) -> Iterator[str]:
        yield from self._builtin
        yield from self.plugin_entry_points()

    def __len__(self) -> int:
        return len(self._builtin) + len(self.plugin_entry_points())


CONTROLLERS = Registry(_ALL)
