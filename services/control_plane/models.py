"""Request and response models at the REST edge (pydantic 2, ``extra="forbid"``).

The experiment config model is generated from :class:`services.runner.config.RunConfig`, so its
field names are exactly the ``cdc run`` flag names (``--edge-processes`` -> ``edge_processes``);
fields that name files on the server (``maps_dir``, ``record``) are not accepted over REST: the
control plane sets them itself. Bounds here are the cheap, static checks; the rest (the map
exists, the agents fit on it, ...) is :mod:`services.control_plane.configs`.
"""
from __future__ import annotations

import dataclasses
import math
import typing
from typing import Annotated, Any, Literal, Optional

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StringConstraints, create_model, field_validator

from services.runner.config import RunConfig

# RunConfig fields the REST API does not take (server-side paths).
SERVER_ONLY = ("maps_dir", "record")
# A file *name* (no directory part, no leading dot, so never "." / ".." / a hidden file). File names
# get ".map" / ".scen" appended and must stay below the file system's 255-byte limit.
NAME_PATTERN = r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*$"
NAME_MAX = 128
# A map is a name from the maps directories or a generator spec (gen:random:32x32:0.2:seed=1).
MAP_PATTERN = r"^(gen:[A-Za-z0-9_.:=\-]+|[A-Za-z0-9_][A-Za-z0-9_.\-]*)$"
# Registry keys (controllers, schedulers) and radio parameter names.
KEY_PATTERN = r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*$"
# One-line hints for a value that does not match its pattern (the app's 422 handler uses them).
PATTERN_HINTS = {
    "map": "give a map name from the maps directory (letters, digits, _ . -) or a gen: spec, not a path",
    "scen": "give a .scen file name from the maps directory (letters, digits, _ . -), not a path",
    "controller": "a controller name (letters, digits, _ . -)",
    "local": "an on-board controller name (letters, digits, _ . -)",
    "scheduler": "a scheduler name (letters, digits, _ . -)",
    "radio": "a radio parameter name (letters, digits, _)",
    "grid": "a config field name (letters, digits, _)",
    "base": "a config field name (letters, digits, _)",
}


def _number(v: Any) -> bool:
    return (isinstance(v, int) and -(2**53) <= v <= 2**53) or (isinstance(v, float) and math.isfinite(v))


def _radio_value(v: Any) -> Any:
    """A radio override is a scalar, or a (row, col) pair for the access point; RadioConfig checks the rest."""
    ok = (v is None or _number(v) or (isinstance(v, str) and len(v) <= 64 and v.isprintable())
          or (isinstance(v, list) and len(v) <= 2 and all(_number(x) and not isinstance(x, bool) for x in v)))
    if not ok:
        raise ValueError("must be a number, true/false, a name of at most 64 characters, a [row, col] pair or null")
    return v


def _time_dilation(v: Any) -> Any:
    """K > 0, "auto" or null (RunConfig's own check, as a pydantic error naming the field)."""
    from services.mapf.grid import ConfigError
    from services.runner.config import check_time_dilation

    if isinstance(v, str) and v != "auto":
        raise ValueError(f"must be a positive number or 'auto', got {v[:32]!r}")
    try:
        return check_time_dilation(v)
    except ConfigError as e:
        raise ValueError(str(e).split(": ", 1)[1][:200]) from None


RadioKey = Annotated[str, StringConstraints(min_length=1, max_length=64, pattern=r"^[a-z_][a-z0-9_]*$")]
RadioValue = Annotated[Any, AfterValidator(_radio_value)]
FieldKey = Annotated[str, StringConstraints(min_length=1, max_length=64, pattern=r"^[a-z_][a-z0-9_]*$")]

MAX_SEED = 2**63 - 1

# Static constraints per field (anything else gets its dataclass type and default).
_CONSTRAINTS: dict[str, tuple[Any, dict]] = {
    "map": (str, dict(min_length=1, max_length=NAME_MAX, pattern=MAP_PATTERN, description="a map name from the maps directory "
                                                                   "(e.g. random-32-32-20) or a gen: spec "
                                                                   "(e.g. gen:random:32x32:0.2:seed=1)")),
    "agents": (int, dict(ge=1, le=100_000, description="number of agents N (at most the map's usable free cells)")),
    "steps": (int, dict(ge=0, le=1_000_000, description="horizon H")),
    "seed": (int, dict(ge=0, le=MAX_SEED)),
    "controller": (str, dict(min_length=1, max_length=64, pattern=KEY_PATTERN)),
    "local": (Optional[str], dict(min_length=1, max_length=64, pattern=KEY_PATTERN,
                                  description="the on-board controller under the controller's cloud side "
                                              "(e.g. local-gru); null: the controller's own")),
    "mode": (Literal["batch", "service"], {}),
    "scen": (Optional[str], dict(min_length=1, max_length=NAME_MAX, pattern=NAME_PATTERN,
                                  description="a .scen file name in the maps directory")),
    "fov": (int, dict(ge=1, le=63)),
    "eps_stay": (float, dict(ge=0.0, le=1.0, allow_inf_nan=False)),
    "eps_side": (float, dict(ge=0.0, le=1.0, allow_inf_nan=False)),
    "eps_back": (float, dict(ge=0.0, le=1.0, allow_inf_nan=False)),
    "scheduler": (str, dict(min_length=1, max_length=64, pattern=KEY_PATTERN)),
    "rch": (float, dict(ge=0.0, le=1.0, allow_inf_nan=False, description="channel ratio r_ch = K_o / N")),
    "channel": (Literal["fbl", "ideal"], {}),
    "radio": (dict[RadioKey, RadioValue], dict(max_length=64, description="radio parameter overrides by RadioConfig field name "
                                                             "(docs/radio.md), e.g. {\"f0_ghz\": 3.5, \"ap\": [16, 16]}")),
    "ul_content": (Optional[Literal["paper", "intents", "positions"]],
                   dict(description="what a UL carries (docs/radio.md); null: the controller's default "
                                    "(intents for hybrid-plan, paper for every other)")),
    "tau_ms": (float, dict(gt=0.0, le=60_000.0, allow_inf_nan=False)),
    "odrm_budget": (Literal["expansions", "wall"], dict(description="odrm-astar's budget per step: odrm_expansions "
                                                                    "ODrM* expansions, or tau_ms of wall-clock time")),
    "odrm_expansions": (int, dict(ge=1, le=10**9, description="odrm-astar's expansion budget per step")),
    "tpkt": (float, dict(gt=0.0, le=60.0, allow_inf_nan=False)),
    "lockstep": (bool, {}),
    "edge_processes": (int, dict(ge=1, le=1024)),
    "time_dilation": (Annotated[Any, AfterValidator(_time_dilation)],
                      dict(description="service mode: the emulated clock runs K x slower than wall time (a "
                                       "positive number), \"auto\" (K from the scale model and the host) or "
                                       "null (no dilation); docs/scale.md")),
}


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


