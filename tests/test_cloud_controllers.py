"""The cloud controllers (odrm-astar, pibt, reserve-astar): legal actions under the execution mask,
belief-only inputs (unknown and unanswered agents), eq. (14)'s split between A* and ODrM* moves,
per-step reports, the registry and batch runner, expert demonstrations and the planner benchmarks."""
from __future__ import annotations

import json

import numpy as np
import pytest

from cloud_server.odrm_astar import DEFAULT_EXPANSIONS, OdrmAStar
from cloud_server.pibt_controller import PibtController
from cloud_server.reservation import ReservationPlanner
from edge_agent.local_astar import LocalAStar
from services.mapf.conflicts import believed_unique, predicted_conflicts, shortest_moves, step_conflicts
from services.mapf.controller import CloudView, combine, select_actions
from services.mapf.env import EnvConfig, LifelongEnv
from services.mapf.heuristics import DistanceCache
from services.mapf.maps import maze_map, random_map

from .conftest import run_cdc

CONTROLLERS = {"odrm-astar": OdrmAStar, "pibt": PibtController, "reserve-astar": ReservationPlanner}


def _episode(grid, ctl, n, steps, seed, share=1.0, unknown=0.0, eps=(0.05, 0.05, 0.0), check=True):
    """Ideal channel: a random share of agents answered each step, some positions unknown."""
    env = LifelongEnv(grid, EnvConfig(agents=n, steps=steps, seed=seed, eps=eps))
    ctl.reset(grid, n, DistanceCache(grid), seed)
    local = LocalAStar()
    local.reset(grid, np.arange(n), env.cache, seed)
    rng = np.random.default_rng(seed)
    while not env.done:
        obs = env.observe()
        answer = rng.random(n) < share
        pos = np.where((rng.random(n) < unknown) & ~answer, -1, obs.positions)
        view = CloudView(env.t, pos, np.full(n, env.t), obs.goals.copy(), answer.copy(), answer.copy())
        logits = ctl.plan(view)
        assert logits.shape == (n, 5) and logits.dtype == np.float32
        if check:
            rows = np.flatnonzero(answer)
            intended = np.argmax(logits[rows], axis=1)
            assert obs.mask[rows, intended].all()  # the cloud's action is legal under the mask
            assert (select_actions(logits, obs.mask)[rows] == intended).all()
        final = combine(local.act(obs), logits, answer, ctl.mode)
        env.step(select_actions(final, obs.mask))
    return env


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
@pytest.mark.parametrize("share,unknown", [(1.0, 0.0), (0.5, 0.3)])
def test_controllers_respect_the_legality_mask(name, share, unknown):
    for grid in (random_map(20, 20, 0.2, seed=2), maze_map(17, 17, 1, seed=4)):
        ctl = CONTROLLERS[name](tau_ms=5.0)
        assert ctl.mode == "override" and ctl.name == name
        env = _episode(grid, ctl, 40, 24, seed=3, share=share, unknown=unknown)
        assert env.t == 24


