"""The cloud process's loop (cloud_server/process.py) driven message by message, no bus: the
goals' distance fields are filled when the goals arrive (before the delivered UL), so the plan
computes none, and under time dilation the plan's emulated start waits for that work."""
from __future__ import annotations

import queue
import time

import numpy as np
import pytest

from cloud_server.pibt_controller import PibtController
from cloud_server.process import run_cloud
from services.bus import packets
from services.bus.keys import Keys
from services.bus.schemas import Kind
from services.bus.timing import StepTiming
from services.mapf.maps import resolve_map

pytestmark = pytest.mark.timeout(120)

GRID = resolve_map("gen:random:16x16:0.1:seed=1", None)
N = 6


class FakeNode:
    """What run_cloud uses of a Node: it feeds the queued messages, then a quit."""

    keys = Keys("unit")
    bad_messages = 0

    def __init__(self, items):
        self.q = queue.Queue()
        for it in items:
            self.q.put(it)
        self.sent = []

    def subscribe(self, key):
        pass

    def declare(self, *keys):
        pass

    def announce(self, name=None):
        pass

    def get(self, timeout):
        try:
            return self.q.get(timeout=timeout)
        except queue.Empty:
            return Kind.CONTROL, {"cmd": "quit"}, time.time_ns(), ""

    def publish(self, key, kind, **fields):
        self.sent.append((kind, fields))


class CountingPibt(PibtController):
    """PIBT that records how many BFS fields its cache computed during each plan."""

    def reset(self, grid, num_agents, cache, seed):
        self.cache, self.bfs_in_plan = cache, []
        super().reset(grid, num_agents, cache, seed)

    def plan(self, view):
        before = self.cache.computed
        out = super().plan(view)
        self.bfs_in_plan.append(self.cache.computed - before)
        return out


def _step_messages(t, t0_ns, sent_ns, emu_ul_s):
    free = np.flatnonzero(~GRID.obstacles.ravel())
    pos, goals = free[:N], free[-N:]
    ul = {i: packets.encode_ul(t, i, divmod(int(pos[i]), GRID.width), [], np.zeros((0, 2), np.int64))
          for i in range(N)}
    return [
        (Kind.GOALS, {"k": "goals", "t": t, "t0": t0_ns, "goals": goals}, t0_ns, ""),
        (Kind.ULRX, {"k": "ulrx", "t": t, "packets": ul, "answer": np.arange(N), "emu_s": emu_ul_s,
                     "sent_ns": sent_ns}, sent_ns, ""),
    ]


@pytest.mark.parametrize("dilated", [False, True])
def test_goal_fields_are_filled_on_arrival_and_the_plan_computes_none(dilated):
    now = time.time_ns()
    timing = StepTiming(tpkt=0.1, dilation=12.0) if dilated else None
    ctl = CountingPibt()
    node = FakeNode(_step_messages(0, now, now, 0.0))  # the UL "arrives" at emulated 0: earlier than the fields
    stats = run_cloud(node, ctl, GRID, N, seed=0, steps=1, timing=timing)
    assert stats["steps"] == 1 and ctl.bfs_in_plan == [0]  # every field was there before the plan
    assert stats["fields_cpu_s"] > 0
    (kind, dltx), = node.sent
    assert kind == Kind.DLTX and len(dltx["packets"]) > 0
    if dilated:
        # the plan started no earlier than the fields were done, and then spent its own CPU
        assert dltx["emu_s"] >= stats["fields_cpu_s"] + dltx["compute_s"] - 1e-9


def test_goals_whose_fields_were_done_before_the_step_began_cost_the_plan_no_time():
    """Step 0's goals come before the run's clock starts (the world's ``_clock``): with the
    fields done before t0, the plan starts at the UL's arrival and spends only its own CPU."""
    now = time.time_ns()
    t0 = now + int(5e9)  # the step begins well after the fields are done
    timing = StepTiming(tpkt=0.1, dilation=12.0)
    ctl = CountingPibt()
    node = FakeNode(_step_messages(0, t0, t0, 0.03))  # the UL arrives at emulated 30 ms
    stats = run_cloud(node, ctl, GRID, N, seed=0, steps=1, timing=timing)
    assert stats["fields_cpu_s"] > 0 and ctl.bfs_in_plan == [0]
    (kind, dltx), = node.sent
    assert dltx["emu_s"] == pytest.approx(0.03 + dltx["compute_s"], abs=1e-9)


WARM_SCRIPT = '''
import sys
import numba
import numpy as np
from cloud_server.core import dl_packets
from cloud_server.process import _warm
from services.mapf.controller import CloudView
from services.mapf.env import EnvConfig, LifelongEnv
from services.mapf.heuristics import DistanceCache
from services.mapf.maps import resolve_map
from services.runner.config import RunConfig
from services.runner.controllers import CONTROLLERS

name = sys.argv[1]
cfg = RunConfig(map="gen:random:24x24:0.15:seed=3", agents=40, steps=4, seed=1, controller=name).validate()
grid = resolve_map(cfg.map, None)
env = LifelongEnv(grid, EnvConfig(agents=40, steps=4, seed=1))
ctl = CONTROLLERS[name].make_cloud(cfg)
_warm(ctl)
ctl.reset(grid, 40, DistanceCache(grid), 1)

def signatures():
    out = {}
    for mod_name, mod in list(sys.modules.items()):
        if mod_name.startswith(("services", "cloud_server")):
            for k, v in list(vars(mod).items()):
                if isinstance(v, numba.core.registry.CPUDispatcher):
                    out[mod_name + "." + k] = set(map(str, v.signatures))
    return out

before = signatures()
n = 40
view = CloudView(t=0, positions=env.pos.copy(), last_seen=np.zeros(n, np.int64), goals=env.goals.copy(),
                 reported=np.ones(n, bool), answer=np.ones(n, bool), intents=np.zeros(n, np.int64))
dl_packets(0, ctl, view, {})
after = signatures()
print(sorted(k for k, v in after.items() if v - before.get(k, set())))
'''


@pytest.mark.parametrize("name", ["pibt", "hybrid-plan", "odrm-astar", "reserve-astar"])
def test_the_warm_up_compiles_every_kernel_a_real_plan_calls(name, tmp_path):
    """The cloud plans once on a 4x4 map before it announces itself (process._warm) so that step
    0's plan compiles nothing against its deadline: a real plan afterwards adds no numba
    signature. (hybrid-plan's warm view had no intents, so its PIBT never ran and step 0's plan
    loaded pibt_best_of, late in every soak.) A fresh interpreter per controller."""
    import subprocess
    import sys

    script = tmp_path / "warm.py"
    script.write_text(WARM_SCRIPT)
    out = subprocess.run([sys.executable, str(script), name], capture_output=True, text=True, timeout=110)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout
