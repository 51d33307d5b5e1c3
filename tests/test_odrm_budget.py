"""odrm-astar's expansion budget: the ODrM* search stops at exactly its count, the budget is shared
over the deepening windows, more of it never solves fewer windows, and a run under it is the same
whatever else the machine is doing (the issue's "identical TNCT beside a CPU-bound load")."""
from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest

from cloud_server.odrm_astar import DEFAULT_EXPANSIONS, OdrmAStar
from services.mapf import odrm
from services.mapf.grid import ConfigError
from services.mapf.heuristics import DistanceCache
from services.mapf.maps import random_map
from services.runner.batch import BatchRun
from services.runner.config import RunConfig


def _cluster():
    """Ten agents on a 6 x 6 open patch, each heading for the opposite side: a dense joint problem
    (windows W = 1, 2, 3 take 2, 3 and 126 expansions at epsilon 1)."""
    grid = random_map(6, 6, 0.0, seed=0)
    cache = DistanceCache(grid)
    starts = [0, 1, 2, 3, 4, 5, 6, 11, 12, 17]
    goals = [35, 34, 33, 32, 31, 30, 29, 24, 23, 18]
    dists = [cache.field(g).tolist() for g in goals]
    return odrm.moves_table(grid.neighbors), dists, starts, goals


