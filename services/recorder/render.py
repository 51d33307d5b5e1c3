"""``cdc recording render IN OUT.(gif|mp4|svg)``: an animation of a recorded run.

One frame per ``/world/state`` (t = 0 .. steps): the map (obstacles dark), every robot as a disc
coloured by its link state in the step that led to the frame (:func:`foxglove.link_states`, the
same classification the Foxglove scene uses: green UL and DL delivered, orange UL only, red lost,
grey no grant, blue no channel modelled), every goal as a gold square, and the completed-task
counter. GIF (Pillow) and MP4 (ffmpeg, when installed) are drawn with matplotlib; SVG is one
self-contained animated SVG (SMIL, discrete frames) that any browser plays.
"""
from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.recorder import foxglove
from services.recorder.mcap_tools import messages
from services.recorder.mcap_writer import RecordingError, open_recording

FORMATS = (".gif", ".mp4", ".svg")


@dataclass
class Run:
    height: int
    width: int
    obstacles: np.ndarray  # (H, W) bool
    name: str
    ts: list[int]  # frame t values
    positions: list[np.ndarray]  # per frame (N, 2) [row, col]
    goals: list[np.ndarray]
    completed: list[int]
    states: list[np.ndarray]  # per frame (N,) link state codes
    tpkt: float


def load(path: str | Path) -> Run:
    """The frames of a recording (any of ours: batch or service, finished or cut by a crash)."""
    grid = None
    states: dict[int, dict] = {}
    grants: dict[int, dict] = {}
    outcomes: dict[int, dict] = {}
    tpkt = 0.1
    topics = ["/world/map", "/world/state", "/mac/grants", "/mac/outcomes"]
    with open_recording(path):  # the path checks (missing, not MCAP) with one-line errors
        pass
    for topic, _, _, data in messages(path, topics):
        d = json.loads(data)
        if topic == "/world/map":
            grid = d
        elif topic == "/world/state":
            states[int(d["t"])] = d
        elif topic == "/mac/grants":
            grants[int(d["t"])] = d
        else:
            outcomes[int(d["t"])] = d
    cfg = _config(path)
    if cfg:
        tpkt = float(cfg.get("tpkt", tpkt))
    if grid is None or not states:
        raise RecordingError(f"{path}: no /world/map or /world/state in this recording: nothing to render")
    h, w = int(grid["height"]), int(grid["width"])
    obs = np.zeros((h, w), bool)
    if grid["obstacles"]:
        rc = np.asarray(grid["obstacles"], np.int64)
        obs[rc[:, 0], rc[:, 1]] = True
    has_link = bool(grants)
    ts = sorted(states)
    run = Run(h, w, obs, str(grid.get("name", "")), ts, [], [], [], [], tpkt)
    for t in ts:
        s = states[t]
        pos = np.asarray(s["positions"], np.int64).reshape(-1, 2)
        run.positions.append(pos)
        run.goals.append(np.asarray(s["goals"], np.int64).reshape(-1, 2))
        run.completed.append(int(s["completed"]))
        run.states.append(foxglove.link_states(len(pos), grants.get(t - 1), outcomes.get(t - 1), has_link))
    return run


def _config(path) -> dict:
    from mcap.records import Metadata

    from services.recorder.mcap_writer import iter_records

    with open_recording(path) as f:
        for rec in iter_records(f):
            if isinstance(rec, Metadata) and rec.name == "run":
                try:
                    return json.loads(rec.metadata.get("config", "{}"))
                except ValueError:
                    return {}
            if type(rec).__name__ in ("Chunk", "Message"):
                break  # metadata comes first in our files
    return {}


def check_output(out: str | Path) -> str:
    """The output format (``.gif``, ``.mp4``, ``.svg``) or :class:`RecordingError`."""
    ext = Path(out).suffix.lower()
    if ext not in FORMATS:
        raise RecordingError(f"{out}: the output must end in .gif, .mp4 or .svg")
    if ext == ".mp4" and shutil.which("ffmpeg") is None:
        raise RecordingError(f"{out}: writing .mp4 needs ffmpeg, which is not installed (write .gif or .svg instead)")
    return ext


def render(src: str | Path, out: str | Path, fps: float | None = None, max_frames: int | None = None,
           dpi: int = 80) -> dict:
    """Write the animation; returns ``{"frames", "output", "format"}``."""
    ext = check_output(out)
    run = load(src)
    n = len(run.ts) if max_frames is None else max(1, min(len(run.ts), int(max_frames)))
    fps = float(fps) if fps else max(1.0, min(30.0, 1.0 / run.tpkt))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".part" + out.suffix)
    if ext == ".svg":
        tmp.write_text(svg(run, n, fps))
    else:
        _matplotlib(run, n, fps, tmp, ext, dpi)
    tmp.replace(out)
    return {"frames": n, "output": str(out), "format": ext[1:]}


def _title(run: Run, i: int) -> str:
    return f"{run.name}   t = {run.ts[i]}   completed tasks = {run.completed[i]}"


