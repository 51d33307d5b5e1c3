"""Controllers from other packages: the ``cdc.controllers`` entry points.

A real plugin here is two modules and a ``.dist-info`` folder on ``PYTHONPATH`` (what ``pip
install`` leaves behind), so ``importlib.metadata`` finds its entry points in this process and in
every process of a service run. The broken-plugin cases fake the entry points instead
(``importlib.metadata.entry_points`` monkeypatched) and check each error is one line naming the
plugin and what is wrong.
"""
from __future__ import annotations

import importlib.metadata
import json
import os
from pathlib import Path

import pytest

from edge_agent.controllers import resolve
from services.runner import controllers
from services.runner.batch import run_batch
from services.runner.config import RunConfig
from services.runner.controllers import CONTROLLERS, PLUGIN_GROUP, PluginError

from .conftest import run_cdc

# The edge class lives in a module of its own that imports only edge_agent: an edge process
# imports just this module for it (``--local cdc_demo_edge:GreedyEdge``).
EDGE_MODULE = '''
from edge_agent.local_astar import LocalAStar


class GreedyEdge(LocalAStar):
    """The local A* under another name and class: the edge side of a third-party controller."""
    name = "greedy-edge"


class NoAct:
    name = "no-act"
    sample = False

    def reset(self, grid, agent_ids, cache, seed):
        pass
'''

SPECS_MODULE = '''
from cdc_demo_edge import GreedyEdge, NoAct
from services.runner.controllers import ControllerSpec


def _pibt():
    from cloud_server.pibt_controller import PibtController

    return PibtController


class Modeless:
    name = "modeless"
    mode = "replace"

    def reset(self, grid, num_agents, cache, seed):
        pass

    def plan(self, view):
        pass


DEMO = ControllerSpec("demo-pibt", GreedyEdge, _pibt, "PIBT's cloud over a plugin's edge class")
DEMO_EDGE = ControllerSpec("demo-edge", GreedyEdge, None, "a plugin's edge controller alone")
BROKEN_EDGE = ControllerSpec("broken-edge", NoAct, None)
CLOUD_INSTANCE = ControllerSpec("cloud-instance", GreedyEdge, lambda: object())
CLOUD_LACKS = ControllerSpec("cloud-lacks", GreedyEdge, lambda: GreedyEdge)
CLOUD_MODE = ControllerSpec("cloud-mode", GreedyEdge, lambda: Modeless)
CLOUD_MISSING = ControllerSpec("cloud-missing", GreedyEdge, lambda: __import__("no_such_cloud_module"))
'''

CFG = dict(map="gen:random:16x16:0.1:seed=2", agents=12, steps=40, seed=1, channel="ideal", rch=1.0, tau_ms=1000.0)


def install(site: Path, entries: dict[str, str], dist: str = "cdc_demo_plugin") -> Path:
    """The plugin's modules and a dist-info folder registering ``entries`` (name -> module:attr)."""
    site.mkdir(parents=True, exist_ok=True)
    (site / "cdc_demo_edge.py").write_text(EDGE_MODULE)
    (site / "cdc_demo_plugin.py").write_text(SPECS_MODULE)
    info = site / f"{dist}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[{PLUGIN_GROUP}]\n" + "".join(f"{k} = {v}\n" for k, v in entries.items()))
    return site


@pytest.fixture
def fresh_registry(monkeypatch):
    """The process-wide registry re-reads the entry points (and forgets loaded plugins) in this test."""
    monkeypatch.setattr(CONTROLLERS, "_entry_points", None)
    monkeypatch.setattr(CONTROLLERS, "_plugins", {})
    return CONTROLLERS


@pytest.fixture
def demo_site(tmp_path, monkeypatch, fresh_registry):
    site = install(tmp_path / "site", {"demo-pibt": "cdc_demo_plugin:DEMO", "demo-edge": "cdc_demo_plugin:DEMO_EDGE"})
    monkeypatch.syspath_prepend(str(site))
    return site


def summary_core(s: dict) -> tuple:
    return s["steps"], s["tnct"], s["packets"]["attempted"], s["packets"]["delivered"]


def test_a_plugin_is_listed_and_runs_like_the_builtin_it_wraps(demo_site):
    assert {"demo-pibt", "demo-edge"} <= set(CONTROLLERS) and "pibt" in CONTROLLERS
    spec = CONTROLLERS["demo-pibt"]
    assert spec.edge_ref == "cdc_demo_edge:GreedyEdge" and resolve(spec.edge_ref) is spec.edge
    assert spec.cloud_mode == "override" and not spec.allocates_dl
    pibt = run_batch(RunConfig(**CFG, controller="pibt"))
    assert pibt["tnct"] == 30  # tests/test_cloud_controllers.py's value for this instance
    assert summary_core(run_batch(RunConfig(**CFG, controller="demo-pibt"))) == summary_core(pibt)
    # --local NAME takes a plugin's edge-only controller like a built-in one
    assert summary_core(run_batch(RunConfig(**CFG, controller="pibt", local="demo-edge"))) == summary_core(pibt)


def test_a_builtin_name_never_reads_the_entry_points(monkeypatch, fresh_registry):
    def boom(**_):
        raise AssertionError("entry points read for a built-in controller")

    monkeypatch.setattr(importlib.metadata, "entry_points", boom)
    assert CONTROLLERS["pibt"].name == "pibt"
    RunConfig(controller="hybrid", local="local-astar").validate()