def test_shortest_moves_and_conflicts():
    grid = random_map(12, 12, 0.0, seed=0)
    cache = DistanceCache(grid)
    pos = np.array([0, 2], np.int64)
    goals = np.array([2, 0], np.int64)
    dist = cache.stack(goals)
    a = shortest_moves(grid.neighbors, dist, pos)
    nxt = grid.neighbors[pos, a]
    assert list(nxt) == [1, 1]  # both step towards each other: a vertex conflict on cell 1
    assert list(step_conflicts(pos, nxt, grid.size)) == [1]
    # a swap
    pos2 = np.array([0, 1], np.int64)
    assert set(step_conflicts(pos2, np.array([1, 0]), grid.size)) == {0, 1}
    # two steps ahead: agents 4 apart head-on meet at step 2
    pos3 = np.array([0, 4], np.int64)
    d3 = cache.stack(np.array([4, 0]))
    first = grid.neighbors[pos3, shortest_moves(grid.neighbors, d3, pos3)]
    assert len(predicted_conflicts(grid.neighbors, d3, pos3, first, lookahead=1)) == 0
    assert 2 in predicted_conflicts(grid.neighbors, d3, pos3, first, lookahead=2)


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_stale_beliefs_sharing_a_cell_do_not_break_a_controller(name):
    grid = random_map(12, 12, 0.0, seed=0)
    ctl = CONTROLLERS[name](tau_ms=5.0)
    ctl.reset(grid, 4, DistanceCache(grid), 0)
    pos = np.array([13, 13, 40, -1], np.int64)  # agents 0 and 1 believed in one cell (one report is stale)
    seen = np.array([3, 5, 5, -1], np.int64)
    goals = np.array([100, 20, 70, 5], np.int64)
    answer = np.array([True, True, True, True])
    logits = ctl.plan(CloudView(6, pos, seen, goals, answer, answer))
    assert logits.shape == (4, 5) and np.isfinite(logits).all()
    assert believed_unique(pos, seen).tolist() == [False, True, True, False]


def test_odrm_astar_plans_only_connected_agents_in_conflict_windows():
    grid = random_map(30, 30, 0.0, seed=0)
    w = grid.width
    ctl = OdrmAStar(tau_ms=50.0)
    n = 4
    ctl.reset(grid, n, DistanceCache(grid), 0)
    # agents 0 and 1 head-on (a conflict); agent 2 near them but not answered; agent 3 far away
    pos = np.array([5 * w + 5, 5 * w + 6, 6 * w + 8, 25 * w + 25], np.int64)
    goals = np.array([5 * w + 12, 5 * w + 0, 6 * w + 8 + 3, 25 * w + 29], np.int64)
    answer = np.array([True, True, False, True])
    view = CloudView(0, pos, np.zeros(n, np.int64), goals, answer, answer)
    logits = ctl.plan(view)
    rep = ctl.step_report()
    assert rep["odrm_ran"] and rep["windows"] >= 1 and rep["planned"] == 2 and rep["status"] == "solved"
    a = np.argmax(logits, axis=1)
    nxt = grid.neighbors[pos, a]
    assert nxt[0] != nxt[1] and not (nxt[0] == pos[1] and nxt[1] == pos[0])  # conflict resolved
    assert a[3] == 4  # the far agent follows its A* move (right)
    s = ctl.summary()["odrm"]
    assert s["steps"] == 1 and s["ran"] == 1 and s["timeouts"] == 0


def test_odrm_astar_avoids_the_predicted_move_of_an_unconnected_agent():
    grid = random_map(10, 10, 0.0, seed=0)
    w = grid.width
    ctl = OdrmAStar(tau_ms=50.0)
    ctl.reset(grid, 2, DistanceCache(grid), 0)
    # agent 1 (not answered) moves right into cell (2, 3); agent 0 wants to move down into it
    pos = np.array([1 * w + 3, 2 * w + 2], np.int64)
    goals = np.array([8 * w + 3, 2 * w + 9], np.int64)
    answer = np.array([True, False])
    logits = ctl.plan(CloudView(0, pos, np.zeros(2, np.int64), goals, answer, answer))
    assert ctl.step_report()["planned"] == 1
    assert grid.neighbors[pos[0], np.argmax(logits[0])] != 2 * w + 3


def test_odrm_astar_beats_local_astar_on_a_dense_map():
    grid = random_map(32, 32, 0.2, seed=1)
    n, steps = 64, 96
    odrm = _episode(grid, OdrmAStar(), n, steps, seed=0, check=False).episode.completed
    env = LifelongEnv(grid, EnvConfig(agents=n, steps=steps, seed=0))
    loc = LocalAStar()
    loc.reset(grid, np.arange(n), env.cache, 0)
    while not env.done:
        obs = env.observe()
        env.step(select_actions(loc.act(obs), obs.mask))
    assert odrm > env.episode.completed


