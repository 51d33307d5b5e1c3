"""Maps: MovingAI .map/.scen I/O, the grid graph, seeded generators and map-spec resolution."""
from __future__ import annotations

import os
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from services.mapf.grid import DELTAS, Grid, MapError
from services.mapf.maps import empty_map, maze_map, parse_generator, random_map, resolve_map
from services.mapf.movingai import format_map, parse_map, read_map, read_scen, write_map

from .conftest import MAPS_DIR, shared_maps, shared_scens

# Free-cell counts of the shared maps (shared/maps/README.md).
FREE_CELLS = {
    "empty-32-32": 1024, "empty-48-48": 2304, "random-32-32-10": 922, "random-32-32-20": 819,
    "random-64-64-20": 3270, "maze-32-32-2": 666, "maze-32-32-4": 790, "room-32-32-4": 682,
    "den312d": 2445, "den520d": 28178, "lak303d": 14784, "Berlin_1_256": 47540,
    "warehouse-10-20-10-2-1": 5699,
}


def _reference_obstacles(text: str) -> np.ndarray:
    """An independent reading of a MovingAI map body: rows after the 'map' line, '@OTW' blocked."""
    lines = text.splitlines()
    body = lines[[ln.strip().lower() for ln in lines].index("map") + 1:]
    body = [ln.rstrip() for ln in body if ln.strip()]
    return np.array([[ch in "@OTW" for ch in row] for row in body], dtype=bool)


def _reference_components(obs: np.ndarray) -> np.ndarray:
    """Component labels by plain BFS (-1 on obstacles), numbered in row-major discovery order."""
    h, w = obs.shape
    lab = np.full((h, w), -1, np.int64)
    k = 0
    for r in range(h):
        for c in range(w):
            if obs[r, c] or lab[r, c] >= 0:
                continue
            lab[r, c] = k
            q = deque([(r, c)])
            while q:
                y, x = q.popleft()
                for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                    yy, xx = y + dy, x + dx
                    if 0 <= yy < h and 0 <= xx < w and not obs[yy, xx] and lab[yy, xx] < 0:
                        lab[yy, xx] = k
                        q.append((yy, xx))
            k += 1
    return lab.ravel()


def _same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """Two labelings describe the same partition (labels may be numbered differently)."""
    if not np.array_equal(a < 0, b < 0):
        return False
    pairs = set(zip(a[a >= 0].tolist(), b[b >= 0].tolist()))
    return len(pairs) == len(set(a[a >= 0].tolist())) == len(set(b[b >= 0].tolist()))


# ------------------------------------------------------------------------------------ .map files
@pytest.mark.parametrize("path", shared_maps(), ids=lambda p: getattr(p, "stem", "none"))
def test_shared_map_round_trip(path: Path, tmp_path):
    text = path.read_text()
    grid = read_map(path)
    assert grid.name == path.stem
    assert np.array_equal(grid.obstacles, _reference_obstacles(text))
    assert grid.num_free == FREE_CELLS[path.stem]
    # format -> parse gives the same grid; write -> read too.
    again = parse_map(format_map(grid), "again.map")
    assert np.array_equal(again.obstacles, grid.obstacles)
    write_map(grid, tmp_path / "copy.map")
    assert np.array_equal(read_map(tmp_path / "copy.map").obstacles, grid.obstacles)
    assert grid.component_size.sum() == grid.num_free


def test_shared_maps_present(maps_dir):
    assert {p.stem for p in shared_maps()} == set(FREE_CELLS)


def test_map_characters_and_crlf():
    text = "type octile\r\nheight 2\r\nwidth 4\r\nmap\r\n.GS@\r\nTOW.\r\n"
    g = parse_map(text, "chars.map")
    assert g.obstacles.tolist() == [[False, False, False, True], [True, True, True, False]]
    assert g.name == "chars"


