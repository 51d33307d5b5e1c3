"""``cdc recording info|cat|recover|render``: real values from a real recording, and bad input as
one line ``cdc: error: <file>: ...`` with exit code 2."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

import pytest
from PIL import Image

from services.cli import main as cdc
from services.recorder import foxglove
from services.recorder.mcap_writer import Recorder, read_json, read_messages
from services.runner.batch import run_batch
from services.runner.config import RunConfig

pytestmark = pytest.mark.timeout(120)

REPO = Path(__file__).resolve().parents[1]
CFG = dict(map="gen:random:16x16:0.1:seed=2", agents=6, steps=8, seed=1, controller="pibt", rch=0.5)


@pytest.fixture(scope="module")
def rec(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    run_batch(RunConfig(record=str(path), **CFG))
    return path


def test_info_reports_channels_counts_duration_and_index(rec, capsys):
    assert cdc(["recording", "info", str(rec), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    counts = Counter(t for t, _, _ in read_messages(rec))
    assert {c["topic"]: c["messages"] for c in d["channels"]} == dict(counts)
    assert d["messages"] == sum(counts.values()) == 1 + 1 + 9 + 9 + 8 + 8 + 8
    assert d["index"] == "indexed" and d["statistics"] is True
    assert d["chunks"]["count"] >= 1 and d["chunks"]["compression"] == ["zstd"]
    assert d["duration_s"] == pytest.approx(0.8)  # 8 steps of 100 ms
    schemas = {c["topic"]: c["schema"] for c in d["channels"]}
    assert schemas["/world/grid"] == "foxglove.Grid" and schemas["/world/scene"] == "foxglove.SceneUpdate"
    assert cdc(["recording", "info", str(rec)]) == 0
    text = capsys.readouterr().out
    assert "index:       indexed" in text and "/world/scene" in text and "foxglove.SceneUpdate" in text


def test_info_tells_an_unindexed_file(tmp_path, capsys):
    # what the recorder wrote before chunking: valid, finished, but indexed readers see nothing
    from mcap.writer import CompressionType, Writer

    path = tmp_path / "old.mcap"
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.NONE, use_chunking=False)
        w.start()
        cid = w.register_channel("/x", "json", w.register_schema("json", "jsonschema", b"{}"))
        for i in range(5):
            w.add_message(cid, i, b"{}", i)
        w.finish()
    assert cdc(["recording", "info", str(path), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["index"] == "unindexed" and d["messages"] == 5
    out = tmp_path / "new.mcap"
    assert cdc(["recording", "recover", str(path), str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["messages"] == 5
    assert cdc(["recording", "info", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["index"] == "indexed"


def test_cat_prints_every_message(rec, capsys):
    assert cdc(["recording", "cat", str(rec), "--json", "--topics", "/world/state"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [m["data"] for m in lines] == read_json(rec, "/world/state")
    assert all(m["topic"] == "/world/state" and m["encoding"] == "json" for m in lines)
    assert cdc(["recording", "cat", str(rec), "--limit", "3"]) == 0
    text = capsys.readouterr().out.splitlines()
    assert len(text) == 3  # in log-time order: the map, its grid, the t = 0 state and scene share the run's start
    assert {ln.split()[1] for ln in text} <= {"/world/map", "/world/grid", "/world/state", "/world/scene"}


def test_cat_decodes_the_bus_messages(tmp_path, capsys):
    from services.bus import schemas

    path = tmp_path / "bus.mcap"
    with Recorder(path) as r:
        r.write_raw("/bus/control", schemas.encode("control", cmd="start"), "msgpack", 1)
        r.write_raw("/bus/intent/0", b"\x00garbage\xff", "msgpack", 2)
    assert cdc(["recording", "cat", str(path), "--json"]) == 0
    a, b = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert a["data"]["k"] == "control" and a["data"]["cmd"] == "start"
    assert b["data"]["bytes"] == 9 and "undecodable" in b["data"]


def test_render_gif_and_svg(rec, tmp_path, capsys):
    states = read_json(rec, "/world/state")
    gif = tmp_path / "run.gif"
    assert cdc(["recording", "render", str(rec), str(gif)]) == 0
    assert f"{len(states)} frames" in capsys.readouterr().out
    with Image.open(gif) as im:
        assert im.format == "GIF" and im.n_frames == len(states) == 9
    svg = tmp_path / "run.svg"
    assert cdc(["recording", "render", str(rec), str(svg), "--max-frames", "5"]) == 0
    root = ET.parse(svg).getroot()
    ns = "{http://www.w3.org/2000/svg}"
    circles = list(root.iter(ns + "circle"))
    assert len(circles) == CFG["agents"]
    # each robot steps through the 5 frames' positions (cell centres of 12 px cells)
    cx = [a for a in circles[0] if a.get("attributeName") == "cx"][0].get("values").split(";")
    assert [float(v) for v in cx] == [c * 12 + 6 for _, c in (s["positions"][0] for s in states[:5])]
    texts = [t.text for t in root.iter(ns + "text")]
    assert texts[-1].endswith(f"t = 4   completed tasks = {states[4]['completed']}")
    fills = {a.get("values").split(";")[1] for c in circles for a in c if a.get("attributeName") == "fill"}
    hexes = {"#%02x%02x%02x" % tuple(int(round(255 * v)) for v in c[:3]) for c in foxglove.LINK_COLORS}
    assert fills and fills <= hexes


@pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="ffmpeg absent: the error path is tested below")
def test_render_mp4(rec, tmp_path):
    out = tmp_path / "run.mp4"
    assert cdc(["recording", "render", str(rec), str(out)]) == 0
    assert out.stat().st_size > 1000


def _one_line_error(args: list[str]) -> str:
    r = subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=REPO, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cdc: error: ") and "Traceback" not in r.stderr, r.stderr
    return lines[0]


def test_bad_input_is_one_line_and_exit_2(rec, tmp_path):
    missing = tmp_path / "nope.mcap"
    assert _one_line_error(["recording", "info", str(missing)]) == f"cdc: error: {missing}: no such file"
    text = tmp_path / "notes.mcap"
    text.write_text("hello\n")
    assert _one_line_error(["recording", "cat", str(text)]) == f"cdc: error: {text}: not an MCAP file (no MCAP magic)"
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert "not an MCAP file (empty)" in _one_line_error(["recording", "info", str(empty)])
    assert _one_line_error(["recording", "render", str(rec), str(tmp_path / "x.png")]) == \
        f"cdc: error: {tmp_path / 'x.png'}: the output must end in .gif, .mp4 or .svg"
    assert "no such file" in _one_line_error(["recording", "render", str(missing), str(tmp_path / "x.gif")])
    assert "different file" in _one_line_error(["recording", "recover", str(rec), str(rec)])
    assert "--limit" in _one_line_error(["recording", "cat", str(rec), "--limit", "-1"])
    assert tmp_path.is_dir() and "is a directory" in _one_line_error(["recording", "info", str(tmp_path)])
    if shutil.which("ffmpeg") is None:
        assert "needs ffmpeg" in _one_line_error(["recording", "render", str(rec), str(tmp_path / "x.mp4")])
    # a recording without a world (any MCAP file) has nothing to render
    other = tmp_path / "other.mcap"
    with Recorder(other) as r:
        r.write_json("/x", {"a": 1})
    assert "nothing to render" in _one_line_error(["recording", "render", str(other), str(tmp_path / "o.gif")])
