"""A role process ends with its launcher: a killed launcher leaves no world, channel, cloud or
edge behind (services/bus/lifeline.py)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import psutil
import pytest

from services.bus import lifeline

CHILD = ("import sys, time\n"
         "from services.bus.lifeline import follow_launcher\n"
         "assert follow_launcher(poll_s=0.05) is not None\n"
         "time.sleep(60)\n")


def _wait_gone(pids: list[int], timeout_s: float) -> list[int]:
    until = time.monotonic() + timeout_s
    alive = list(pids)
    while alive and time.monotonic() < until:
        alive = [p for p in alive if psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE]
        time.sleep(0.05)
    return alive


def test_no_launcher_named_means_no_watch():
    assert lifeline.follow_launcher({}) is None
    assert lifeline.follow_launcher({lifeline.ENV: " "}) is None
    assert lifeline.launcher_alive(os.getpid())


def test_a_child_exits_once_its_launcher_is_gone():
    stand_in = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(0.5)"])
    env = {**os.environ, lifeline.ENV: str(stand_in.pid)}
    child = subprocess.Popen([sys.executable, "-c", CHILD], env=env)
    try:
        time.sleep(0.2)
        assert child.poll() is None  # its launcher still runs: so does it
        stand_in.wait(timeout=10)
        assert child.wait(timeout=10) == lifeline.EXIT_ORPHANED
    finally:
        for p in (child, stand_in):
            if p.poll() is None:
                p.kill()
                p.wait()


@pytest.mark.slow
def test_a_killed_launcher_leaves_no_role_process(tmp_path):
    launcher = subprocess.Popen([sys.executable, "-m", "services.cli", "run", "--mode", "service", "--agents", "8",
                                 "--edge-processes", "2", "--steps", "2000", "--tpkt", "0.05", "--controller", "pibt",
                                 "--json"], cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    kids: list[int] = []
    try:
        until = time.monotonic() + 90
        while time.monotonic() < until:  # world, channel, cloud and both edges up
            kids = [c.pid for c in psutil.Process(launcher.pid).children()]
            if len(kids) >= 5 and (tmp_path / "runs").is_dir():
                break
            assert launcher.poll() is None, "the run ended before it could be killed"
            time.sleep(0.2)
        assert len(kids) >= 5, kids
        time.sleep(1.0)
        launcher.send_signal(signal.SIGKILL)
        launcher.wait(timeout=10)
        left = _wait_gone(kids, 10.0)
        assert not left, [psutil.Process(p).cmdline() for p in left]
    finally:
        if launcher.poll() is None:
            launcher.kill()
        for p in kids:
            try:
                os.kill(p, signal.SIGKILL)
            except ProcessLookupError:
                pass
