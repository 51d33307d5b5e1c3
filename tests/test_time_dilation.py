"""Time dilation with CPU-time accounting, and the overload report (docs/scale.md "Time dilation").

The service runs are small (12 agents, 2 edge processes, tens of steps) and bounded; CPU-bound
background processes are started and stopped by the test, by PID.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from services.bus.timing import EmuClock, StepTiming
from services.mapf.grid import ConfigError
from services.runner import scale_model
from services.runner.batch import run_batch
from services.runner.config import RunConfig, check_time_dilation
from services.runner.controllers import CONTROLLERS, PLUGIN_GROUP
from services.runner.service import run_service
from services.runner.timing_report import timing_report

from .conftest import run_cdc

pytestmark = pytest.mark.timeout(600)

CFG = dict(map="gen:random:16x16:0.1:seed=2", agents=12, seed=1, channel="ideal", rch=1.0, tau_ms=1000.0,
           edge_processes=2, mode="service")


# ------------------------------------------------------------------ the clock
def test_dilation_stretches_wall_deadlines_and_charges_transport_over_k():
    tm = StepTiming(tpkt=0.1, dilation=4.0)
    assert tm.emulated and tm.k == 4.0 and tm.period_ns == 400_000_000
    assert tm.deadline_ns(0, "ul") == 120_000_000  # 0.3 x T_pkt x K of wall time
    assert tm.deadline_s("ul") == pytest.approx(0.03)  # the deadline itself is emulated: 30 ms
    # a message sent at emulated 10 ms and 40 ms of wall in transit arrives at 10 + 40/4 = 20 ms
    assert tm.arrival_s(0.010, 1_000_000_000, 1_040_000_000) == pytest.approx(0.020)
    assert tm.on_time(0.030, "ul") and not tm.on_time(0.0301, "ul")
    plain = StepTiming(tpkt=0.1)
    assert not plain.emulated and plain.k == 1.0 and plain.deadline_ns(0, "ul") == 30_000_000
    assert plain.to_dict()["dilation"] is None
    assert not StepTiming(tpkt=0.1, dilation=2.0, lockstep=True).emulated


def test_emu_clock_charges_cpu_time_and_carries_an_overrun_into_the_next_step():
    c = EmuClock()
    c.begin(0, 0.005, 0.1)
    c.charge(0.002)
    assert c.arrive(0.004) == pytest.approx(0.007)  # arriving earlier than the clock does not move it back
    assert c.arrive(0.020) == pytest.approx(0.020)
    c.charge(0.130)  # the step's work ran over T_pkt: the next step starts when it finished
    c.begin(1, 0.001, 0.1)
    assert c.now == pytest.approx(0.050)
    with c.work():  # CPU time, not wall time: a sleep costs (almost) nothing
        time.sleep(0.02)
    assert c.now - 0.050 < 0.005 and c.wall_s >= 0.02


def test_time_dilation_values():
    assert check_time_dilation(None) is None and check_time_dilation("auto") == "auto"
    assert check_time_dilation("2.5") == 2.5 and check_time_dilation(3) == 3.0
    for bad in (0, -1, "0", "-2", "fast", float("nan"), float("inf"), 1e9, True, [2]):
        with pytest.raises(ConfigError, match=r"^time_dilation: must be a positive number \(at most 1000\) or 'auto'"):
            check_time_dilation(bad)


def test_auto_k_grows_with_the_load_and_fits_the_model_windows():
    k_idle = scale_model.auto_dilation(256, 64, 0.1, cores=2, background=0)
    k_busy = scale_model.auto_dilation(256, 64, 0.1, cores=2, background=3)
    assert k_busy > k_idle > 1
    for bg, k in ((0, k_idle), (3, k_busy)):
        assert not scale_model.predict(256, 64, 0.1, 2, bg, k)["overload"]
        assert scale_model.predict(256, 64, 0.1, 2, bg, k - scale_model.K_STEP)["overload"]  # the smallest
    assert scale_model.auto_dilation(12, 2, 0.1, cores=2, background=0) == 1.0
    big = RunConfig(map="gen:random:64x64:0.2:seed=1", agents=256, edge_processes=64, mode="service")
    assert scale_model.overload_warnings(big, cores=2, background=0)[0].startswith("overload predicted")
    assert scale_model.overload_warnings(RunConfig(**{**CFG, "agents": 12}), cores=2, background=0) == []


def test_the_hypervisors_steal_leaves_fewer_cores_and_auto_measures_it():
    """Steal (a virtual machine's vCPUs given to something else) is on no process's CPU clock but
    on every wall clock: the model gives the run what the hypervisor leaves of each core, and
    ``auto`` measures it with every core busy (its spinning children stopped by PID)."""
    idle = scale_model.predict(256, 64, 0.1, 2, 0.0, 10.0)
    stolen = scale_model.predict(256, 64, 0.1, 2, 0.0, 10.0, steal=0.2)
    assert stolen["fanout_ms"] == pytest.approx(idle["fanout_ms"] / 0.8, rel=1e-3) and stolen["steal"] == 0.2
    k, k_stolen = (scale_model.auto_dilation(256, 64, 0.1, 2, 0.0, steal=s) for s in (0.0, 0.2))
    assert k_stolen > k and not scale_model.predict(256, 64, 0.1, 2, 0.0, k_stolen, steal=0.2)["overload"]
    assert scale_model.predict(256, 64, 0.1, 2, 0.0, k_stolen - scale_model.K_STEP, steal=0.2)["overload"]
    assert scale_model.steal_share((10, 1000), (30, 1200)) == 0.1
    assert scale_model.steal_share((10, 1000), (10, 1000)) is None and scale_model.steal_share(None, (1, 2)) is None
    before = set(psutil.Process().children(recursive=True))
    share = scale_model.host_steal(seconds=0.3)
    assert 0.0 <= share <= scale_model.STEAL_CAP
    assert set(psutil.Process().children(recursive=True)) <= before  # every spinner stopped


def test_the_run_reports_the_hypervisors_steal():
    finals = {"channel": {"stats": {"steps": 10, "work_cpu_s": 0.01, "work_wall_s": 0.011}}, "_link": {}}
    world = {"clock_slips": [], "work_cpu_s": 0.01, "work_wall_s": 0.011}
    calm = list(enumerate([(0, 0), (1, 1000), (2, 2000), (3, 3000)], -1))
    r = timing_report(finals, world, 10, StepTiming().to_dict(), cores=2, runnable=[1], jiffies=calm)
    assert r["faithful"] and r["steal"] == {"share": 0.001, "p90": 0.001, "max": 0.001, "steps_high": 0,
                                            "high_steps": [], "samples": 4}
    stormy = list(enumerate([(0, 0), (1, 1000), (401, 2000), (402, 3000), None], -1))  # step 1 lost 40 %
    r = timing_report(finals, world, 10, StepTiming().to_dict(), cores=2, runnable=[1], jiffies=stormy)
    assert not r["faithful"] and "the hypervisor took 13.4 %" in r["reasons"][0] and "1 steps above 25 %" in \
        r["reasons"][0] and r["steal"]["max"] == 0.4 and r["steal"]["high_steps"] == [1]
    # with dilation it is stated, not a verdict (wall transits are charged / K)
    r = timing_report(finals, world, 10, StepTiming(dilation=3.0).to_dict(), cores=2, runnable=[1], jiffies=stormy)
    assert r["faithful"] and r["steal"]["share"] == 0.134
    assert timing_report(finals, world, 10, StepTiming().to_dict(), cores=2, runnable=[1])["steal"]["share"] is None


def test_overload_check_uses_autos_edge_window(monkeypatch):
    """Edges that exchange d2d must finish their fan-out by the d2d deadline: the pre-run check
    judges a K by the same window and edge cost as ``auto`` (one rule), so a K that fits the UL
    window but not the d2d window is an overload, and ``auto``'s K never is."""
    monkeypatch.setattr(scale_model, "edge_extra_ms", lambda cfg: 1.4)  # hybrid-plan's, measured at a soak's start
    cfg = RunConfig(map="gen:random:64x64:0.2:seed=1", agents=256, edge_processes=64, mode="service",
                    controller="hybrid-plan", time_dilation=10.0)
    assert scale_model.d2d_exchanged(cfg) and scale_model.edge_window(cfg) == (0.2, 1.4, "d2d")
    ul_only = scale_model.predict(256, 64, 0.1, 2, 0.0, 10.0, ul=0.3, edge_extra=1.4)
    d2d = scale_model.predict(256, 64, 0.1, 2, 0.0, 10.0, ul=0.2, edge_extra=1.4)
    assert not ul_only["overload"] and d2d["overload"]  # K = 10 sits between the two windows
    w = scale_model.overload_warnings(cfg, cores=2, background=0)
    assert len(w) == 1 and "against a d2d window of 200.0 ms" in w[0], w
    k = scale_model.auto_dilation(256, 64, 0.1, 2, 0.0, ul=0.2, edge_extra=1.4, margin=scale_model.D2D_MARGIN)
    assert k > 10 and w[0].endswith(f"K={k:g})")
    # the d2d window's fan-out gets the smaller share (a d2d payload is one more leg)
    assert k > scale_model.auto_dilation(256, 64, 0.1, 2, 0.0, ul=0.2, edge_extra=1.4)
    import dataclasses
    assert scale_model.overload_warnings(dataclasses.replace(cfg, time_dilation=k), cores=2, background=0) == []
    pibt = dataclasses.replace(cfg, controller="pibt")  # local-astar edges: no d2d, the UL window
    assert scale_model.edge_window(pibt)[::2] == (0.3, "UL")


def test_overload_flag_rules():
    finals = {"channel": {"stats": {"steps": 10, "work_cpu_s": 0.01, "work_wall_s": 0.05}}, "_link": {}}
    world = {"clock_slips": [], "work_cpu_s": 0.01, "work_wall_s": 0.011}
    wall = StepTiming().to_dict()
    r = timing_report(finals, world, 10, wall, cores=2, runnable=[1, 2, 1])
    assert not r["faithful"] and "channel" in r["reasons"][0] and r["roles"]["channel"]["stretch"] == 5.0
    finals["channel"]["stats"]["work_wall_s"] = 0.011
    assert timing_report(finals, world, 10, wall, cores=2, runnable=[1, 2, 1])["faithful"]
    r = timing_report(finals, world, 10, wall, cores=2, runnable=[5, 6, 7])
    assert not r["faithful"] and "runnable" in r["reasons"][0] and r["runnable"]["mean"] == 6.0
    dil = StepTiming(dilation=3.0).to_dict()  # with dilation, contention decides no deadline
    assert timing_report(finals, world, 10, dil, cores=2, runnable=[5, 6, 7])["faithful"]
    world["dilation_misses"] = 2
    r = timing_report(finals, world, 10, dil, cores=2, runnable=[1])
    assert not r["faithful"] and "K=3 is too small" in r["reasons"][0]
    # the table cdc run prints says so
    from services.runner.summary import format_summary

    s = {"map": "m", "agents": 1, "steps": 10, "seed": 0, "controller": "pibt", "mode": "service", "tnct": 3,
         "throughput": 0.3, "events": {"wall": 0, "vertex": 0, "edge": 0, "blocked": 0, "slip": 0, "waits": {}},
         "deadline_misses": 0, "wall_s": 1.0, "timing": r}
    assert "timing            NOT FAITHFUL (overloaded): 2 messages" in format_summary(s)
    s["timing"] = timing_report(finals, {**world, "dilation_misses": 0}, 10, dil, cores=2, runnable=[1])
    assert "timing            faithful (K=3)" in format_summary(s)


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize("value", ["0", "-1", "fast"])
def test_bad_time_dilation_is_a_one_line_cli_error(value):
    r = run_cdc("run", "--mode", "service", "--agents", "4", "--steps", "2", "--time-dilation", value, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cdc: error: time_dilation: must be a positive number"), r.stderr


def test_rest_time_dilation_422_and_overload_warning(tmp_path):
    import httpx

    from services.control_plane.serverproc import ServerProcess

    srv = ServerProcess(tmp_path / "runs", max_parallel=0).start()  # queued, never run
    try:
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            ok = {"map": "gen:random:16x16:0.1:seed=2", "agents": 4, "steps": 5, "mode": "service"}
            for bad in (0, -2, "fast", True, "0", 1e9, {"k": 2}):
                r = c.post("/experiments", json={**ok, "time_dilation": bad})
                assert r.status_code == 422, r.text
                assert r.json()["field"] == "time_dilation" and r.json()["detail"].startswith("time_dilation"), r.text
            for good in ("auto", 2, 1.5, None):
                r = c.post("/experiments", json={**ok, "time_dilation": good})
                assert r.status_code == 201, r.text
            assert r.json()["warnings"] == [] or r.json()["warnings"][0].startswith("overload predicted")
            big = {"map": "gen:random:64x64:0.2:seed=1", "agents": 256, "edge_processes": 64, "steps": 5,
                   "mode": "service"}
            r = c.post("/experiments", json=big)
            assert r.status_code == 201 and r.json()["warnings"][0].startswith("overload predicted"), r.text
            r = c.post("/experiments", json={**big, "time_dilation": "auto"})
            assert r.status_code == 201 and r.json()["warnings"] == [], r.text
    finally:
        srv.stop()


# ------------------------------------------------------------------ real runs
def test_dilation_equals_lockstep_when_no_deadline_binds(tmp_path):
    cfg = dict(CFG, controller="pibt", steps=30)
    lock = run_service(RunConfig(**cfg, lockstep=True), run_dir=tmp_path / "lock")
    dil = run_service(RunConfig(**cfg, time_dilation=4.0), run_dir=tmp_path / "dil")
    assert dil["deadline_misses"] == 0, (dil["deadline_breakdown"], dil["timing"])
    assert dil["tnct"] == lock["tnct"] == run_batch(RunConfig(**{**cfg, "mode": "batch"}))["tnct"]
    assert dil["packets"]["attempted"] == lock["packets"]["attempted"]
    tm = dil["timing"]
    assert tm["dilation"] == 4.0 and tm["faithful"], tm
    assert tm["steal"]["samples"] >= 2 and 0.0 <= tm["steal"]["share"] <= 1.0, tm["steal"]  # sampled every step
    assert {"world", "channel", "cloud", "edge"} <= set(tm["roles"])
    from mcap.reader import make_reader

    with open(dil["recording"], "rb") as f:
        records = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    meta = json.loads(records["timing"]["timing"])
    assert meta["faithful"] is True and meta["dilation"] == 4.0


BURN_MODULE = '''
import os
import time

from cloud_server.pibt_controller import PibtController
from edge_agent.local_astar import LocalAStar
from services.runner.controllers import ControllerSpec


class BurnPibt(PibtController):
    """PIBT's plan after burning CDC_TEST_BURN_MS of this thread's CPU time."""
    name = "burn-pibt"

    def plan(self, view):
        end = time.thread_time() + float(os.environ["CDC_TEST_BURN_MS"]) / 1e3
        while time.thread_time() < end:
            pass
        return super().plan(view)


BURN = ControllerSpec("burn-pibt", LocalAStar, lambda: BurnPibt, "PIBT burning a fixed CPU time per plan")
'''


def install_plugin(tmp_path, monkeypatch, module: str, source: str, entry: str, spec: str):
    """A controller plugin ``source`` installed as module ``module`` with the entry point ``entry``
    (-> ``module:spec``) in this test's site dir, visible to this process and to its children."""
    site = tmp_path / f"site-{module}"
    site.mkdir()
    (site / f"{module}.py").write_text(source)
    info = site / f"{module}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {module}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[{PLUGIN_GROUP}]\n{entry} = {module}:{spec}\n")
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (str(site), os.environ.get("PYTHONPATH")) if p))
    monkeypatch.setattr(CONTROLLERS, "_entry_points", None)
    monkeypatch.setattr(CONTROLLERS, "_plugins", {})
    return monkeypatch