MALFORMED = [
    ("no 'map' line", "type octile\nheight 2\nwidth 2\n", "no 'map' line: not a MovingAI map file"),
    ("rows before 'map'", "type octile\nheight 2\nwidth 2\n..\n..\n", ":4: expected a header line"),
    ("no height", "type octile\nwidth 2\nmap\n..\n..\n", "'height'"),
    ("bad height", "type octile\nheight two\nwidth 2\nmap\n..\n..\n", "'height' must be a positive integer"),
    ("zero width", "type octile\nheight 2\nwidth 0\nmap\n\n\n", "'width' must be a positive integer"),
    ("row count", "type octile\nheight 3\nwidth 2\nmap\n..\n..\n", "height 3 but the map has 2 rows"),
    ("row width", "type octile\nheight 2\nwidth 3\nmap\n...\n..\n", ":6: row 1 has 2 cells"),
    ("bad char", "type octile\nheight 2\nwidth 2\nmap\n..\n.x\n", ":6: unknown map character 'x'"),
    ("bad header", "type octile extra\nheight 2\nwidth 2\nmap\n..\n..\n", ":1: expected a header line"),
]


@pytest.mark.parametrize("what,text,msg", MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_map_gives_clear_error(tmp_path, what, text, msg):
    p = tmp_path / "bad.map"
    p.write_text(text)
    with pytest.raises(MapError) as e:
        read_map(p)
    assert str(p) in str(e.value)  # names the file
    assert msg in str(e.value)
    assert "\n" not in str(e.value)


def test_unreadable_map_files(tmp_path):
    with pytest.raises(MapError, match="cannot read map file"):
        read_map(tmp_path / "missing.map")
    binary = tmp_path / "binary.map"
    binary.write_bytes(b"\xff\xfe\x00\x81garbage")
    with pytest.raises(MapError, match="not a text file"):
        read_map(binary)


# ------------------------------------------------------------------------------------ grid graph
@pytest.mark.parametrize("grid", [random_map(13, 17, 0.3, 4), maze_map(15, 15, 1, 2), empty_map(1, 5),
                                  random_map(9, 9, 0.6, 1)], ids=["random", "maze", "1x5", "dense"])
def test_neighbor_table_and_components(grid: Grid):
    h, w = grid.height, grid.width
    for cell in range(grid.size):
        r, c = divmod(cell, w)
        for a in range(5):
            rr, cc = r + DELTAS[a, 0], c + DELTAS[a, 1]
            ok = not grid.obstacles[r, c] and grid.is_free(rr, cc)
            assert grid.neighbors[cell, a] == (rr * w + cc if ok else -1)
    ref = _reference_components(grid.obstacles)
    assert _same_partition(grid.component, ref)
    sizes = np.bincount(grid.component[grid.component >= 0])
    assert np.array_equal(sizes, grid.component_size)
    assert np.array_equal(grid.rc(np.array([0, w + 1, grid.size - 1])), [[0, 0], [1, 1], [h - 1, w - 1]])
    assert grid.cell(h - 1, w - 1) == grid.size - 1


def test_grid_rejects_bad_arrays():
    with pytest.raises(MapError, match="non-empty 2-D"):
        Grid(np.zeros((0, 3), bool))
    with pytest.raises(MapError, match="non-empty 2-D"):
        Grid(np.zeros(5, bool))


# ------------------------------------------------------------------------------------ .scen files
@pytest.mark.parametrize("path", shared_scens(), ids=lambda p: getattr(p, "stem", "none"))
def test_shared_scen_files(path: Path):
    lines = path.read_text().splitlines()
    map_name = lines[1].split("\t")[1]
    grid = read_map(MAPS_DIR / map_name)
    entries = read_scen(path, grid)
    assert len(entries) == sum(1 for ln in lines[1:] if ln.strip())
    for raw, e in zip([ln for ln in lines[1:] if ln.strip()][:50], entries):
        f = raw.split("\t")
        # MovingAI stores x (column) then y (row); we keep (row, col).
        assert e.start == (int(f[5]), int(f[4])) and e.goal == (int(f[7]), int(f[6]))
        assert e.map_name == map_name and e.optimal_length == pytest.approx(float(f[8]))
    for e in entries:
        assert grid.is_free(*e.start) and grid.is_free(*e.goal)
        assert grid.component[grid.cell(*e.start)] == grid.component[grid.cell(*e.goal)]


def _scen_text(rows, w=4, h=3):
    return "version 1\n" + "".join(f"0\tt.map\t{w}\t{h}\t{sx}\t{sy}\t{gx}\t{gy}\t1.0\n" for sx, sy, gx, gy in rows)


@pytest.fixture
def small_grid():
    # 3 rows x 4 cols; obstacle at (row 1, col 2).
    return parse_map("type octile\nheight 3\nwidth 4\nmap\n....\n..@.\n....\n", "t.map")


def test_scen_coordinates_are_swapped(tmp_path, small_grid):
    p = tmp_path / "t.scen"
    p.write_text(_scen_text([(3, 0, 0, 2)]))
    (e,) = read_scen(p, small_grid)
    assert e.start == (0, 3) and e.goal == (2, 0)


@pytest.mark.parametrize("rows,msg", [
    ([(2, 1, 0, 0)], ":2: start (row 1, col 2) is an obstacle"),
    ([(0, 0, 0, 0), (0, 1, 2, 1)], ":3: goal (row 1, col 2) is an obstacle"),
    ([(0, 0, 9, 0)], ":2: goal (row 0, col 9) is an obstacle or outside"),
], ids=["start-on-obstacle", "goal-on-obstacle", "goal-outside"])
def test_scen_rejects_blocked_cells(tmp_path, small_grid, rows, msg):
    p = tmp_path / "t.scen"
    p.write_text(_scen_text(rows))
    with pytest.raises(MapError) as e:
        read_scen(p, small_grid)
    assert msg in str(e.value) and str(p) in str(e.value)
    read_scen(p)  # without a grid nothing is checked against a map


@pytest.mark.parametrize("text,msg", [
    ("", "starts with 'version 1'"),
    ("0\tt.map\t4\t3\t0\t0\t1\t1\t1.0\n", "starts with 'version 1'"),
    ("version 1\n", "no entries"),
    ("version 1\n0\tt.map\t4\t3\t0\t0\t1\t1\n", ":2: expected 9 fields"),
    ("version 1\n0\tt.map\t4\t3\t0\tzero\t1\t1\t1.0\n", ":2: non-numeric field"),
], ids=["empty", "no-version", "no-entries", "fields", "non-numeric"])
def test_malformed_scen(tmp_path, text, msg):
    p = tmp_path / "bad.scen"
    p.write_text(text)
    with pytest.raises(MapError, match=msg):
        read_scen(p)


def test_scen_for_another_map_size(tmp_path, small_grid):
    p = tmp_path / "t.scen"
    p.write_text(_scen_text([(0, 0, 1, 1)], w=8, h=8))
    with pytest.raises(MapError, match="scenario is for a 8x8 map"):
        read_scen(p, small_grid)
    with pytest.raises(MapError, match="cannot read scenario file"):
        read_scen(tmp_path / "missing.scen")


# ------------------------------------------------------------------------------------ generators
def test_random_map_is_seeded():
    a, b, c = random_map(40, 30, 0.25, 7), random_map(40, 30, 0.25, 7), random_map(40, 30, 0.25, 8)
    assert np.array_equal(a.obstacles, b.obstacles)
    assert not np.array_equal(a.obstacles, c.obstacles)
    assert a.obstacles.shape == (40, 30)
    assert abs(a.obstacles.mean() - 0.25) < 0.05
    assert not random_map(10, 10, 0.0, 1).obstacles.any()


@pytest.mark.parametrize("h,w,corridor,seed", [(32, 32, 1, 0), (32, 32, 2, 4), (31, 45, 1, 9), (20, 20, 3, 1),
                                               (5, 5, 1, 2), (64, 40, 4, 5)])
def test_maze_is_seeded_and_connected(h, w, corridor, seed):
    a, b = maze_map(h, w, corridor, seed), maze_map(h, w, corridor, seed)
    assert np.array_equal(a.obstacles, b.obstacles)
    assert a.obstacles.shape == (h, w)
    assert len(a.component_size) == 1  # one connected component holds every free cell
    assert a.num_free > 0.25 * h * w
    assert a.obstacles.any()  # it has walls
    if h >= 16:
        assert not np.array_equal(a.obstacles, maze_map(h, w, corridor, seed + 1).obstacles)


def test_parse_generator_specs():
    g = parse_generator("gen:random:12x20:0.3:seed=5")
    assert (g.height, g.width) == (12, 20) and np.array_equal(g.obstacles, random_map(12, 20, 0.3, 5).obstacles)
    assert np.array_equal(parse_generator("gen:random:12x20:0.3").obstacles, random_map(12, 20, 0.3, 0).obstacles)
    assert np.array_equal(parse_generator("gen:maze:21x21:2:seed=3").obstacles, maze_map(21, 21, 2, 3).obstacles)
    assert np.array_equal(parse_generator("gen:maze:21x21").obstacles, maze_map(21, 21, 1, 0).obstacles)
    e = parse_generator("gen:empty:3x4")
    assert e.num_free == 12 and e.name == "gen:empty:3x4"


@pytest.mark.parametrize("spec,msg", [
    ("gen:random", "a generator spec is gen:KIND:HxW"),
    ("gen:random:64:0.2", "size must be HxW"),
    ("gen:random:0x10:0.2", "each side must be in 1..1024"),
    ("gen:random:2000x10:0.2", "each side must be in 1..1024"),
    ("gen:random:10x10", "needs a density"),
    ("gen:random:10x10:1.0", "density must be in [0, 1)"),
    ("gen:random:10x10:abc", "bad generator parameter"),
    ("gen:random:10x10:0.2:seed=x", "seed must be an integer"),
    ("gen:maze:10x10:0", "one corridor width >= 1"),
    ("gen:empty:10x10:3", "takes only a size"),
    ("gen:cave:10x10", "unknown generator 'cave'"),
])
def test_bad_generator_specs(spec, msg):
    with pytest.raises(MapError) as e:
        parse_generator(spec)
    assert msg in str(e.value) and spec in str(e.value)


# ------------------------------------------------------------------------------------ resolution
@pytest.fixture
def two_dirs(tmp_path, monkeypatch):
    """Two map directories holding different maps of the same name, and an empty cwd."""
    monkeypatch.delenv("CDC_MAPS_DIR", raising=False)
    d1, d2, cwd = tmp_path / "d1", tmp_path / "d2", tmp_path / "cwd"
    for d in (d1, d2, cwd):
        d.mkdir()
    write_map(empty_map(3, 3), d1 / "mine.map")
    write_map(random_map(5, 6, 0.3, 1), d2 / "mine.map")
    write_map(empty_map(2, 7), d2 / "only2.map")
    monkeypatch.chdir(cwd)
    return d1, d2, cwd


def test_resolve_path_and_name(two_dirs):
    d1, d2, _ = two_dirs
    assert resolve_map(str(d1 / "mine.map")).width == 3  # a path
    assert resolve_map("mine", maps_dir=d1).width == 3  # a name in --maps-dir
    assert resolve_map("mine.map", maps_dir=d2).width == 6  # with the suffix
    g = resolve_map("gen:empty:4x5")
    assert (g.height, g.width) == (4, 5)


def test_resolve_via_env_and_cwd_maps(two_dirs, monkeypatch):
    d1, d2, cwd = two_dirs
    monkeypatch.setenv("CDC_MAPS_DIR", os.pathsep.join([str(d2), str(d1)]))
    assert resolve_map("mine").width == 6  # first directory of $CDC_MAPS_DIR wins
    assert resolve_map("mine", maps_dir=d1).width == 3  # --maps-dir comes before $CDC_MAPS_DIR
    assert resolve_map("only2").width == 7
    monkeypatch.delenv("CDC_MAPS_DIR")
    (cwd / "maps").mkdir()
    write_map(empty_map(4, 9), cwd / "maps" / "local.map")
    assert resolve_map("local").width == 9  # ./maps is searched last


def test_unknown_name_is_an_error_never_a_generated_map(two_dirs, monkeypatch):
    d1, _, _ = two_dirs
    for name in ("random-32-32-20", "nope", "nope.map", "random:32x32:0.2"):
        with pytest.raises(MapError) as e:
            resolve_map(name, maps_dir=d1)
        assert name in str(e.value) and str(d1) in str(e.value)
    with pytest.raises(MapError, match="empty map name"):
        resolve_map("")
    with pytest.raises(MapError, match="no such file"):
        resolve_map(str(d1 / "sub" / "x.map"))


def test_resolve_without_paths(two_dirs):
    d1, _, _ = two_dirs
    assert resolve_map("mine", maps_dir=d1, allow_paths=False).width == 3
    assert resolve_map("gen:empty:2x2", allow_paths=False).num_free == 4
    with pytest.raises(MapError, match="not a path"):
        resolve_map(str(d1 / "mine.map"), allow_paths=False)
    with pytest.raises(MapError, match="not found in the maps directories"):
        resolve_map("absent", maps_dir=d1, allow_paths=False)


def test_resolve_shared_names(maps_dir):
    g = resolve_map("random-32-32-20", maps_dir=maps_dir)
    assert g.name == "random-32-32-20" and g.num_free == 819
