"""``python -m deploy.edge_start``: an edge controller's imports, reset and peak RSS, without torch."""
from __future__ import annotations

import re
import subprocess
import sys

import pytest


def _run(*args):
    return subprocess.run([sys.executable, "-m", "deploy.edge_start", *args], capture_output=True, text=True,
                          timeout=120)


def test_local_follow_starts_without_torch_and_reports_its_parts():
    p = _run("--controller", "local-follow", "--map", "gen:random:24x24:0.2:seed=3", "--agents", "4")
    assert p.returncode == 0, p.stderr
    m = re.fullmatch(r"local-follow on gen:random:24x24:0.2:seed=3, 4 agents: imports ([\d.]+) s, build \+ reset "
                     r"([\d.]+) s, start ([\d.]+) s; peak RSS ([\d.]+) MB; torch imported: no", p.stdout.strip())
    assert m, p.stdout
    imports, reset, start, rss = map(float, m.groups())
    assert start >= imports and start >= reset and rss > 0


@pytest.mark.parametrize("args, message", [
    (("--controller", "nope"), "edge_start: error: --controller: unknown edge controller 'nope'"),
    (("--agents", "0"), "edge_start: error: --agents: must be a positive integer, got 0"),
    (("--map", "gen:bad"), "edge_start: error: --map: map 'gen:bad'"),
])
def test_bad_input_is_one_line(args, message):
    p = _run(*args)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and p.stderr.startswith(message)
