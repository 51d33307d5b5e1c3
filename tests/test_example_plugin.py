"""The example plugin package (``examples/my_controller``) end to end, and plugins that break at run time.

The example is installed for real: ``pip install --no-deps --no-build-isolation --target DIR``
of a copy of the package (so no build folder is left in the checkout), ``DIR`` then prepended
to ``sys.path`` in this process and to ``PYTHONPATH`` for every child (the CLI, the service
processes, the control plane and its workers). Nothing is installed into the venv, so nothing
is left to uninstall. It runs in batch mode, in lockstep service mode with 4 edge processes
(which must equal the batch run: TNCT and events) and as a REST sweep.

The broken plugins are modules and a dist-info folder written into a temporary site dir (what
pip leaves behind); each returns something wrong, or raises, only from step 3 on (so the
validation probe passes and the run-time check must catch it), or from the start (then the
probe turns it into a 422).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from services.mapf.controller import ControllerError
from services.runner.batch import run_batch
from services.runner.config import RunConfig
from services.runner.controllers import CONTROLLERS, PLUGIN_GROUP, PluginError

from .conftest import REPO, run_cdc

EXAMPLE = REPO / "examples" / "my_controller"
CFG = dict(map="gen:random:16x16:0.1:seed=2", agents=16, steps=60, seed=1, channel="ideal", rch=1.0, tau_ms=1000.0)


def argv_of(cfg: dict) -> list[str]:
    return [f"--{k.replace('_', '-')}={v}" for k, v in cfg.items()]


def child_env(site: Path) -> dict:
    return {"PYTHONPATH": os.pathsep.join(p for p in (str(site), os.environ.get("PYTHONPATH")) if p)}


@pytest.fixture
def fresh_registry(monkeypatch):
    """The process-wide registry re-reads the entry points (and forgets loaded plugins) in this test."""
    monkeypatch.setattr(CONTROLLERS, "_entry_points", None)
    monkeypatch.setattr(CONTROLLERS, "_plugins", {})
    return CONTROLLERS


@pytest.fixture(scope="module")
def example_site(tmp_path_factory):
    """The example package pip-installed into a temporary target dir."""
    tmp = tmp_path_factory.mktemp("example")
    src = tmp / "src"
    shutil.copytree(EXAMPLE, src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    site = tmp / "site"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                        "--no-index", "--target", str(site), str(src)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (site / "my_controller" / "edge.py").is_file()
    assert list(site.glob("my_controller-*.dist-info/entry_points.txt")), sorted(p.name for p in site.iterdir())
    return site


@pytest.fixture
def example(example_site, monkeypatch, fresh_registry):
    monkeypatch.syspath_prepend(str(example_site))
    return example_site


def core(s: dict) -> tuple:
    return s["steps"], s["tnct"], s["events"]


@pytest.mark.slow
def test_the_example_plugin_runs_in_batch_service_and_rest_mode(example, tmp_path):
    from services.control_plane.serverproc import ServerProcess

    assert {"greedy", "greedy-reroute"} <= set(CONTROLLERS)
    spec = CONTROLLERS["greedy-reroute"]
    assert spec.edge_ref == "my_controller.edge:GreedyEdge" and spec.cloud_mode == "residual"
    greedy = run_batch(RunConfig(**CFG, controller="greedy"))
    reroute = run_batch(RunConfig(**CFG, controller="greedy-reroute"))
    # the cloud's rerouting is real work: it resolves conflicts the greedy edge alone deadlocks on
    assert reroute["tnct"] > greedy["tnct"] > 0 and reroute["cloud"]["rerouted"] > 0, (greedy, reroute)

    env = child_env(example)
    argv = ["--controller", "greedy-reroute", *argv_of(CFG), "--json"]
    batch = run_cdc("run", "--mode", "batch", *argv, env=env, cwd=tmp_path)
    assert batch.returncode == 0, batch.stderr[-2000:]
    b = json.loads(batch.stdout)
    assert core(b) == core(reroute)
    svc = run_cdc("run", "--mode", "service", "--lockstep", "--edge-processes", "4", *argv, env=env, cwd=tmp_path,
                  timeout=300)
    assert svc.returncode == 0, svc.stderr[-3000:]
    s = json.loads(svc.stdout)
    assert core(s) == core(b), (core(s), core(b))

    srv = ServerProcess(tmp_path / "cp", max_parallel=1, env=env).start()
    try:
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            listed = {x["name"]: x for x in c.get("/controllers").json()["controllers"]}
            assert listed["greedy-reroute"]["cloud"] is True and "error" not in listed["greedy-reroute"]
            base = {k: v for k, v in CFG.items() if k != "rch"} | {"controller": "greedy-reroute"}
            r = c.post("/sweeps", json={"name": "plugin", "grid": {"rch": [0.5, 1.0]}, "base": base})
            assert r.status_code == 201, r.text
            sid = r.json()["id"]
            deadline = time.monotonic() + 180
            while (sw := c.get(f"/sweeps/{sid}").json())["status"] in ("queued", "running"):
                assert time.monotonic() < deadline, sw
                time.sleep(0.2)
            assert sw["status"] == "completed" and sw["counts"] == {"completed": 2}, sw
            exps = c.get("/experiments", params={"sweep_id": sid, "limit": 10}).json()["items"]
            by_rch = {e["config"]["rch"]: e["tnct"] for e in exps}
            assert by_rch[1.0] == reroute["tnct"]  # the REST run is the batch run
            assert by_rch[0.5] == run_batch(RunConfig(**(CFG | {"rch": 0.5}), controller="greedy-reroute"))["tnct"]
    finally:
        srv.stop()


# ---------------------------------------------------------------- plugins that break at run time

BROKEN_MODULE = '''
import numpy as np

from edge_agent.local_astar import LocalAStar


class Late(LocalAStar):
    """Right for steps 0-2 (the validation probe passes), wrong from step 3 on."""
    name = "late"
    how = None

    def act(self, obs):
        out = super().act(obs)
        if obs.t < 3:
            return out
        if self.how == "raise" and 5 in obs.agent_ids:  # in service mode: only the edge hosting agent 5
            raise RuntimeError(f"boom at step {obs.t}")
        if self.how == "nan":
            out = out.copy()
            out[0, 1] = np.nan
            return out
        if self.how == "shape":
            return out[:, :4]
        return out


class LateRaise(Late):
    how = "raise"


class LateNan(Late):
    how = "nan"


class LateShape(Late):
    how = "shape"


class Actions(LocalAStar):
    """Returns actions where logits are due: wrong in every step."""
    name = "actions"

    def act(self, obs):
        return np.argmax(super().act(obs), axis=1)


class RaisingCloud:
    name = "raising-cloud"
    mode = "override"

    def __init__(self, **_):
        pass

    def reset(self, grid, num_agents, cache, seed):
        self.n = num_agents

    def plan(self, view):
        raise KeyError("no plan")


class NanCloud(RaisingCloud):
    name = "nan-cloud"

    def plan(self, view):
        return np.full((self.n, 5), np.nan, np.float32)
'''

SPECS = '''
from cdc_broken_edges import Actions, LateNan, LateRaise, LateShape
from edge_agent.local_astar import LocalAStar
from services.runner.controllers import ControllerSpec

LATE_RAISE = ControllerSpec("late-raise", LateRaise)
LATE_NAN = ControllerSpec("late-nan", LateNan)
LATE_SHAPE = ControllerSpec("late-shape", LateShape)
ACTIONS = ControllerSpec("actions", Actions)


def _raising():
    from cdc_broken_edges import RaisingCloud
    return RaisingCloud


def _nan():
    from cdc_broken_edges import NanCloud
    return NanCloud


CLOUD_RAISES = ControllerSpec("cloud-raises", LocalAStar, _raising)
CLOUD_NAN = ControllerSpec("cloud-nan", LocalAStar, _nan)
'''

ENTRIES = {"late-raise": "cdc_broken_specs:LATE_RAISE", "late-nan": "cdc_broken_specs:LATE_NAN",
           "late-shape": "cdc_broken_specs:LATE_SHAPE", "actions": "cdc_broken_specs:ACTIONS",
           "cloud-raises": "cdc_broken_specs:CLOUD_RAISES", "cloud-nan": "cdc_broken_specs:CLOUD_NAN",
           "bad-import": "cdc_no_such_module:SPEC"}


def install_broken(site: Path) -> Path:
    site.mkdir(parents=True, exist_ok=True)
    (site / "cdc_broken_edges.py").write_text(BROKEN_MODULE)
    (site / "cdc_broken_specs.py").write_text(SPECS)
    info = site / "cdc_broken-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: cdc_broken\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[{PLUGIN_GROUP}]\n" + "".join(f"{k} = {v}\n" for k, v in ENTRIES.items()))
    return site


@pytest.fixture
def broken(tmp_path, monkeypatch, fresh_registry):
    site = install_broken(tmp_path / "site")
    monkeypatch.syspath_prepend(str(site))
    return site


SMALL = dict(map="gen:random:16x16:0.1:seed=2", agents=8, steps=12, seed=1, channel="ideal", rch=1.0, tau_ms=1000.0)

AT_RUN_TIME = [
    ("late-raise", "edge controller 'late' (cdc_broken_edges:LateRaise): act: raised RuntimeError: boom at step 3"),
    ("late-nan", "edge controller 'late' (cdc_broken_edges:LateNan): act: returned NaN logits "
                 "(1 entries, first in row 0)"),
    ("late-shape", "edge controller 'late' (cdc_broken_edges:LateShape): act: returned shape (8, 4), "
                   "expected (8, 5)"),
    ("cloud-raises", "cloud controller 'raising-cloud' (cdc_broken_edges:RaisingCloud): plan: raised "
                     "KeyError: 'no plan'"),
    ("cloud-nan", "cloud controller 'nan-cloud' (cdc_broken_edges:NanCloud): plan: returned NaN logits"),
]


@pytest.mark.parametrize("name, what", AT_RUN_TIME, ids=[c[0] for c in AT_RUN_TIME])
def test_a_plugin_that_breaks_at_run_time_is_a_one_line_error_naming_it(name, what, broken):
    RunConfig(**SMALL, controller=name).validate()  # the probe passes: it is right at first
    with pytest.raises(ControllerError) as e:
        run_batch(RunConfig(**SMALL, controller=name))
    assert what in str(e.value) and "\n" not in str(e.value), str(e.value)


def test_a_plugin_wrong_in_every_step_fails_validation(broken):
    with pytest.raises(PluginError) as e:
        RunConfig(**SMALL, controller="actions").validate()
    msg = str(e.value)
    assert msg.startswith("controller: plugin 'actions' (cdc_broken_specs:ACTIONS): on a 4x4 test map, act: "
                          "returned shape (3,) (actions?)") and "\n" not in msg, msg


def test_the_cli_prints_a_run_time_failure_as_one_line(broken, tmp_path):
    r = run_cdc("run", "--controller", "late-nan", *argv_of(SMALL), env=child_env(broken), cwd=tmp_path)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert lines[0].startswith("cdc: error: edge controller 'late' (cdc_broken_edges:LateNan): act: returned NaN")


@pytest.mark.parametrize("name, what", [
    ("late-raise", "service: edge/0 exited with status 3: edge: error: edge controller 'late' "
                   "(cdc_broken_edges:LateRaise): act: raised RuntimeError: boom at step 3"),
    ("cloud-raises", "service: cloud exited with status 2: cdc: error: cloud controller 'raising-cloud' "
                     "(cdc_broken_edges:RaisingCloud): plan: raised KeyError: 'no plan'"),
], ids=["edge", "cloud"])
def test_a_service_run_stops_promptly_with_the_failing_process_line(name, what, broken, tmp_path):
    """The edge fails at step 3 (mid-run), the cloud already in its warm-up plan (before it is
    ready): either way the launcher stops the run within seconds, not at a deadline or its
    60 s ready timeout, and says which process failed and why in one line."""
    t0 = time.monotonic()
    r = run_cdc("run", "--mode", "service", "--lockstep", "--edge-processes", "2", "--controller", name,
                *argv_of(SMALL | {"agents": 16, "steps": 200}), env=child_env(broken), cwd=tmp_path, timeout=120)
    took = time.monotonic() - t0
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr[-3000:]
    assert len(lines) == 1 and lines[0] == f"cdc: error: {what}", r.stderr
    assert took < 45, took  # process start-up included (a loaded machine); the old ready timeout alone was 60 s


def test_rest_lists_good_plugins_beside_a_broken_one_and_rejects_it_with_422(broken, tmp_path):
    from services.control_plane.serverproc import ServerProcess

    srv = ServerProcess(tmp_path / "cp", max_parallel=1, env=child_env(broken)).start()
    try:
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            r = c.get("/controllers")
            assert r.status_code == 200, r.text
            listed = {x["name"]: x for x in r.json()["controllers"]}
            assert "error" not in listed["pibt"] and "error" not in listed["late-raise"]
            assert listed["bad-import"]["error"].startswith("controller: plugin 'bad-import' (cdc_no_such_module:SPEC)"
                                                            ": cannot be imported (ModuleNotFoundError")
            assert "act: returned shape (3,)" in listed["actions"]["error"]
            for name, field in (("bad-import", "cannot be imported"), ("actions", "returned shape (3,)")):
                r = c.post("/experiments", json=SMALL | {"controller": name})
                assert r.status_code == 422 and field in r.text, r.text
            # wrong only at step 3: not detectable at validation, so the experiment fails with the line
            r = c.post("/experiments", json=SMALL | {"controller": "late-raise"})
            assert r.status_code == 201, r.text
            eid = r.json()["id"]
            deadline = time.monotonic() + 90
            while (e := c.get(f"/experiments/{eid}").json())["status"] in ("queued", "running"):
                assert time.monotonic() < deadline, e
                time.sleep(0.2)
            assert e["status"] == "failed" and e["error"] == (
                "ControllerError: edge controller 'late' (cdc_broken_edges:LateRaise): act: raised RuntimeError: "
                "boom at step 3"), e
    finally:
        srv.stop()


def test_the_plugin_bench_runs_the_same_episode_both_ways():
    """The measurement behind "the plugin path adds <= 2 %": both sides give the same summary, and
    the registry is left as it was. (The 2 % bound itself is judged by the bench's own run,
    ``cdc bench plugin``: on a shared two-core machine the wall time of
    a 50 ms episode varies by more than that from run to run.)"""
    from services.experiments.plugin_bench import PLUGIN_NAME, measure

    before = list(CONTROLLERS)
    out = measure(repeats=2, map_spec="gen:random:16x16:0.1:seed=2", agents=16, steps=40)
    assert out["same_results"] and out["tnct"] > 0 and out["ratio"] > 0 and out["lookup_once_ms"] > 0
    assert len(out["walls_s"][PLUGIN_NAME]) == len(out["walls_s"]["local-astar"]) == 2
    assert list(CONTROLLERS) == before and PLUGIN_NAME not in CONTROLLERS