def test_the_search_stops_at_exactly_the_expansion_count():
    moves, dists, starts, goals = _cluster()
    full = odrm.solve(moves, dists, starts, goals, horizon=3, epsilon=1.0)
    assert full.status == "solved"
    need = full.expansions
    assert need > 100, need  # the instance is a real search, not a one-expansion answer
    # exactly the expansions the search needs: the same solution
    same = odrm.solve(moves, dists, starts, goals, horizon=3, epsilon=1.0, max_expansions=need)
    assert (same.status, same.expansions, same.paths, same.cost) == ("solved", need, full.paths, full.cost)
    for budget in (1, 10, need // 2, need - 1):
        r = odrm.solve(moves, dists, starts, goals, horizon=3, epsilon=1.0, max_expansions=budget)
        assert r.status in ("partial", "timeout") and r.timed_out, (budget, r.status)
        assert r.expansions == budget
        # deterministic: the same count gives the same anytime answer
        again = odrm.solve(moves, dists, starts, goals, horizon=3, epsilon=1.0, max_expansions=budget)
        assert (again.status, again.paths, again.expansions) == (r.status, r.paths, r.expansions)
    # no expansion at all: the search stops before its first one ("timeout": no step planned, or the
    # one-step fallback assembled from the agents' own policies)
    r0 = odrm.solve(moves, dists, starts, goals, horizon=3, epsilon=1.0, max_expansions=0)
    assert r0.status in ("partial", "timeout") and r0.expansions == 0
    with pytest.raises(ValueError, match="^max_expansions: "):
        odrm.solve(moves, dists, starts, goals, max_expansions=-1)


def test_deepening_shares_one_expansion_budget_over_its_windows():
    moves, dists, starts, goals = _cluster()
    free = odrm.solve_deepening(moves, dists, starts, goals, horizon=3, epsilon=1.0)
    assert free.status == "solved" and free.horizon == 3
    per_window = [odrm.solve(moves, dists, starts, goals, horizon=w, epsilon=1.0).expansions for w in (1, 2, 3)]
    assert free.expansions == sum(per_window)
    # a budget that covers windows 1 and 2 and half of 3: window 2's plan, exactly the budget spent
    budget = per_window[0] + per_window[1] + per_window[2] // 2
    r = odrm.solve_deepening(moves, dists, starts, goals, horizon=3, epsilon=1.0, max_expansions=budget)
    w2 = odrm.solve(moves, dists, starts, goals, horizon=2, epsilon=1.0)
    assert (r.status, r.horizon, r.paths) == ("solved", 2, w2.paths)
    assert r.expansions == budget
    # less than window 1 needs: its partial plan, the whole budget spent on it
    r1 = odrm.solve_deepening(moves, dists, starts, goals, horizon=3, epsilon=1.0, max_expansions=per_window[0] - 1)
    assert r1.status in ("partial", "timeout") and r1.horizon == 1 and r1.expansions == per_window[0] - 1


def _captured_windows(n_agents=48, steps=24):
    """The ODrM* instances odrm-astar meets in a short episode (solve_deepening's arguments)."""
    seen = []
    orig = odrm.solve_deepening

    def capture(moves, dists, starts, goals, ext=(), **kw):
        seen.append((moves, [list(d) for d in dists], list(starts), list(goals), [list(p) for p in ext],
                     kw["horizon"], kw["epsilon"]))
        return orig(moves, dists, starts, goals, ext, **kw)

    odrm.solve_deepening = capture
    try:
        BatchRun(RunConfig(map="gen:maze:24x24:2:seed=2", agents=n_agents, steps=steps, seed=0,
                           controller="odrm-astar", channel="ideal", rch=1.0).validate()).run()
    finally:
        odrm.solve_deepening = orig
    return seen


def test_more_expansions_never_solve_fewer_windows():
    windows = _captured_windows()
    assert len(windows) >= 10
    budgets = (20, 100, 500, 2500)
    depth = np.zeros((len(budgets), len(windows)), int)  # the window W solved (0: none)
    for b, budget in enumerate(budgets):
        for i, (moves, dists, starts, goals, ext, horizon, eps) in enumerate(windows):
            r = odrm.solve_deepening(moves, dists, starts, goals, ext, horizon=horizon, epsilon=eps,
                                     max_expansions=budget)
            assert r.expansions <= budget
            depth[b, i] = r.horizon if r.status == "solved" else 0
    # window by window, a larger budget solves at least as deep; in all, strictly more at each step up
    assert (np.diff(depth, axis=0) >= 0).all(), depth
    solved = (depth > 0).sum(axis=1)
    full = (depth == 4).sum(axis=1)
    assert (np.diff(solved) >= 0).all() and solved[-1] > solved[0], solved
    assert full[-1] > full[0], full


def _run(cfg: RunConfig) -> tuple[int, list, dict]:
    actions = []
    run = BatchRun(cfg)
    s = run.run(lambda rec: actions.append(rec.actions.copy()))
    return int(s["tnct"]), actions, run.link.cloud.summary()["odrm"]


def test_expansion_budget_gives_identical_runs_beside_a_cpu_bound_load():
    # a budget that binds on this instance (ODrM* is cut short at 28 of the 32 steps), so a budget
    # that depended on the load would show it
    cfg = RunConfig(map="gen:maze:24x24:2:seed=2", agents=64, steps=32, seed=3, controller="odrm-astar",
                    rch=1.0, odrm_budget="expansions", odrm_expansions=60).validate()
    quiet_tnct, quiet_actions, quiet = _run(cfg)
    assert quiet["timeouts"] >= 16 and quiet["budget"] == "60 expansions", quiet
    hogs = []
    try:
        for _ in range(2):  # as many CPU-bound processes as this machine has cores
            hogs.append(subprocess.Popen([sys.executable, "-c", "while True: pass"]))
        time.sleep(0.5)
        assert all(h.poll() is None for h in hogs)
        loaded_tnct, loaded_actions, loaded = _run(cfg)
        assert all(h.poll() is None for h in hogs)  # the load lasted the whole run
    finally:
        for h in hogs:
            os.kill(h.pid, 9)
            h.wait()
    assert loaded_tnct == quiet_tnct
    assert len(loaded_actions) == len(quiet_actions) == 32
    assert all(np.array_equal(a, b) for a, b in zip(loaded_actions, quiet_actions))
    assert loaded["timeouts"] == quiet["timeouts"] and loaded["no_plan"] == quiet["no_plan"]


def test_the_budget_reaches_the_controller_and_is_checked():
    assert RunConfig().odrm_budget == "expansions" and RunConfig().odrm_expansions == DEFAULT_EXPANSIONS
    assert OdrmAStar().budget == "expansions" and OdrmAStar().expansions == DEFAULT_EXPANSIONS
    from services.runner.controllers import CONTROLLERS

    ctl = CONTROLLERS["odrm-astar"].make_cloud(RunConfig(controller="odrm-astar", odrm_budget="wall",
                                                         odrm_expansions=77, tau_ms=5.0).validate())
    assert (ctl.budget, ctl.expansions, ctl.tau_s) == ("wall", 77, 0.005)
    for bad, field in (({"odrm_budget": "cpu"}, "odrm_budget"), ({"odrm_expansions": 0}, "odrm_expansions"),
                       ({"odrm_expansions": -5}, "odrm_expansions"), ({"odrm_expansions": 2.5}, "odrm_expansions"),
                       ({"odrm_expansions": True}, "odrm_expansions")):
        with pytest.raises(ConfigError, match=f"^{field}: "):
            RunConfig(**bad).validate()
    with pytest.raises(ValueError, match="^odrm_budget: "):
        OdrmAStar(budget="cpu")
    # the stored config (and so a sweep's cell, a recording, a summary) carries the budget
    d = RunConfig().to_dict()
    assert d["odrm_budget"] == "expansions" and d["odrm_expansions"] == DEFAULT_EXPANSIONS


@pytest.mark.parametrize("argv,field", [
    (["run", "--steps", "1", "--controller", "odrm-astar", "--odrm-budget", "cpu"], "odrm_budget"),
    (["run", "--steps", "1", "--controller", "odrm-astar", "--odrm-expansions", "0"], "odrm_expansions"),
    (["run", "--steps", "1", "--controller", "odrm-astar", "--odrm-expansions", "-4"], "odrm_expansions"),
    (["bench", "odrm", "--odrm-expansions", "0"], "--odrm-expansions"),
    (["bench", "pibt", "--odrm-budget", "cpu"], "--odrm-budget"),
])
def test_cli_bad_budget_exit_2(argv, field):
    p = subprocess.run([sys.executable, "-m", "services.cli", *argv], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == [p.stderr.strip()]
    assert p.stderr.startswith(f"cdc: error: {field}: ")