def _matplotlib(run: Run, n: int, fps: float, out: Path, ext: str, dpi: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import animation
    from matplotlib.lines import Line2D

    colors = np.asarray(foxglove.LINK_COLORS)
    side = 6.0
    aspect = run.height / max(1, run.width)
    fig, ax = plt.subplots(figsize=(side, side * aspect + 0.9))
    ax.imshow(run.obstacles, cmap="Greys", vmin=0, vmax=1.4, interpolation="nearest",
              extent=(-0.5, run.width - 0.5, run.height - 0.5, -0.5))
    ax.set_xticks([])
    ax.set_yticks([])
    size = max(4.0, (side * 72 / max(run.width, run.height)) * 0.75) ** 2
    p0, g0 = run.positions[0], run.goals[0]
    goals = ax.scatter(g0[:, 1], g0[:, 0], s=size * 0.35, marker="s", color=foxglove.GOAL_COLOR, edgecolors="none",
                       zorder=2)
    robots = ax.scatter(p0[:, 1], p0[:, 0], s=size, color=colors[run.states[0]], edgecolors="black", linewidths=0.4,
                        zorder=3)
    ax.set_xlim(-0.5, run.width - 0.5)
    ax.set_ylim(run.height - 0.5, -0.5)
    title = ax.set_title("", fontsize=10)
    used = sorted({int(s) for st in run.states[:n] for s in st.tolist()})
    handles = [Line2D([], [], marker="o", ls="", color=colors[k], markeredgecolor="black", markeredgewidth=0.4,
                      label=foxglove.LINK_STATE_HELP[k]) for k in used]
    handles.append(Line2D([], [], marker="s", ls="", color=foxglove.GOAL_COLOR, label="goal"))
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.01), ncol=3, fontsize=7, frameon=False)
    fig.tight_layout()

    def draw(i):
        p, g = run.positions[i], run.goals[i]
        robots.set_offsets(np.c_[p[:, 1], p[:, 0]] if len(p) else np.zeros((0, 2)))
        robots.set_facecolors(colors[run.states[i]])
        goals.set_offsets(np.c_[g[:, 1], g[:, 0]] if len(g) else np.zeros((0, 2)))
        title.set_text(_title(run, i))
        return robots, goals, title

    anim = animation.FuncAnimation(fig, draw, frames=n, interval=1000 / fps, blit=False)
    writer = animation.PillowWriter(fps=fps) if ext == ".gif" else animation.FFMpegWriter(fps=fps)
    try:
        anim.save(str(out), writer=writer, dpi=dpi)
    finally:
        plt.close(fig)


def svg(run: Run, n: int, fps: float) -> str:
    """An animated SVG: each robot and goal a shape whose position and colour step through the
    frames (SMIL ``animate``, ``calcMode="discrete"``), the title one text per frame."""
    cell = 12
    w, h = run.width * cell, run.height * cell
    top = 22
    dur = n / fps
    key_times = ";".join(f"{i / n:.6f}" for i in range(n))
    hexes = ["#%02x%02x%02x" % tuple(int(round(255 * v)) for v in c[:3]) for c in foxglove.LINK_COLORS]
    gold = "#%02x%02x%02x" % tuple(int(round(255 * v)) for v in foxglove.GOAL_COLOR[:3])
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h + top}" viewBox="0 0 {w} {h + top}">',
           f'<rect width="{w}" height="{h + top}" fill="#ffffff"/>', f'<g transform="translate(0,{top})">',
           f'<rect width="{w}" height="{h}" fill="#ececec"/>']
    rr, cc = np.nonzero(run.obstacles)
    out += [f'<rect x="{c * cell}" y="{r * cell}" width="{cell}" height="{cell}" fill="#303030"/>'
            for r, c in zip(rr.tolist(), cc.tolist())]

    def anim(attr: str, values: list) -> str:
        return (f'<animate attributeName="{attr}" values="{";".join(map(str, values))}" keyTimes="{key_times}" '
                f'dur="{dur:.3f}s" calcMode="discrete" repeatCount="indefinite"/>')

    agents = len(run.positions[0])
    g = cell * 0.4
    for a in range(agents):
        xs = [int(run.goals[i][a, 1]) * cell + (cell - g) / 2 for i in range(n)]
        ys = [int(run.goals[i][a, 0]) * cell + (cell - g) / 2 for i in range(n)]
        out.append(f'<rect x="{xs[0]}" y="{ys[0]}" width="{g}" height="{g}" fill="{gold}">'
                   f'{anim("x", xs)}{anim("y", ys)}</rect>')
    for a in range(agents):
        cx = [int(run.positions[i][a, 1]) * cell + cell / 2 for i in range(n)]
        cy = [int(run.positions[i][a, 0]) * cell + cell / 2 for i in range(n)]
        fill = [hexes[int(run.states[i][a])] for i in range(n)]
        out.append(f'<circle cx="{cx[0]}" cy="{cy[0]}" r="{cell * 0.4}" fill="{fill[0]}" stroke="#000" '
                   f'stroke-width="0.5">{anim("cx", cx)}{anim("cy", cy)}{anim("fill", fill)}</circle>')
    out.append("</g>")
    for i in range(n):  # frame i's title is visible from i/n to (i+1)/n of the loop
        values, times = [], []
        if i > 0:
            values, times = ["hidden"], [0.0]
        values.append("visible")
        times.append(i / n)
        if i < n - 1:
            values.append("hidden")
            times.append((i + 1) / n)
        vis = (f'<animate attributeName="visibility" values="{";".join(values)}" '
               f'keyTimes="{";".join(f"{x:.6f}" for x in times)}" dur="{dur:.3f}s" calcMode="discrete" '
               f'repeatCount="indefinite"/>') if n > 1 else ""
        out.append(f'<text x="4" y="15" font-family="sans-serif" font-size="12" visibility="{values[0]}">'
                   f'{_xml(_title(run, i))}{vis}</text>')
    out.append("</svg>")
    return "\n".join(out) + "\n"


def _xml(s: str) -> str:
    return s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