def test_registry_and_batch_runner_with_an_ideal_channel():
    from services.runner.batch import run_batch
    from services.runner.config import RunConfig
    from services.runner.controllers import CONTROLLERS as REG

    # Every one of the 12 x 40 exchanges succeeds on the ideal channel at r_ch = 1, so each cloud
    # planner sees every agent at every step. What that must give, whatever the numbers:
    # - planners that coordinate all agents leave the world kernel few vertex and edge conflicts to
    #   resolve (only the stochastic kernel's slips cause them), against the many of local-astar,
    #   whose robots plan alone (measured: 59 for local-astar, 2 to 4 for each planner);
    # - PIBT and ODrM* turn that into more completed tasks than local-astar; reserve-astar's
    #   prioritized reservations make robots wait for each other (blocked 71 times, 9 for
    #   local-astar) and need not.
    base = dict(map="gen:random:16x16:0.1:seed=2", agents=12, steps=40, seed=1, channel="ideal", rch=1.0,
                tau_ms=1000.0)
    runs = {name: run_batch(RunConfig(controller=name, **base)) for name in
            ("local-astar", "odrm-astar", "pibt", "reserve-astar")}
    conflicts = {k: s["events"]["vertex"] + s["events"]["edge"] for k, s in runs.items()}
    for name in ("odrm-astar", "pibt", "reserve-astar"):
        assert name in REG
        s = runs[name]
        assert s["steps"] == 40 and s["packets"]["attempted"] == s["packets"]["delivered"] == 12 * 40
        assert conflicts[name] * 4 <= conflicts["local-astar"], conflicts
    assert min(runs["pibt"]["tnct"], runs["odrm-astar"]["tnct"]) > runs["local-astar"]["tnct"], \
        {k: s["tnct"] for k, s in runs.items()}
    assert runs["reserve-astar"]["events"]["blocked"] > 2 * runs["local-astar"]["events"]["blocked"]
    # A regression pin besides: the batch runner is deterministic for the seed (ODrM*'s default
    # expansion budget never cuts a solve on this instance, nor did tau_ms = 1000 when it was the budget), and these are its TNCTs at this configuration, recorded
    # when the test was written (local-astar 25). A change in the kernel's draws, the goal stream or
    # a planner shows here first; a deliberate one updates them and says why in its commit.
    pinned = {"local-astar": 25, "odrm-astar": 28, "pibt": 30, "reserve-astar": 23}
    assert {k: s["tnct"] for k, s in runs.items()} == pinned


def test_expert_demonstrations(tmp_path):
    out = tmp_path / "demo.npz"
    r = run_cdc("expert", "--controller", "pibt", "--map", "gen:random:12x12:0.1:seed=3", "--agents", "8",
                "--episodes", "2", "--steps", "10", "--out", out, "--quiet")
    assert r.returncode == 0, r.stderr
    d = np.load(out)
    m = 2 * 10 * 8
    assert d["fov"].shape == (m, 3, 7, 7) and d["mask"].shape == (m, 5) and d["action"].shape == (m,)
    assert d["mask"][np.arange(m), d["action"]].all()  # every recorded action is legal under its mask
    assert set(np.unique(d["episode"])) == {0, 1} and d["step"].max() == 9
    assert (np.bincount(d["agent"]) == 20).all()
    meta = json.loads(str(d["meta"]))
    assert meta["controller"] == "pibt" and meta["seeds"] == [0, 1]
    # replaying the recorded actions reproduces the expert's episode (same seed, same legality mask)
    from services.mapf.maps import resolve_map

    grid = resolve_map("gen:random:12x12:0.1:seed=3")
    env = LifelongEnv(grid, EnvConfig(agents=8, steps=10, seed=0))
    for t in range(10):
        obs = env.observe()
        sel = (d["episode"] == 0) & (d["step"] == t)
        assert np.array_equal(obs.mask, d["mask"][sel]) and np.array_equal(obs.fov, d["fov"][sel])
        env.step(d["action"][sel])
    assert env.episode.completed == d["tnct"][0]
    # the ODrM* expert and a bad flag
    out2 = tmp_path / "odrm.npz"
    r = run_cdc("expert", "--controller", "odrm", "--map", "gen:random:12x12:0.1:seed=3", "--agents", "8",
                "--steps", "6", "--out", out2, "--quiet")
    assert r.returncode == 0, r.stderr
    assert np.load(out2)["action"].shape == (48,)
    r = run_cdc("expert", "--controller", "pibt", "--agents", "4", "--episodes", "0", "--out", tmp_path / "x.npz")
    assert r.returncode == 2 and "episodes" in r.stderr