def _config_model() -> type[BaseModel]:
    hints = typing.get_type_hints(RunConfig)
    fields: dict[str, Any] = {}
    for f in dataclasses.fields(RunConfig):
        if f.name in SERVER_ONLY:
            continue
        typ, kw = _CONSTRAINTS.get(f.name, (hints[f.name], {}))
        if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            fields[f.name] = (typ, Field(default_factory=f.default_factory, **kw))
        else:
            fields[f.name] = (typ, Field(default=f.default, **kw))
    return create_model("ExperimentConfig", __base__=_Strict, __doc__="One experiment's config (the cdc run flags).",
                        **fields)


ExperimentConfig = _config_model()
CONFIG_FIELDS = tuple(ExperimentConfig.model_fields)

Status = Literal["queued", "running", "completed", "failed", "stopped", "interrupted"]


class ErrorItem(BaseModel):
    field: str
    message: str


class ErrorOut(BaseModel):
    detail: str = Field(description="one line; a validation error starts with the field name")
    field: Optional[str] = None
    errors: list[ErrorItem] = []


class Progress(BaseModel):
    t: int
    steps: int
    fraction: float


class ExperimentOut(BaseModel):
    id: str
    status: Status
    sweep_id: Optional[str] = None
    cell: Optional[int] = None
    created_at: float
    started_at: Optional[float] = None
    finished_at: Optional[float] = None
    updated_at: Optional[float] = None
    progress: Progress
    tnct: int
    stop_requested: bool
    error: Optional[str] = None
    pid: Optional[int] = None
    config: dict[str, Any]
    warnings: list[str] = Field(default=[], description="on submit: what the scale model predicts for this host "
                                                        "(e.g. overload of a service run)")


class ExperimentList(BaseModel):
    items: list[ExperimentOut]
    total: int
    limit: int
    offset: int


class SweepIn(_Strict):
    name: Optional[str] = Field(default=None, max_length=200)
    grid: dict[FieldKey, Annotated[list[Any], Field(max_length=1000)]] = Field(max_length=32, description="config field -> list of values; the cells are the cartesian "
                                                   "product, e.g. {\"map\": [...], \"agents\": [16, 32], "
                                                   "\"rch\": [0, 0.5, 1], \"controller\": [...], \"seed\": [0, 1]}")
    base: dict[FieldKey, Any] = Field(default_factory=dict, max_length=64,
                                      description="config fields shared by every cell")

    @field_validator("name")
    @classmethod
    def _no_nul(cls, v: Optional[str]) -> Optional[str]:
        if v is not None and "\x00" in v:  # the store keeps it as text, and PostgreSQL text cannot hold NUL
            raise ValueError("must not contain NUL characters")
        if v is not None and any(ord(ch) < 32 or 0xD800 <= ord(ch) <= 0xDFFF or ord(ch) == 0x7F for ch in v):
            raise ValueError("must not contain control characters or lone surrogates")
        return v


class SweepCellOut(BaseModel):
    key: dict[str, Any] = Field(description="this cell's values of the grid axes (seed excluded)")
    params: dict[str, Any] = Field(description="map, agents, controller, rch, mode, steps of the cell")
    n: int
    n_total: int
    tnct_mean: Optional[float] = None
    tnct_std: Optional[float] = None
    ci95: Optional[list[float]] = None
    experiments: list[str]
    statuses: dict[str, int]


class SweepOut(BaseModel):
    id: str
    name: Optional[str] = None
    status: str
    created_at: float
    n_experiments: int
    counts: dict[str, int]
    axes: list[str]
    spec: dict[str, Any]
    cells: list[SweepCellOut]


class SweepList(BaseModel):
    items: list[SweepOut]
    total: int
    limit: int
    offset: int


class StopOut(BaseModel):
    id: str
    status: str
    detail: str
