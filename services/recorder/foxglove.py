"""The run in Foxglove's own message types (JSON encoding, Foxglove's published JSON Schemas).

- ``foxglove.Grid`` for the map: one cell per grid cell (1 unit = 1 cell), fields ``obstacle``
  and ``red``/``green``/``blue``/``alpha`` (the colours Foxglove paints the grid with);
- ``foxglove.SceneUpdate`` per step: the robots (spheres coloured by link state), their goals
  (flat cubes), the radio links of the step (lines from the access point to every agent granted
  a UL, coloured by outcome), the access point, and a label with the step and the completed
  tasks.

Coordinates: x = column + 0.5, y = (height − 1 − row) + 0.5, so the map reads as it prints (row
0 on top). Timestamps are the step's logical time t · T_pkt, so both modes write equal messages.
The schema documents in ``foxglove/`` are copies of ``@foxglove/schemas`` 2.1.0 (MIT,
https://github.com/foxglove/foxglove-sdk, ``schemas/jsonschema``); a test checks them against
the npm package.

The link states (:func:`link_states`) are the one classification of a step's grants and
outcomes per agent, shared by the Foxglove scene and ``cdc recording render``.
"""
from __future__ import annotations

import base64
import json
from functools import lru_cache
from pathlib import Path

import numpy as np

SCHEMA_DIR = Path(__file__).with_name("foxglove")
GRID = "foxglove.Grid"
SCENE = "foxglove.SceneUpdate"
FRAME = "map"

# Link state of an agent in a step (what the robot's colour says).
LOCAL, IDLE, EXCHANGE, UL_ONLY, LOST = range(5)
LINK_STATE_NAMES = ("local", "idle", "exchange", "ul-only", "lost")
LINK_STATE_HELP = ("no channel modelled", "no UL grant", "UL and DL delivered", "UL delivered, no DL",
                   "UL or DL lost")
LINK_COLORS = ((0.20, 0.45, 0.90, 1.0), (0.62, 0.62, 0.62, 1.0), (0.10, 0.70, 0.25, 1.0),
               (1.00, 0.60, 0.00, 1.0), (0.85, 0.10, 0.10, 1.0))
GOAL_COLOR = (0.95, 0.75, 0.05, 0.85)
AP_COLOR = (0.35, 0.20, 0.60, 1.0)
FREE_RGBA = (236, 236, 236, 255)
OBSTACLE_RGBA = (48, 48, 48, 255)


@lru_cache(maxsize=None)
def schema(name: str) -> dict:
    """Foxglove's JSON Schema of ``name`` (``foxglove.Grid`` or ``foxglove.SceneUpdate``)."""
    return json.loads((SCHEMA_DIR / (name.split(".", 1)[1] + ".json")).read_text())


def schema_bytes(name: str) -> bytes:
    return (SCHEMA_DIR / (name.split(".", 1)[1] + ".json")).read_bytes()


def link_states(n: int, grants: dict | None, outcomes: dict | None, has_link: bool = True) -> np.ndarray:
    """Per agent, the link state of one step from its ``/mac/grants`` and ``/mac/outcomes``."""
    if not has_link:
        return np.full(n, LOCAL, np.int8)
    s = np.full(n, IDLE, np.int8)
    if not grants:
        return s
    o = outcomes or {}

    def ids(d, k):
        a = np.asarray(d.get(k, []), np.int64)
        return a[(a >= 0) & (a < n)]

    s[ids(grants, "ul_ids")] = LOST  # granted: refined below
    s[ids(o, "ul_delivered")] = UL_ONLY
    s[ids(o, "dl_delivered")] = EXCHANGE
    for k in ("ul_lost_fbl", "ul_lost_deadline", "dl_lost_fbl", "dl_lost_deadline"):
        s[ids(o, k)] = LOST
    return s


def _time(ns: int) -> str:
    return f'{{"sec":{ns // 1_000_000_000},"nsec":{ns % 1_000_000_000}}}'


def _color(c) -> str:
    return f'{{"r":{c[0]},"g":{c[1]},"b":{c[2]},"a":{c[3]}}}'


_Q = '{"x":0,"y":0,"z":0,"w":1}'


def _pose(x: float, y: float, z: float) -> str:
    return f'{{"position":{{"x":{x},"y":{y},"z":{z}}},"orientation":{_Q}}}'


