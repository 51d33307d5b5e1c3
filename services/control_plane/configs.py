"""Semantic validation of an experiment config arriving over REST, and sweep expansion.

Every problem raises :class:`FieldError`, whose message starts with the field name; the app turns
it into ``422``. Over REST a map is a *name* looked up in the maps directories or a ``gen:`` spec,
never a path, and its size is bounded before anything is generated.
"""
from __future__ import annotations

import importlib.util
import itertools
import math
import re
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from services.mapf.env import ConfigError, EnvConfig
from services.mapf.grid import Grid, MapError
from services.mapf.maps import is_map_name, maps_search_path, resolve_map
from services.runner.config import RunConfig

from .models import CONFIG_FIELDS, SERVER_ONLY, ExperimentConfig
from .settings import Settings

_FIELD = re.compile(r"^([A-Za-z_][A-Za-z0-9_.\[\]]*):")


class FieldError(ValueError):
    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message if message.startswith(field) else f"{field}: {message}"
        super().__init__(self.message)


def field_of(message: str, default: str = "config") -> str:
    m = _FIELD.match(message)
    return m.group(1) if m else default


def service_mode_available() -> bool:
    try:
        return importlib.util.find_spec("services.runner.service") is not None
    except (ImportError, ValueError):
        return False


class MapCache:
    """Resolved grids by spec (validating many sweep cells resolves each map once)."""

    def __init__(self, maps_dir: str | None, max_cells: int, size: int = 32):
        self.maps_dir = maps_dir
        self.max_cells = max_cells
        self.size = size
        self._lock = threading.Lock()
        self._grids: OrderedDict[str, Grid] = OrderedDict()

    def get(self, spec: str) -> Grid:
        with self._lock:
            g = self._grids.get(spec)
            if g is not None:
                self._grids.move_to_end(spec)
                return g
        if spec.startswith("gen:"):
            parts = spec.split(":")
            m = re.match(r"^(\d{1,7})x(\d{1,7})$", parts[2]) if len(parts) > 2 else None
            if m and int(m.group(1)) * int(m.group(2)) > self.max_cells:
                raise MapError(f"map {spec!r}: {int(m.group(1)) * int(m.group(2))} cells exceed this control "
                               f"plane's limit of {self.max_cells}")
        elif not is_map_name(spec):
            raise MapError(f"map {spec!r}: give a map name from the maps directory or a gen: spec, not a path")
        try:
            g = resolve_map(spec, self.maps_dir, allow_paths=False)
        except OSError as e:  # e.g. a name too long for the file system, or a directory named x.map
            raise MapError(f"map {spec[:64]!r}: cannot be read ({e.strerror or type(e).__name__})") from None
        if g.size > self.max_cells:
            raise MapError(f"map {spec!r}: {g.height}x{g.width} = {g.size} cells exceed this control plane's "
                           f"limit of {self.max_cells}")
        with self._lock:
            self._grids[spec] = g
            while len(self._grids) > self.size:
                self._grids.popitem(last=False)
        return g


def find_scen(name: str, maps_dir: str | None) -> Path:
    if not is_map_name(name):
        raise FieldError("scen", f"scen {name!r}: give a .scen file name from the maps directory, not a path")
    fname = name if name.endswith(".scen") else name + ".scen"
    for d in maps_search_path(maps_dir):
        p = d / fname
        try:
            if p.is_file():
                return p.resolve()
        except OSError as e:  # a name too long for the file system, a loop of links, ...
            raise FieldError("scen", f"scen {name[:64]!r}: cannot be read ({e.strerror or type(e).__name__})") \
                from None
    raise FieldError("scen", f"scen {name!r}: not found in the maps directories")


