"""Seeded map generators and map-spec resolution.

A map is named by one of:
- a path to a ``.map`` file;
- a MovingAI name (``random-32-32-20`` or ``random-32-32-20.map``) looked up, in order, in
  ``--maps-dir``, the directories in ``$CDC_MAPS_DIR`` (``os.pathsep``-separated) and ``./maps``;
- a generator spec: ``gen:random:HxW:DENSITY[:seed=S]``, ``gen:maze:HxW[:CORRIDOR][:seed=S]``,
  ``gen:empty:HxW``.

A name that resolves to nothing is an error; it is never replaced by a generated map.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from . import rng as streams
from .grid import Grid, MapError
from .movingai import read_map

MAX_GEN_SIDE = 1024


def random_map(height: int, width: int, density: float, seed: int = 0) -> Grid:
    """Each cell an obstacle with probability ``density`` (seeded)."""
    rng = np.random.default_rng([seed, streams.MAP_RANDOM])
    obs = rng.random((height, width)) < density
    return Grid(obs, name=f"gen:random:{height}x{width}:{density:g}:seed={seed}")


def maze_map(height: int, width: int, corridor: int = 1, seed: int = 0) -> Grid:
    """A perfect maze (randomized depth-first search) with corridors and walls ``corridor`` cells wide."""
    rng = np.random.default_rng([seed, streams.MAP_MAZE])
    step = 2 * corridor
    ch = max(1, (height + corridor) // step)
    cw = max(1, (width + corridor) // step)
    obs = np.ones((height, width), dtype=bool)

    def carve(r0: int, c0: int, r1: int, c1: int) -> None:
        obs[max(r0, 0):min(r1, height), max(c0, 0):min(c1, width)] = False

    seen = np.zeros((ch, cw), dtype=bool)
    stack = [(0, 0)]
    seen[0, 0] = True
    carve(0, 0, corridor, corridor)
    while stack:
        r, c = stack[-1]
        nbrs = [(r + dr, c + dc) for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1))
                if 0 <= r + dr < ch and 0 <= c + dc < cw and not seen[r + dr, c + dc]]
        if not nbrs:
            stack.pop()
            continue
        nr, nc = nbrs[rng.integers(len(nbrs))]
        seen[nr, nc] = True
        carve(min(r, nr) * step, min(c, nc) * step, max(r, nr) * step + corridor, max(c, nc) * step + corridor)
        stack.append((nr, nc))
    return Grid(obs, name=f"gen:maze:{height}x{width}:{corridor}:seed={seed}")


def empty_map(height: int, width: int) -> Grid:
    return Grid(np.zeros((height, width), dtype=bool), name=f"gen:empty:{height}x{width}")


_SIZE = re.compile(r"^(\d+)x(\d+)$")


def parse_generator(spec: str) -> Grid:
    parts = spec.split(":")
    if len(parts) < 3:
        raise MapError(f"map {spec!r}: a generator spec is gen:KIND:HxW[:...], e.g. gen:random:64x64:0.2:seed=3")
    kind, size, rest = parts[1], parts[2], parts[3:]
    m = _SIZE.match(size)
    if not m:
        raise MapError(f"map {spec!r}: size must be HxW, e.g. 64x64, got {size!r}")
    h, w = int(m.group(1)), int(m.group(2))
    if not (1 <= h <= MAX_GEN_SIDE and 1 <= w <= MAX_GEN_SIDE):
        raise MapError(f"map {spec!r}: each side must be in 1..{MAX_GEN_SIDE}")
    seed = 0
    positional = []
    for p in rest:
        if p.startswith("seed="):
            try:
                seed = int(p[5:])
            except ValueError:
                raise MapError(f"map {spec!r}: seed must be an integer, got {p[5:]!r}") from None
        else:
            positional.append(p)
    try:
        if kind == "random":
            if len(positional) != 1:
                raise MapError(f"map {spec!r}: gen:random needs a density, e.g. gen:random:64x64:0.2")
            density = float(positional[0])
            if not 0.0 <= density < 1.0:
                raise MapError(f"map {spec!r}: density must be in [0, 1), got {density}")
            return random_map(h, w, density, seed)
        if kind == "maze":
            corridor = int(positional[0]) if positional else 1
            if corridor < 1 or len(positional) > 1:
                raise MapError(f"map {spec!r}: gen:maze takes one corridor width >= 1")
            return maze_map(h, w, corridor, seed)
        if kind == "empty":
            if positional:
                raise MapError(f"map {spec!r}: gen:empty takes only a size")
            return empty_map(h, w)
    except ValueError as e:
        if isinstance(e, MapError):
            raise
        raise MapError(f"map {spec!r}: bad generator parameter ({e})") from None
    raise MapError(f"map {spec!r}: unknown generator {kind!r} (random, maze, empty)")


SHARED_MAPS = Path(__file__).resolve().parents[2].parent / "shared" / "maps"


def shared_maps_dir() -> Path | None:
    """The benchmark maps of the project's data: ``shared/maps`` beside the repository checkout
    (``../shared/maps`` from its root), or None when absent. The one place that knows this layout
    (benchmarks and tests default to it); :func:`resolve_map` searches it only when it is passed
    as ``maps_dir`` or listed in ``$CDC_MAPS_DIR``."""
    return SHARED_MAPS if SHARED_MAPS.is_dir() else None


def maps_search_path(maps_dir: str | os.PathLike | None = None) -> list[Path]:
    dirs: list[Path] = []
    if maps_dir:
        dirs.append(Path(maps_dir))
    env = os.environ.get("CDC_MAPS_DIR", "")
    dirs.extend(Path(d) for d in env.split(os.pathsep) if d)
    dirs.append(Path("maps"))
    return dirs


_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")


def is_map_name(spec: str) -> bool:
    """A bare name (no directory part): what REST accepts besides generator specs."""
    return bool(_NAME.match(spec)) and spec not in (".", "..")


def resolve_map(spec: str, maps_dir: str | os.PathLike | None = None, allow_paths: bool = True) -> Grid:
    """Resolve a map spec (see module doc). ``allow_paths=False`` admits only names and generator specs."""
    if not spec:
        raise MapError("map: empty map name")
    if spec.startswith("gen:"):
        return parse_generator(spec)
    if is_map_name(spec):
        fname = spec if spec.endswith(".map") else spec + ".map"
        for d in maps_search_path(maps_dir):
            p = d / fname
            if p.is_file():
                return read_map(p)
        if not allow_paths:
            raise MapError(f"map {spec!r}: not found in the maps directories "
                           f"({', '.join(str(d) for d in maps_search_path(maps_dir))})")
    if not allow_paths:
        raise MapError(f"map {spec!r}: give a map name or a gen: spec, not a path")
    p = Path(spec)
    if p.is_file():
        return read_map(p)
    searched = ", ".join(str(d) for d in maps_search_path(maps_dir))
    raise MapError(f"map {spec!r}: no such file, and no {spec if spec.endswith('.map') else spec + '.map'} in {searched}")