def grid_message(obstacles: np.ndarray, ts_ns: int = 0) -> bytes:
    """The map as a ``foxglove.Grid`` (JSON): rows bottom-up, 5 bytes per cell."""
    obs = np.asarray(obstacles, bool)[::-1]  # data row 0 lies at y = 0: the map's last row
    h, w = obs.shape
    cells = np.empty((h, w, 5), np.uint8)
    cells[..., 0] = obs
    cells[..., 1:] = np.where(obs[..., None], OBSTACLE_RGBA, FREE_RGBA)
    fields = [{"name": name, "offset": i, "type": 1} for i, name in enumerate(("obstacle", "red", "green", "blue",
                                                                                 "alpha"))]
    msg = {"timestamp": json.loads(_time(ts_ns)), "frame_id": FRAME, "pose": json.loads(_pose(0, 0, 0)),
           "column_count": int(w), "cell_size": {"x": 1.0, "y": 1.0}, "row_stride": int(w * 5), "cell_stride": 5,
           "fields": fields, "data": base64.b64encode(cells.tobytes()).decode()}
    return json.dumps(msg, separators=(",", ":")).encode()


def _entity(eid: str, ts: str, **prims: list[str]) -> str:
    parts = [f'"timestamp":{ts}', f'"frame_id":"{FRAME}"', f'"id":"{eid}"', '"lifetime":{"sec":0,"nsec":0}',
             '"frame_locked":false', '"metadata":[]']
    for k in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        parts.append(f'"{k}":[{",".join(prims.get(k, ()))}]')
    return "{" + ",".join(parts) + "}"


_LINK_C = [_color(c) for c in LINK_COLORS]
# Primitives as text templates around a cell centre "{col}.5", "{height - 1 - row}.5" (integer
# formatting: a 256-agent scene builds in well under a millisecond, off the step's critical path).
_AT = '{"pose":{"position":{"x":'
_ROBOT_TAIL = [f',"z":0.4}},"orientation":{_Q}}},"size":{{"x":0.8,"y":0.8,"z":0.8}},"color":{c}}}' for c in _LINK_C]
_GOAL_TAIL = (f',"z":0.025}},"orientation":{_Q}}},"size":{{"x":0.4,"y":0.4,"z":0.05}},'
              f'"color":{_color(GOAL_COLOR)}}}')


def scene_message(height: int, positions_rc, goals_rc, states: np.ndarray, ap_rc: tuple[int, int] | None,
                  t: int, completed: int, ts_ns: int) -> bytes:
    """One step as a ``foxglove.SceneUpdate`` (JSON). Every message holds the whole scene (same
    entity ids each step), so a player that seeks shows the right frame from one message."""
    ts = _time(ts_ns)
    top = height - 1
    st = states.tolist()
    robots = [f'{_AT}{c}.5,"y":{top - r}.5{_ROBOT_TAIL[k]}' for (r, c), k in zip(positions_rc, st)]
    goals = [f'{_AT}{c}.5,"y":{top - r}.5{_GOAL_TAIL}' for r, c in goals_rc]
    entities = [_entity("goals", ts, cubes=goals), _entity("robots", ts, spheres=robots)]
    label_y = height + 1.0
    if ap_rc is not None:
        ax, ay = ap_rc[1] + 0.5, height - ap_rc[0] - 0.5
        ap = f'{{"pose":{_pose(ax, ay, 0.75)},"size":{{"x":0.6,"y":0.6,"z":1.5}},"bottom_scale":1,"top_scale":0.3,' \
             f'"color":{_color(AP_COLOR)}}}'
        pts, cols = [], []
        apt = f'{{"x":{ax},"y":{ay},"z":1.5}}'
        for (r, c), k in zip(positions_rc, st):
            if k != IDLE and k != LOCAL:
                pts += [apt, f'{{"x":{c}.5,"y":{top - r}.5,"z":0.4}}']
                cols += [_LINK_C[k], _LINK_C[k]]
        line = (f'{{"type":2,"pose":{_pose(0, 0, 0)},"thickness":0.06,"scale_invariant":false,'
                f'"points":[{",".join(pts)}],"color":{_LINK_C[IDLE]},"colors":[{",".join(cols)}],"indices":[]}}')
        entities.append(_entity("access-point", ts, cylinders=[ap]))
        entities.append(_entity("links", ts, lines=[line] if pts else []))
    text = json.dumps(f"t = {t}   completed tasks = {completed}")
    label = (f'{{"pose":{_pose(0.0, label_y, 0.0)},"billboard":true,"font_size":16,"scale_invariant":true,'
             f'"color":{_color((0.1, 0.1, 0.1, 1.0))},"text":{text}}}')
    entities.append(_entity("label", ts, texts=[label]))
    return ('{"deletions":[],"entities":[' + ",".join(entities) + "]}").encode()
