"""The POGEMA adapter: our controllers stepping POGEMA 1.4.0's lifelong environment; its
avg_throughput, its maps from pogema-toolbox's generators, and the adapter's state transfer."""
from __future__ import annotations

import numpy as np
import pytest

from services.experiments.pogema import SETS, run_episode, set_map
from services.experiments.stats import bootstrap_ci
from services.mapf.env import EnvConfig, LifelongEnv
from services.mapf.maps import resolve_map

from tests.conftest import assert_usage_error, run_cdc


def test_set_state_makes_observe_see_exactly_that_state():
    g = resolve_map("gen:random:16x16:0.1:seed=3")
    a = LifelongEnv(g, EnvConfig(agents=10, seed=1))
    for _ in range(5):
        a.step(np.random.default_rng(0).integers(0, 5, 10))
    b = LifelongEnv(g, EnvConfig(agents=10, seed=7))  # another start, other goals
    b.set_state(a.pos, a.goals, a.t)
    oa, ob = a.observe(), b.observe()
    for f in ("positions", "goals", "fov", "goal_vec", "coords", "mask", "peer_ptr", "peers"):
        assert np.array_equal(getattr(oa, f), getattr(ob, f)), f
    with pytest.raises(ValueError, match="distinct free cells"):
        b.set_state(np.full(10, a.pos[0]), a.goals)


def test_maps_come_from_pogema_toolboxs_generators():
    r = set_map("random", 0).splitlines()
    assert 17 <= len(r) <= 21 and 17 <= len(r[0]) <= 21
    assert set_map("random", 0) == set_map("random", 0) != set_map("random", 1)
    m = set_map("mazes", 3).splitlines()
    assert 15 <= len(m) <= 21
    w = set_map("warehouse", 0).splitlines()
    assert (len(w), len(w[0])) == (33, 46)  # the published wfi_warehouse's size
    assert sum(row.count(".") for row in w) == 33 * 46 - 8 * 30  # 8 shelf rows of 3 shelves of 10 cells
    assert w[2][7:17] == "#" * 10 and w[2][17] == "." and w[3] == "." * 46
    assert set_map("warehouse", 5) == set_map("warehouse", 0)  # one map; the seed varies starts and goals


def test_too_many_agents_for_a_map_is_a_one_line_error():
    r = run_cdc("bench", "pogema", "--sets", "random", "--agents", "400", "--maps", "2", "--controllers",
                "local-astar", "--workers", "1", timeout=120)
    assert_usage_error(r.returncode, r.stderr, "--agents")


@pytest.mark.parametrize("controller", ["local-astar", "local-gru", "astar-follow", "pibt"])
def test_an_episode_reports_pogemas_throughput(controller):
    r = run_episode(set_map("random", 2), 16, controller, seed=2, steps=64)
    assert 0 < r["avg_throughput"] < 16 and r["steps"] == 64
    assert run_episode(set_map("random", 2), 16, controller, seed=2, steps=64)["avg_throughput"] == r["avg_throughput"]


def test_pibt_with_everyone_connected_beats_local_astar_on_dense_random_maps():
    ours = [run_episode(set_map("random", i), 32, c, seed=i, steps=128)["avg_throughput"]
            for c in ("local-astar", "pibt") for i in range(4)]
    assert np.mean(ours[4:]) > np.mean(ours[:4])


def test_bootstrap_interval():
    m, lo, hi = bootstrap_ci([1.0, 2.0, 3.0, 4.0])
    assert m == 2.5 and 1.0 <= lo < m < hi <= 4.0
    assert bootstrap_ci([1.0, 2.0, 3.0, 4.0]) == (m, lo, hi)  # seeded


def test_cli_bad_input():
    assert set(SETS) == {"random", "mazes", "warehouse"}
    for args, field in ((["--sets", "cities"], "--sets"), (["--controllers", "hybrid"], "--controllers"),
                        (["--maps", "1"], "--maps"), (["--agents", "x"], "--agents")):
        r = run_cdc("bench", "pogema", *args)
        assert_usage_error(r.returncode, r.stderr, field)
    r = run_cdc("bench", "pogema", "--sets", "random", "--agents", "8", "--maps", "2", "--controllers", "pibt",
                "--workers", "1", "--json", timeout=120)
    assert r.returncode == 0, r.stderr
    import json

    rows = json.loads(r.stdout)["rows"]
    assert len(rows) == 1 and rows[0]["maps"] == 2 and rows[0]["published_rhcr"] == 0.63
