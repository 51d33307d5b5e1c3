"""One experiment's configuration: the same field names as the ``cdc run`` flags and the REST API.

A config is resolved (defaults filled in) and validated once; the resolved form is what a run
records and what its seed reproduces.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from cloud_server.odrm_astar import DEFAULT_EXPANSIONS, check_budget
from services.mapf.grid import ConfigError

MODES = ("batch", "service")
CHANNELS = ("fbl", "ideal")
DEFAULT_MAP = "gen:random:32x32:0.2:seed=1"


@dataclass
class RunConfig:
    map: str = DEFAULT_MAP
    agents: int = 64
    steps: int = 128
    seed: int = 0
    controller: str = "local-astar"
    # The on-board controller: an edge-only registry name (e.g. "local-gru") run on every robot
    # under the controller's cloud side; None = the controller's own edge controller.
    local: str | None = None
    mode: str = "batch"
    scen: str | None = None
    maps_dir: str | None = None
    fov: int = 7
    eps_stay: float = 0.05
    eps_side: float = 0.05
    eps_back: float = 0.0
    # Channel / MAC (used by controllers that talk to the cloud).
    scheduler: str = "topk-snr"
    rch: float = 1.0
    channel: str = "fbl"
    radio: dict[str, Any] = field(default_factory=dict)  # RadioConfig overrides by field name
    # What a UL carries: "paper" (sender + FOV peers' positions and int8 hidden states; the default,
    # paper-literal), "intents" (positions and pre-sampled 3-bit local intents, the sender's own
    # hidden state only for a cloud controller that reads it), "positions" (positions only);
    # None: the controller's own default (``intents`` for hybrid-plan, ``paper`` for every other).
    ul_content: str | None = None
    # Cloud controller knobs.
    tau_ms: float = 20.0  # a cloud planner's wall-clock budget per step (odrm-astar: with odrm_budget "wall")
    # odrm-astar's search budget per step: "expansions" (odrm_expansions ODrM* expansions: the same
    # plan on any machine under any load; the default) or "wall" (tau_ms of wall-clock time).
    odrm_budget: str = "expansions"
    odrm_expansions: int = DEFAULT_EXPANSIONS
    # Service mode.
    tpkt: float = 0.1
    lockstep: bool = False
    edge_processes: int = 1
    # Service mode: the emulated clock runs K x slower than wall time, deadlines decided on CPU-time
    # accounting (docs/scale.md "Time dilation"); "auto": K from the scale model and this host;
    # None: no emulated clock (deadlines on wall time).
    time_dilation: float | str | None = None
    # Service mode, with time_dilation: whether K may change from step to step (the world's
    # DilationGovernor, docs/scale.md "Adaptive dilation"): it rises from the K given or picked
    # when the host's fan-out outgrows its wall windows and falls back when calm. None: on for
    # "auto", off for a number K.
    adaptive_dilation: bool | None = None
    # Output.
    record: str | None = None
    # Service mode: also record every raw bus message as /bus/<key> (off: /world/*, /mac/*, /faults only;
    # the raw bus doubles the router's deliveries per step, see services/runner/recording.py BusRecorder).
    record_bus: bool = False

    @property
    def edge_controller(self) -> str:
        """The registry name whose edge controller runs on the robots (``local`` or the controller's)."""
        return self.local if self.local is not None else self.controller

    @property
    def eps(self) -> tuple[float, float, float]:
        return (float(self.eps_stay), float(self.eps_side), float(self.eps_back))

    def validate(self) -> "RunConfig":
        from services.runner.controllers import CONTROLLERS

        if not isinstance(self.agents, int) or isinstance(self.agents, bool) or self.agents <= 0:
            raise ConfigError(f"agents: must be a positive integer, got {self.agents}")
        if not isinstance(self.steps, int) or isinstance(self.steps, bool) or self.steps < 0:
            raise ConfigError(f"steps: must be a non-negative integer, got {self.steps}")
        if not isinstance(self.record_bus, bool):
            raise ConfigError(f"record_bus: must be true or false, got {self.record_bus!r}")
        if self.mode not in MODES:
            raise ConfigError(f"mode: must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.controller not in CONTROLLERS:
            raise ConfigError(f"controller: unknown {self.controller!r} (known: {', '.join(sorted(CONTROLLERS))})")
        CONTROLLERS[self.controller]  # a plugin is imported and checked here: a broken one fails validation
        if self.local is not None:
            if not isinstance(self.local, str) or self.local not in CONTROLLERS \
                    or CONTROLLERS[self.local].cloud is not None:
                onboard = sorted(name for name, spec in CONTROLLERS.items() if spec.cloud is None)
                raise ConfigError(f"local: unknown on-board controller {self.local!r} (known: {', '.join(onboard)})")
        from channel_emulator.schedulers import SCHEDULERS
        from services.radio.config import RadioConfig

        if self.scheduler not in SCHEDULERS:
            raise ConfigError(f"scheduler: unknown {self.scheduler!r} (known: {', '.join(SCHEDULERS)})")
        if not isinstance(self.radio, dict):
            raise ConfigError("radio: must be an object of radio parameters")
        unknown = sorted(set(self.radio) - set(RadioConfig.__dataclass_fields__))
        if unknown:
            raise ConfigError(f"radio.{unknown[0]}: unknown radio parameter")
        shipped = CONTROLLERS[self.controller].radio_defaults
        if shipped:  # the controller's own radio defaults (hybrid-plan: a binding DL budget), under the run's
            self.radio = {**shipped, **self.radio}
        if self.radio.get("blocklength") == "tpkt" and "t_pkt_s" not in self.radio:
            # the paper-literal n = eta * B_RB * T_pkt counts this run's control step
            self.radio = {**self.radio, "t_pkt_s": float(self.tpkt)}
        from services.radio.messages import UL_CONTENTS

        if self.ul_content is None and self.controller in CONTROLLERS:
            self.ul_content = CONTROLLERS[self.controller].default_ul_content

        if self.ul_content not in UL_CONTENTS:
            raise ConfigError(f"ul_content: must be one of {', '.join(UL_CONTENTS)}, got {self.ul_content!r}")
        if "ul_content" in self.radio:
            raise ConfigError("radio.ul_content: set by the run's ul_content (--ul-content), not a radio override")
        try:
            radio = RadioConfig(**self.radio)
        except TypeError as e:  # e.g. a list where a number belongs
            raise ConfigError(f"radio: {e}") from None
        if not (0.0 <= float(self.rch) <= 1.0) or self.rch != self.rch:
            raise ConfigError(f"rch: must be in [0, 1], got {self.rch}")
        if radio.c_dl is not None and radio.c_dl > self._c_ul(radio):
            raise ConfigError(f"radio.c_dl: DL budget {radio.c_dl} RBs exceeds the RB budget "
                              f"C_UL = {self._c_ul(radio)}")
        if self.channel not in CHANNELS:
            raise ConfigError(f"channel: must be one of {', '.join(CHANNELS)}, got {self.channel!r}")
        if not (0.0 <= float(self.rch) <= 1.0) or self.rch != self.rch:
            raise ConfigError(f"rch: must be in [0, 1], got {self.rch}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"seed: must be a non-negative integer, got {self.seed}")
        if self.tpkt <= 0 or self.tpkt != self.tpkt:
            raise ConfigError(f"tpkt: must be a positive number of seconds, got {self.tpkt}")
        self.time_dilation = check_time_dilation(self.time_dilation)
        if self.adaptive_dilation is not None and not isinstance(self.adaptive_dilation, bool):
            raise ConfigError(f"adaptive_dilation: must be true, false or null, got {self.adaptive_dilation!r}")
        if self.adaptive_dilation and self.time_dilation is None:
            raise ConfigError("adaptive_dilation: needs time_dilation (a K to start from, or 'auto')")
        if self.tau_ms <= 0:
            raise ConfigError(f"tau_ms: must be positive, got {self.tau_ms}")
        try:
            check_budget(self.odrm_budget, self.odrm_expansions)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        if self.edge_processes < 1:
            raise ConfigError(f"edge_processes: must be >= 1, got {self.edge_processes}")
        if self.edge_processes > self.agents:
            raise ConfigError(f"edge_processes: {self.edge_processes} processes for {self.agents} agents")
        return self

    @property
    def dilation(self) -> float | None:
        """K as a number (None: no dilation); "auto" must have been resolved by the launcher."""
        if self.time_dilation is None:
            return None
        if self.time_dilation == "auto":
            raise ConfigError("time_dilation: 'auto' is resolved by the service launcher")
        return float(self.time_dilation)

    @property
    def adapts_dilation(self) -> bool:
        """Whether the world adapts K from step to step (``adaptive_dilation``, None: "auto")."""
        if self.time_dilation is None or self.lockstep:
            return False
        if self.adaptive_dilation is None:
            return self.time_dilation == "auto"
        return bool(self.adaptive_dilation)

    def _c_ul(self, radio) -> int:
        """C_UL, the RB budget a DL budget may not exceed (K_o unless radio.c_ul sets it); an agent
        count the radio refuses is named by the checks that own it, so it never bounds here."""
        if radio.c_ul is not None:
            return int(radio.c_ul)
        return int(round(float(self.rch) * self.agents))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RunConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigError(f"{unknown[0]}: unknown config field")
        return cls(**d)


MAX_DILATION = 1000.0  # a 100 ms step then lasts 100 s of wall time


def check_time_dilation(value: Any) -> float | str | None:
    """``time_dilation`` as given (a flag's text, a JSON number or "auto"): a positive finite
    number, "auto" or None; anything else is a one-line error naming the field."""
    if value is None:
        return None
    if isinstance(value, str) and value.strip().lower() == "auto":
        return "auto"
    bad = ConfigError(f"time_dilation: must be a positive number (at most {MAX_DILATION:g}) or 'auto', got {value!r}")
    if isinstance(value, bool):
        raise bad
    try:
        k = float(value)
    except (TypeError, ValueError):
        raise bad from None
    if not (0 < k <= MAX_DILATION):
        raise bad
    return k