def test_a_plugin_runs_in_lockstep_service_mode_as_in_batch_mode(tmp_path):
    site = install(tmp_path / "site", {"demo-pibt": "cdc_demo_plugin:DEMO"})
    env = {"PYTHONPATH": os.pathsep.join(p for p in (str(site), os.environ.get("PYTHONPATH")) if p)}
    argv = ["--controller", "demo-pibt", *(f"--{k.replace('_', '-')}={v}" for k, v in CFG.items()), "--json"]
    batch = run_cdc("run", "--mode", "batch", *argv, env=env, cwd=tmp_path)
    assert batch.returncode == 0, batch.stderr[-2000:]
    svc = run_cdc("run", "--mode", "service", "--lockstep", "--edge-processes", "2", *argv, env=env, cwd=tmp_path,
                  timeout=240)
    assert svc.returncode == 0, svc.stderr[-3000:]
    b, s = json.loads(batch.stdout), json.loads(svc.stdout)
    assert b["tnct"] == 30 and summary_core(s) == summary_core(b)


BROKEN = [
    ("no-module", "no_such_plugin_pkg:SPEC", "cannot be imported (ModuleNotFoundError: No module named"),
    ("no-attr", "cdc_demo_plugin:NOT_THERE", "cannot be imported (AttributeError"),
    ("not-a-spec", "cdc_demo_edge:GreedyEdge", "must name a ControllerSpec"),
    ("other-name", "cdc_demo_plugin:DEMO", "its ControllerSpec is named 'demo-pibt'"),
    ("broken-edge", "cdc_demo_plugin:BROKEN_EDGE", "edge class NoAct lacks act"),
]


@pytest.mark.parametrize("name, value, what", BROKEN, ids=[b[0] for b in BROKEN])
def test_a_broken_plugin_is_a_one_line_error_naming_it(name, value, what, tmp_path, monkeypatch, fresh_registry):
    monkeypatch.syspath_prepend(str(install(tmp_path / "site", {})))
    fake(monkeypatch, {name: value})
    assert name in CONTROLLERS  # listed: reading the entry points imports no plugin
    with pytest.raises(PluginError) as e:
        CONTROLLERS[name]
    msg = str(e.value)
    assert msg.startswith(f"controller: plugin {name!r} ({value}): ") and what in msg and "\n" not in msg, msg
    with pytest.raises(PluginError):  # and a run config naming it fails validation
        RunConfig(controller=name).validate()


CLOUD_BROKEN = [
    ("cloud-instance", "its cloud function must return a class, got object"),
    ("cloud-lacks", "cloud class GreedyEdge lacks mode, plan"),
    ("cloud-mode", "cloud class Modeless has mode 'replace', not one of override, residual"),
    ("cloud-missing", "its cloud class cannot be imported (ModuleNotFoundError"),
]


@pytest.mark.parametrize("name, what", CLOUD_BROKEN, ids=[b[0] for b in CLOUD_BROKEN])
def test_a_broken_cloud_side_is_named_when_first_wanted(name, what, tmp_path, monkeypatch, fresh_registry):
    monkeypatch.syspath_prepend(str(install(tmp_path / "site", {})))
    attr = name.upper().replace("-", "_")
    fake(monkeypatch, {name: f"cdc_demo_plugin:{attr}"})
    spec = CONTROLLERS[name]  # the cloud class is imported only when wanted (it may need torch)
    for use in (lambda: spec.cloud_mode, spec.make_cloud):
        with pytest.raises(PluginError) as e:
            use()
        msg = str(e.value)
        assert msg.startswith(f"controller: plugin {name!r}") and what in msg and "\n" not in msg, msg


def test_a_plugin_may_not_take_a_builtin_name(monkeypatch, fresh_registry):
    fake(monkeypatch, {"pibt": "cdc_demo_plugin:DEMO"})
    with pytest.raises(PluginError, match="plugin 'pibt' .*the name is a built-in controller's"):
        sorted(CONTROLLERS)


def test_the_cli_prints_a_broken_plugin_as_one_line(tmp_path):
    site = install(tmp_path / "site", {"broken-edge": "cdc_demo_plugin:BROKEN_EDGE"})
    env = {"PYTHONPATH": os.pathsep.join(p for p in (str(site), os.environ.get("PYTHONPATH")) if p)}
    r = run_cdc("run", "--controller", "broken-edge", "--steps", "1", env=env, cwd=tmp_path)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "plugin 'broken-edge'" in lines[0] and "lacks act" in lines[0]


def fake(monkeypatch, entries: dict[str, str]) -> None:
    eps = [importlib.metadata.EntryPoint(k, v, PLUGIN_GROUP) for k, v in entries.items()]
    monkeypatch.setattr(importlib.metadata, "entry_points",
                        lambda group=None, **_: eps if group == PLUGIN_GROUP else [])


def test_the_registry_is_the_project_table_when_no_plugin_is_installed(fresh_registry, monkeypatch):
    fake(monkeypatch, {})
    assert list(CONTROLLERS) == [s.name for s in controllers._ALL] and len(CONTROLLERS) == len(controllers._ALL)
