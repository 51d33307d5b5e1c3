"""Crash safety with real kills: a writer killed with SIGKILL mid-run loses at most the last
second of its recording, and ``cdc recording recover`` turns the cut file into an indexed one
that the official TypeScript indexed reader reads whole."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.cli import main as cdc
from services.recorder.mcap_tools import info
from services.recorder.mcap_writer import read_json, read_messages
from tests.mcap_ts import read_indexed

pytestmark = pytest.mark.timeout(120)

REPO = Path(__file__).resolve().parents[1]

# A writer that logs each message it has handed to the recorder (index, wall time) on stdout.
WRITER = r"""
import sys, time
from services.recorder.mcap_writer import Recorder
rec = Recorder(sys.argv[1], {"test": "kill"})
i = 0
while True:
    now = time.time()
    rec.write_json("/test/seq", {"i": i, "wall": now, "pad": "x" * 200})
    print(i, repr(now), flush=True)
    i += 1
    time.sleep(0.002)
"""

# The batch runner (BatchRun + RunRecorder, as `cdc run --record` drives them), logging each step.
BATCH = r"""
import sys, time
from services.runner.batch import BatchRun
from services.runner.config import RunConfig
run = BatchRun(RunConfig(agents=32, steps=10**6, seed=2, controller="pibt", rch=0.5, record=sys.argv[1]))
while True:
    r = run.step()
    print(r.t + 1, repr(time.time()), flush=True)
"""


def _run_and_kill(script: str, path: Path, after_s: float) -> tuple[list[tuple[int, float]], float]:
    p = subprocess.Popen([sys.executable, "-c", script, str(path)], cwd=REPO, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        first = p.stdout.readline()  # the writer is running (imports and JIT done)
        assert first, p.stderr.read()
        time.sleep(after_s)
        killed_at = time.time()
        os.kill(p.pid, signal.SIGKILL)
        rest, _ = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == -signal.SIGKILL
    rows = [(int(a), float(b)) for a, b in (ln.split() for ln in (first + rest).splitlines() if ln.strip())]
    return rows, killed_at


def test_sigkill_loses_at_most_the_last_second_and_recover_indexes_the_rest(tmp_path):
    path = tmp_path / "cut.mcap"
    written, killed_at = _run_and_kill(WRITER, path, 2.5)
    got = [m["i"] for m in read_json(path, "/test/seq")]
    assert got == list(range(len(got)))  # whole, in order, up to the last closed chunk
    must = [i for i, wall in written if wall <= killed_at - 1.0]  # written more than 1 s before the kill
    assert len(must) > 100 and set(must) <= set(got)
    assert len(got) <= len(written)
    d = info(path)
    assert d["index"] == "unfinished" and d["messages"] == len(got)

    out = tmp_path / "recovered.mcap"
    assert cdc(["recording", "recover", str(path), str(out)]) == 0
    d2 = info(out)
    assert d2["index"] == "indexed" and d2["messages"] == len(got) and d2["metadata"] == ["run"]
    ts = read_indexed(out)
    assert ts["messages"] == len(got) == ts["statistics"]["messageCount"]
    assert [m["i"] for m in read_json(out, "/test/seq")] == got
    # the cut file itself: the indexed reader cannot open it (no summary) - which is why recover exists
    r = subprocess.run(["node", str(REPO / "tools/mcap-ts/read_indexed.mjs"), str(path)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode != 0


def test_killed_batch_run_keeps_its_steps_and_recovers(tmp_path, capsys):
    path = tmp_path / "batch.mcap"
    steps, killed_at = _run_and_kill(BATCH, path, 3.0)
    states = read_json(path, "/world/state")
    ts_ = [s["t"] for s in states]
    assert ts_ == list(range(len(ts_)))  # t = 0, 1, ... with no gap
    must = max(t for t, wall in steps if wall <= killed_at - 1.0)
    assert len(ts_) - 1 >= must > 10  # every step finished more than 1 s before the kill is recorded
    scenes = read_json(path, "/world/scene")
    assert len(scenes) >= len(ts_) - 1

    out = tmp_path / "recovered.mcap"
    assert cdc(["recording", "recover", str(path), str(out)]) == 0
    assert "recovered" in capsys.readouterr().out
    ours = sum(1 for _ in read_messages(path))
    ts = read_indexed(out)
    assert ts["messages"] == ours == info(out)["messages"]
    assert ts["topics"]["/world/state"] == len(ts_)
    assert json.loads(json.dumps(read_json(out, "/world/state"))) == states