def test_bench_planners_smoke(tmp_path):
    png = tmp_path / "scaling.png"
    from services.experiments.stats import mean_ci95

    # odrm-astar under its default expansion budget: deterministic, whatever the machine's load
    r = run_cdc("bench", "odrm", "--maps", "gen:random:16x16:0.2:seed=1", "--agents", "12", "--seeds", "2",
                "--steps", "12", "--rch", "0.5,1", "--scaling-agents", "12", "--scaling-seeds", "1",
                "--plot", png, "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert len(res["tnct"]) == 1 and len(res["scaling"]) == 2 and png.stat().st_size > 1000
    assert res["budget"] == f"{DEFAULT_EXPANSIONS} expansions" and res["scaling"][0]["budget"] == res["budget"]
    row = res["tnct"][0]
    assert row["local"] == [4, 2] and row["odrm"] == [4, 2]  # seeds 0, 1 (deterministic)
    assert row["odrm_ci95"] == pytest.approx(mean_ci95([4, 2])[1]) == pytest.approx(12.7062, abs=1e-4)
    # ours (tuned), our plain PIBT and pymapf's reference, all through the batch runner, all connected
    r = run_cdc("bench", "pibt", "--map", "gen:random:16x16:0.2:seed=1", "--agents", "20", "--seeds", "1",
                "--steps", "16", "--repeats", "1", "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    row = res["rows"][0]
    # Our plain PIBT is the paper's algorithm, checked against pymapf's independent implementation
    # of it on the same instance by the bench's own criterion (within 5 % of the reference, which
    # at 15 tasks means equal); the tuned variant must not lose to it nor to ODrM* (the bench's
    # check "tnct>=odrm"); measured 18 against 15 and 15.
    assert row["ref_tnct"] > 0 and abs(row["plain_tnct"] - row["ref_tnct"]) <= 0.05 * row["ref_tnct"], row
    assert row["tnct"] >= max(row["plain_tnct"], row["odrm_tnct"]), row
    assert res["checks"]["tnct>=odrm"]
    # Regression pin (deterministic for seed 0; recorded when the test was written): tuned 18,
    # plain 15 = reference 15, ODrM* 15 on the same runner.
    assert (row["tnct"], row["plain_tnct"], row["ref_tnct"], row["odrm_tnct"]) == (18, 15, 15, 15), row
    assert row["conflicts"] == 0 and row["ref_failures"] == 0
    assert res["reference"] == "pymapf.algorithms.pibt.pibt_step" and "BatchRun" in res["runner"]


def test_bench_pibt_without_its_reference_is_an_error(monkeypatch, capsys):
    """A missing pymapf is an error naming the fix, never a silently skipped row."""
    import sys

    from services.cli import main

    monkeypatch.setitem(sys.modules, "pymapf", None)  # any import of pymapf now fails
    monkeypatch.delitem(sys.modules, "pymapf.algorithms.pibt", raising=False)
    monkeypatch.delitem(sys.modules, "pymapf.algorithms", raising=False)
    rc = main(["bench", "pibt", "--map", "gen:empty:6x6", "--agents", "2", "--seeds", "1", "--steps", "2",
               "--repeats", "1", "--no-odrm"])
    err = capsys.readouterr().err
    assert rc == 2 and "pymapf" in err and "make setup" in err and "--no-reference" in err
