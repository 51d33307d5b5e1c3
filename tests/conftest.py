"""Shared fixtures: where the shared data lives, generated maps, and a ``cdc`` subprocess helper.

The MovingAI maps and scenarios live in ``shared/`` beside the repository (CI clones the repo
with ``shared/`` as a sibling); tests that need them skip with a clear reason when it is absent.
Everything else uses generated maps.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
from tests.helpers import MAPS_DIR, SHARED  # noqa: E402  (one definition of where shared/ is)

SCEN_DIR = SHARED / "scen"
GEN_MAP = "gen:random:32x32:0.2:seed=1"

_NO_SHARED = f"shared data not found at {SHARED} (clone the repo with shared/ beside it)"


def _or_skip(paths: list[Path]) -> list:
    """Parameters for a test over shared files: the files, or one skipped case saying why."""
    return paths or [pytest.param(None, marks=pytest.mark.skip(reason=_NO_SHARED))]


def shared_maps() -> list:
    return _or_skip(sorted(MAPS_DIR.glob("*.map")) if MAPS_DIR.is_dir() else [])


def shared_scens() -> list:
    return _or_skip(sorted(SCEN_DIR.glob("*.scen")) if SCEN_DIR.is_dir() else [])


@pytest.fixture
def maps_dir() -> Path:
    if not MAPS_DIR.is_dir():
        pytest.skip(_NO_SHARED)
    return MAPS_DIR


@pytest.fixture
def scen_dir() -> Path:
    if not SCEN_DIR.is_dir():
        pytest.skip(_NO_SHARED)
    return SCEN_DIR


def cdc_command() -> list[str]:
    """The installed ``cdc`` console script next to this interpreter, else ``python -m services.cli``."""
    script = Path(sys.executable).with_name("cdc")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "services.cli"]


def run_cdc(*args: str, env: dict | None = None, cwd: str | Path | None = None,
            timeout: float = 180) -> subprocess.CompletedProcess:
    full_env = dict(os.environ)
    full_env.pop("CDC_MAPS_DIR", None)  # tests say explicitly where maps come from
    if env:
        full_env.update(env)
    return subprocess.run([*cdc_command(), *map(str, args)], capture_output=True, text=True, timeout=timeout,
                          cwd=str(cwd or REPO), env=full_env)


def start_cdc(*args: str, cwd: str | Path | None = None) -> subprocess.Popen:
    """Start ``cdc`` without waiting (so several bad-input runs overlap on the two cores)."""
    env = dict(os.environ)
    env.pop("CDC_MAPS_DIR", None)
    return subprocess.Popen([*cdc_command(), *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=str(cwd or REPO), env=env)


def assert_usage_error(rc: int, stderr: str, field: str) -> None:
    """Exit code 2, one stderr line ``cdc: error: ...`` naming ``field``, and no traceback."""
    assert "Traceback" not in stderr, stderr
    lines = stderr.strip().splitlines()
    assert rc == 2, (rc, stderr)
    assert len(lines) == 1, stderr
    assert lines[0].startswith("cdc: error:"), stderr
    assert field in lines[0], (field, stderr)


@pytest.fixture
def cdc():
    return run_cdc


def reference_bfs(obstacles, goal: int):
    """Moves from every cell to ``goal`` by plain BFS on the 4-connected grid (2**30 if none)."""
    from collections import deque

    import numpy as np

    h, w = obstacles.shape
    dist = np.full(h * w, 2**30, np.int64)
    if obstacles.ravel()[goal]:
        return dist
    dist[goal] = 0
    q = deque([goal])
    while q:
        c = q.popleft()
        r, k = divmod(c, w)
        for rr, kk in ((r - 1, k), (r + 1, k), (r, k - 1), (r, k + 1)):
            if 0 <= rr < h and 0 <= kk < w and not obstacles[rr, kk] and dist[rr * w + kk] > dist[c] + 1:
                dist[rr * w + kk] = dist[c] + 1
                q.append(rr * w + kk)
    return dist