@pytest.fixture
def burn_controller(tmp_path, monkeypatch):
    return install_plugin(tmp_path, monkeypatch, "cdc_burn_plugin", BURN_MODULE, "burn-pibt", "BURN")


@pytest.fixture
def cpu_hogs():
    """Three CPU-bound background processes for the test's duration (stopped by PID)."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(3)]
    time.sleep(0.5)
    yield [p.pid for p in procs]
    for p in procs:
        p.kill()
        p.wait(timeout=10)


def _burn_run(tmp_path, name, ms, dilation, steps=20):
    os.environ["CDC_TEST_BURN_MS"] = str(ms)
    s = run_service(RunConfig(**CFG, controller="burn-pibt", steps=steps, time_dilation=dilation),
                    run_dir=tmp_path / name)
    return s, s["deadline_breakdown"]["cloud_late"]


def _every_step_missed(s, cloud_late):
    """Every step missed; each one whose UL reached the cloud missed by its DL plan."""
    b = s["deadline_breakdown"]
    assert s["deadline_misses"] == s["steps"], (b, s["timing"])
    assert cloud_late >= s["steps"] - b["ul_late"] - b["grants_late"] - b["ul_not_sent"] and cloud_late > 0, \
        (b, s["timing"])


# X above the cloud deadline itself (60 ms of a 100 ms step): whatever the UL's timing, the DL plan
# is late every step; X = 5 ms fits the cloud window (30 ms) with room for the rest of the path.
ABOVE_MS, BELOW_MS = 65, 5


def test_cpu_burn_misses_exactly_the_deadlines_it_must_beside_three_cpu_hogs(tmp_path, burn_controller, cpu_hogs):
    above, late = _burn_run(tmp_path, "above", ABOVE_MS, "auto")
    k = above["timing"]["dilation"]
    assert k >= 2 and above["timing"]["time_dilation"]["requested"] == "auto", above["timing"]
    _every_step_missed(above, late)
    below, late = _burn_run(tmp_path, "below", BELOW_MS, "auto")
    assert late == 0 and below["deadline_misses"] == 0, (below["deadline_breakdown"], below["timing"])
    assert below["timing"]["faithful"], below["timing"]
    # the same hogs without dilation: the run is flagged, with the contention figures
    plain = run_service(RunConfig(**CFG, controller="pibt", steps=20), run_dir=tmp_path / "plain")
    tm = plain["timing"]
    assert not tm["faithful"] and tm["runnable"]["mean"] > tm["cores"], tm
    assert any("runnable" in r for r in tm["reasons"])


def test_cpu_burn_at_k1(tmp_path, burn_controller):
    above, late = _burn_run(tmp_path, "above", ABOVE_MS, 1.0)
    _every_step_missed(above, late)
    if scale_model.background_load() >= scale_model.host_cores():
        pytest.skip("host loaded by other jobs: the K = 1 'no miss' half needs an idle host")
    below, late = _burn_run(tmp_path, "below", BELOW_MS, 1.0)
    if late:  # one preemption on a shared box can cost one step's window at K = 1; a real overrun repeats
        below, late = _burn_run(tmp_path, "below-again", BELOW_MS, 1.0)
    assert late == 0, (below["deadline_breakdown"], below["timing"])


# ------------------------------------------------------------------ adaptive dilation
def test_wall_load_is_the_share_of_emulated_slack_the_wall_clock_used():
    tm = StepTiming(tpkt=0.1, dilation=10.0)
    t0 = 0
    # emulated 3 ms into the step; wall 150 ms of the UL's 300 ms wall window
    assert tm.wall_load(t0, 150_000_000, 0.003, "ul") == pytest.approx((0.15 - 0.03) / (0.3 - 0.03))
    assert tm.wall_load(t0, 1_000_000, 0.003, "ul") == 0.0  # the wall behind the emulated clock: no load
    assert tm.wall_load(t0, 10**9, 0.031, "ul") == 0.0  # late on the emulated clock: no K would help
    assert tm.at(12.5).k == 12.5 and tm.at(None) is tm and tm.at("x") is tm and tm.at(float("nan")) is tm
    assert StepTiming().at(3.0).dilation is None  # no dilation: no K to take


def test_governor_raises_at_once_and_falls_back_slowly_never_below_its_floor():
    from services.bus.timing import DilationGovernor as G

    g = G(floor=10.0, cap=40.0)
    assert [g.update(x) for x in (0.2, 0.5, 0.69)] == [10.0, 10.0, 10.0]  # below RAISE: unchanged
    assert g.update(0.9) == 20.0  # 10 x 0.9 / 0.45
    assert g.update(3.0) == 40.0  # capped
    assert g.update(float("nan")) == 40.0 and g.raised == 2
    ks = [g.update(0.1) for _ in range(G.CALM_STEPS * 12)]
    assert ks[G.CALM_STEPS - 2] == 40.0 and ks[G.CALM_STEPS - 1] == 28.0  # CALM_STEPS calm steps: one FALL
    assert ks == sorted(ks, reverse=True) and ks[-1] == 10.0 and min(ks) == 10.0  # down to the floor, not below
    g2 = G(floor=10.0, cap=40.0)
    for _ in range(G.CALM_STEPS - 1):
        g2.update(0.1)
    g2.update(0.5)  # one busier step (still below RAISE) resets the calm count
    assert g2.update(0.1) == 10.0 and g2.lowered == 0
    # the same loads, the same K's (no clock inside)
    loads = [0.1, 0.8, 0.3, 1.2, 0.05] * 50
    a, b = G(5.0, 20.0), G(5.0, 20.0)
    assert [a.update(x) for x in loads] == [b.update(x) for x in loads]
    # step 0's cold-start K: COLD_START x the floor, rounded up to the step, within the cap; it
    # leaves the governor's own K at the floor
    assert G(5.0, 20.0).cold_start() == 10.0 and G(5.0, 8.0).cold_start() == 8.0
    assert G(1.3, 5.0).cold_start() == 3.0 and G(1.3, 5.0).k == 1.3


def test_adaptive_dilation_config_and_flags():
    assert RunConfig(mode="service", time_dilation="auto").validate().adapts_dilation
    assert not RunConfig(mode="service", time_dilation=4.0).validate().adapts_dilation
    assert RunConfig(mode="service", time_dilation=4.0, adaptive_dilation=True).validate().adapts_dilation
    assert not RunConfig(mode="service", time_dilation="auto", adaptive_dilation=False).validate().adapts_dilation
    with pytest.raises(ConfigError, match="^adaptive_dilation: needs time_dilation"):
        RunConfig(mode="service", adaptive_dilation=True).validate()
    with pytest.raises(ConfigError, match="^adaptive_dilation: must be"):
        RunConfig(mode="service", time_dilation=2.0, adaptive_dilation="yes").validate()
    r = run_cdc("run", "--mode", "service", "--adaptive-dilation", "--steps", "1")
    assert r.returncode != 0 and "error: adaptive_dilation: needs" in r.stderr.strip().splitlines()[-1], r.stderr


SLEEP_MODULE = '''
import os
import time

from cloud_server.pibt_controller import PibtController
from edge_agent.local_astar import LocalAStar
from services.runner.controllers import ControllerSpec


class SleepAStar(LocalAStar):
    """local-astar after CDC_TEST_SLEEP_MS of wall time with no CPU: what a descheduled robot
    process (another process's turn on a shared core, the hypervisor's steal) looks like."""
    name = "sleep-astar"

    def act(self, obs):
        time.sleep(float(os.environ["CDC_TEST_SLEEP_MS"]) / 1e3)
        return super().act(obs)


SLEEP = ControllerSpec("sleep-pibt", SleepAStar, lambda: PibtController, "PIBT over edges that sleep each step")
'''


@pytest.fixture
def sleep_controller(tmp_path, monkeypatch):
    monkeypatch.setenv("CDC_TEST_SLEEP_MS", "45")
    return install_plugin(tmp_path, monkeypatch, "cdc_sleep_plugin", SLEEP_MODULE, "sleep-pibt", "SLEEP")


def test_adaptive_k_rises_when_the_wall_fan_out_outgrows_its_window(tmp_path, sleep_controller):
    """Edges lose 45 ms of wall time per step without using CPU: on time on the emulated clock,
    past the UL's 30 ms wall window at K = 1. A fixed K = 1 loses the exchange every step (not
    faithful); adaptive K rises after the first step that shows it and every later step's
    exchange goes through."""
    cfg = dict(CFG, controller="sleep-pibt", steps=30)
    fixed = run_service(RunConfig(**cfg, time_dilation=1.0), run_dir=tmp_path / "fixed")
    assert fixed["timing"]["dilation_misses"] > 0 and not fixed["timing"]["faithful"], fixed["timing"]
    assert sum(r["connected"] == cfg["agents"] for r in fixed["series"]) <= 2, fixed["series"]
    # every UL the edges sent is an attempt, however late it came (after the window, or after the
    # step's DLs had gone out: ul_after_step); an edge-step that sent none is a counted miss
    # (grants after its UL deadline: grants_missing; past it on the emulated clock: ul_not_sent)
    ul, b = fixed["packets"]["ul"], fixed["deadline_breakdown"]
    per_edge = cfg["agents"] // cfg["edge_processes"]
    assert ul["attempted"] == fixed["packets"]["attempted"], fixed["packets"]
    # (at most one edge-step short: the last step's UL may reach the channel after it stopped)
    assert 0 <= cfg["agents"] * cfg["steps"] - ul["attempted"] - per_edge * (b["grants_missing"] + b["ul_not_sent"]) \
        <= per_edge, (ul, b)
    assert fixed["deadline_misses"] >= cfg["steps"] - 2, (b, fixed["deadline_misses"])
    # the exchange is lost on most edge-steps: its ULs late, or never sent (how the two split depends
    # on when each edge's grants came, i.e. on the host's scheduling)
    assert ul["lost_deadline"] + per_edge * (b["grants_missing"] + b["ul_not_sent"]) \
        >= cfg["steps"] * cfg["agents"] // 2, (ul, b)
    assert ul["delivered"] <= 2 * cfg["agents"], ul
    ad = run_service(RunConfig(**cfg, time_dilation=1.0, adaptive_dilation=True), run_dir=tmp_path / "adaptive")
    a = ad["timing"]["adaptive"]
    assert a["k_start"] == 1.0 and 2.0 <= a["k_max"] <= 4.0 and a["raised"] >= 1, a
    assert a["k_cold"] == 2.0 and ad["series"][0]["dilation"] == 2.0, a  # step 0 at the cold-start K
    assert a["steps_above_start"] >= cfg["steps"] - 2 and a["wall_load"]["max"] >= 1.0, a  # rose after step 0
    assert all(r["connected"] == cfg["agents"] for r in ad["series"][2:]), ad["series"]
    assert ad["deadline_misses"] <= 2, (ad["deadline_breakdown"], ad["timing"])
    assert ad["timing"]["roles"] and "adaptive" in badge_line(ad["timing"])


def badge_line(timing):
    from services.runner.timing_report import badge

    timing = dict(timing, faithful=True)  # (the badge's K part, whatever the verdict)
    return badge(timing)


def test_transport_ends_at_the_routers_stamp_not_at_the_receivers_wait_for_a_core():
    """The receiver's wait for a core after the router passed a message on is contention, not
    transport: an emulated arrival is charged to the router's stamp (services/bus/node.py)."""
    from services.bus.node import router_ns

    class Stamp:
        def __init__(self, ns):
            self.ns = ns

        def get_time_as_ntp64(self):
            ns = self.ns

            class N:
                def as_nanos(self):
                    return ns
            return N()

    class Sample:
        def __init__(self, ts):
            self.timestamp = ts

    assert router_ns(Sample(Stamp(1_000)), 5_000) == 1_000
    assert router_ns(Sample(Stamp(9_000)), 5_000) == 5_000  # never after the receive itself
    assert router_ns(Sample(None), 5_000) == 5_000  # unstamped: the receive time
    tm = StepTiming(tpkt=0.1, dilation=10.0)
    # sent at 0 (emulated 2 ms), stamped by the router 1 ms later, received 200 ms later
    assert tm.arrival_s(0.002, 0, router_ns(Sample(Stamp(1_000_000)), 200_000_000)) == pytest.approx(0.0021)


def test_a_real_stamp_is_what_the_router_puts_on_a_sample():
    import threading

    from services.bus.node import router_ns
    from services.bus.session import client, open_router

    r, ep = open_router()
    a, b = client(ep), client(ep)
    got, done = [], threading.Event()
    sub = b.declare_subscriber("cdc-test/stamp", lambda s: (got.append((router_ns(s, time.time_ns()), time.time_ns())),
                                                           done.set()))
    try:
        time.sleep(0.3)
        t0 = time.time_ns()
        a.put("cdc-test/stamp", b"x")
        assert done.wait(5)
        stamp, recv = got[0]
        assert t0 <= stamp <= recv, (t0, stamp, recv)
    finally:
        sub.undeclare()
        for s in (a, b, r):
            s.close()
