"""MovingAI ``.map`` / ``.scen`` I/O (https://movingai.com/benchmarks/formats.html).

Obstacles are ``@ O T W``; free cells are ``. G S``. Every error names the file and line.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .grid import Grid, MapError

OBSTACLE_CHARS = frozenset("@OTW")
FREE_CHARS = frozenset(".GS")


def parse_map(text: str, source: str = "<map>") -> Grid:
    lines = text.splitlines()
    header: dict[str, str] = {}
    i = 0
    while i < len(lines):
        raw = lines[i].strip()
        i += 1
        if not raw:
            continue
        if raw.lower() == "map":
            break
        parts = raw.split()
        if len(parts) != 2:
            raise MapError(f"{source}:{i}: expected a header line 'key value' or 'map', got {raw[:40]!r}")
        header[parts[0].lower()] = parts[1]
    else:
        raise MapError(f"{source}: no 'map' line: not a MovingAI map file")
    for key in ("height", "width"):
        if key not in header:
            raise MapError(f"{source}: header has no '{key}' line")
        if not header[key].isdigit() or int(header[key]) < 1:
            raise MapError(f"{source}: header '{key}' must be a positive integer, got {header[key]!r}")
    h, w = int(header["height"]), int(header["width"])
    body = [ln.rstrip("\r\n") for ln in lines[i:]]
    while body and not body[-1].strip():
        body.pop()
    if len(body) != h:
        raise MapError(f"{source}: header says height {h} but the map has {len(body)} rows")
    obs = np.zeros((h, w), dtype=bool)
    for r, row in enumerate(body):
        row = row.rstrip()
        if len(row) != w:
            raise MapError(f"{source}:{i + r + 1}: row {r} has {len(row)} cells, header says width {w}")
        for c, ch in enumerate(row):
            if ch in OBSTACLE_CHARS:
                obs[r, c] = True
            elif ch not in FREE_CHARS:
                raise MapError(f"{source}:{i + r + 1}: unknown map character {ch!r} at column {c}")
    return Grid(obs, name=Path(source).stem if source != "<map>" else "map")


def read_map(path: str | Path) -> Grid:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise MapError(f"{path}: cannot read map file ({e.strerror})") from None
    except UnicodeDecodeError:
        raise MapError(f"{path}: not a text file") from None
    grid = parse_map(text, str(path))
    grid.name = path.stem
    return grid


def format_map(grid: Grid) -> str:
    rows = ["".join("@" if o else "." for o in row) for row in grid.obstacles]
    return "type octile\nheight {}\nwidth {}\nmap\n{}\n".format(grid.height, grid.width, "\n".join(rows))


def write_map(grid: Grid, path: str | Path) -> None:
    Path(path).write_text(format_map(grid))


@dataclass
class ScenEntry:
    bucket: int
    map_name: str
    start: tuple[int, int]  # (row, col)
    goal: tuple[int, int]
    optimal_length: float


def read_scen(path: str | Path, grid: Grid | None = None) -> list[ScenEntry]:
    """Read a ``.scen`` file. MovingAI stores ``x y`` = (col, row); we return (row, col).

    With ``grid`` given, every start and goal is checked to be a free cell inside it.
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as e:
        raise MapError(f"{path}: cannot read scenario file ({e.strerror})") from None
    if not lines or not lines[0].lower().startswith("version"):
        raise MapError(f"{path}:1: a scenario file starts with 'version 1', got {lines[0][:40] if lines else ''!r}")
    out: list[ScenEntry] = []
    for n, raw in enumerate(lines[1:], start=2):
        if not raw.strip():
            continue
        parts = raw.split("\t") if "\t" in raw else raw.split()
        if len(parts) != 9:
            raise MapError(f"{path}:{n}: expected 9 fields (bucket map w h sx sy gx gy len), got {len(parts)}")
        try:
            bucket, mw, mh = int(parts[0]), int(parts[2]), int(parts[3])
            sx, sy, gx, gy = (int(p) for p in parts[4:8])
            length = float(parts[8])
        except ValueError:
            raise MapError(f"{path}:{n}: non-numeric field in {raw.strip()[:60]!r}") from None
        e = ScenEntry(bucket, parts[1], (sy, sx), (gy, gx), length)
        if grid is not None:
            if (mw, mh) != (grid.width, grid.height):
                raise MapError(f"{path}:{n}: scenario is for a {mw}x{mh} map, map {grid.name} is {grid.width}x{grid.height}")
            for what, (r, c) in (("start", e.start), ("goal", e.goal)):
                if not grid.is_free(r, c):
                    raise MapError(f"{path}:{n}: {what} (row {r}, col {c}) is an obstacle or outside map {grid.name}")
        out.append(e)
    if not out:
        raise MapError(f"{path}: scenario file has no entries")
    return out