class ConfigValidator:
    def __init__(self, settings: Settings):
        self.settings = settings
        self.maps = MapCache(settings.maps_dir, settings.max_map_cells)

    def model(self, body: Any, prefix: str = "") -> dict:
        """Pydantic validation of a plain dict (used for sweep cells)."""
        try:
            return ExperimentConfig.model_validate(body).model_dump()
        except ValidationError as e:
            err = e.errors()[0]
            loc = ".".join(str(x) for x in err["loc"]) or "config"
            raise FieldError(prefix + loc, f"{prefix}{loc}: {err['msg']}") from None

    def semantic(self, d: dict) -> dict:
        """Checks that need the code base or the map; returns the config to store."""
        d = {k: v for k, v in d.items() if k not in SERVER_ONLY}
        from services.radio.config import RadioConfigError

        try:
            cfg = RunConfig.from_dict(d)
            cfg.validate()
        except (ConfigError, TypeError) as e:
            raise FieldError(field_of(str(e)), str(e)) from None
        except RadioConfigError as e:  # RunConfig.validate builds the RadioConfig: "f0_ghz: ..." -> radio.f0_ghz
            msg = f"radio.{e}"
            raise FieldError(field_of(msg, "radio"), msg) from None
        if cfg.steps > self.settings.max_steps:
            raise FieldError("steps", f"steps: at most {self.settings.max_steps}, got {cfg.steps}")
        if cfg.mode == "service" and not service_mode_available():
            raise FieldError("mode", "mode: service mode is not available in this installation")
        try:
            grid = self.maps.get(cfg.map)
        except MapError as e:
            msg = str(e)
            raise FieldError("map", msg if msg.startswith("map") else f"map: {msg}") from None
        try:
            EnvConfig(agents=cfg.agents, steps=cfg.steps, seed=cfg.seed, fov=cfg.fov, eps=cfg.eps).validate(grid)
        except ConfigError as e:
            raise FieldError(field_of(str(e)), str(e)) from None
        if cfg.scen is not None:
            from services.mapf.movingai import read_scen

            path = find_scen(cfg.scen, self.settings.maps_dir)
            try:
                read_scen(path, grid)
            except (OSError, UnicodeDecodeError) as e:
                raise FieldError("scen", f"scen {cfg.scen!r}: cannot be read ({type(e).__name__})") from None
            except (MapError, ValueError) as e:
                raise FieldError("scen", f"scen {cfg.scen!r}: {str(e).split(': ', 1)[-1]}") from None
        self._check_radio(cfg.radio, grid)
        out = cfg.to_dict()
        for k in SERVER_ONLY:
            out.pop(k, None)
        return out

    def _check_radio(self, radio: dict, grid: Grid) -> None:
        from services.radio.config import RadioConfig

        try:
            rc = RadioConfig.from_dict(radio)
            rc.resolve_ap(grid.obstacles)
        except (ValueError, TypeError) as e:
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            f = field_of(msg, "")
            if f:
                raise FieldError(f"radio.{f}", f"radio.{f}: {msg.split(': ', 1)[-1]}") from None
            raise FieldError("radio", f"radio: {msg}") from None

    def experiment(self, body: dict) -> dict:
        return self.semantic(body)

    def sweep(self, grid: dict[str, list], base: dict) -> tuple[list[str], list[dict]]:
        """Expand a sweep grid into validated cell configs (axes in the given order)."""
        if not grid:
            raise FieldError("grid", "grid: needs at least one axis, e.g. {\"rch\": [0.25, 0.5]}")
        for k, vals in grid.items():
            if k not in CONFIG_FIELDS:
                raise FieldError(f"grid.{k}", f"grid.{k}: unknown config field")
            if k in base:
                raise FieldError(f"grid.{k}", f"grid.{k}: also given in base")
            if not vals:
                raise FieldError(f"grid.{k}", f"grid.{k}: needs at least one value")
        n = math.prod(len(v) for v in grid.values())
        if n > self.settings.max_sweep_cells:
            raise FieldError("grid", f"grid: {n} cells exceed the limit of {self.settings.max_sweep_cells}")
        base_d = self.model(base, "base.")
        axes = list(grid)
        cells = []
        for combo in itertools.product(*(grid[a] for a in axes)):
            d = dict(base_d)
            d.update(zip(axes, combo))
            where = ", ".join(f"{a}={v!r}" for a, v in zip(axes, combo))
            try:
                d = self.model(d)
                cells.append(self.semantic(d))
            except FieldError as e:
                top = e.field.split(".")[0]
                f = e.field if top in ("grid", "base") else (f"grid.{e.field}" if top in axes else f"base.{e.field}")
                raise FieldError(f, f"{f}: {e.message.split(': ', 1)[-1]} (cell {where})") from None
        return axes, cells
