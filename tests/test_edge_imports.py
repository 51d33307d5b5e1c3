"""An edge process (``python -m edge_agent``, as the launcher starts it) imports neither numba nor
scipy nor torch, while all three are importable in the very environment it runs in.

A real lockstep service run (cloud in the loop, so the edge also decodes DL packets) with a
``sitecustomize`` hook on ``PYTHONPATH`` that makes every process of the run write its
``sys.modules`` at exit. The world and the cloud import numba (compiled kernels): that is the
control showing the hook sees what a process imports.
"""
from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import pytest

from .conftest import GEN_MAP, run_cdc

HEAVY = ("numba", "scipy", "torch")

HOOK = '''
import atexit, json, os, sys

_dir = os.environ.get("CDC_TEST_IMPORT_LOG")
if _dir:
    def _dump():
        with open(os.path.join(_dir, f"{os.getpid()}.json"), "w") as f:
            json.dump({"argv": sys.argv, "modules": sorted(sys.modules)}, f)
    atexit.register(_dump)
'''

pytestmark = pytest.mark.timeout(180)


def test_heavy_modules_are_importable_here():
    """The check below means something only if the edge could have imported them."""
    missing = [m for m in HEAVY if importlib.util.find_spec(m) is None]
    assert not missing, f"{missing} not installed: `make setup` installs them (torch==2.13.0 first)"


def test_edge_process_imports_no_numba_scipy_torch(tmp_path):
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(HOOK)
    log = tmp_path / "imports"
    log.mkdir()
    env = {"PYTHONPATH": os.pathsep.join(p for p in (str(hook), os.environ.get("PYTHONPATH")) if p),
           "CDC_TEST_IMPORT_LOG": str(log)}
    r = run_cdc("run", "--mode", "service", "--lockstep", "--controller", "pibt", "--map", GEN_MAP, "--agents", "8",
                "--steps", "4", "--edge-processes", "2", "--rch", "1", "--json", env=env, cwd=tmp_path, timeout=150)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout)["packets"]["delivered"] > 0  # the edges got DL packets to decode
    procs = [json.loads(p.read_text()) for p in log.glob("*.json")]
    edges = [p for p in procs if Path(p["argv"][0]).parts[-2:] == ("edge_agent", "__main__.py")]
    assert len(edges) == 2, [p["argv"][:1] for p in procs]
    for e in edges:
        heavy = sorted(m for m in e["modules"] if m.split(".")[0] in HEAVY)
        assert heavy == [], f"edge process {e['argv'][1:]} imported {heavy[:10]}"
        assert "edge_agent.process" in e["modules"] and "numpy" in e["modules"]
    # the control: processes of the same run, same hook, same interpreter, do import numba
    others = [p for p in procs if p not in edges and "numba" in p["modules"]]
    assert others, "no process of the run imported numba: the hook did not see imports"
