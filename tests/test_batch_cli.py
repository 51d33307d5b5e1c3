"""Batch runs and the command line: TNCT bookkeeping against the recording, determinism,
bad input (one line, exit 2, no traceback) and ``cdc bench sim``."""
from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest

from services.mapf.kernel import EVENT_NAMES
from services.mapf.maps import random_map
from services.mapf.movingai import write_map
from services.recorder.mcap_writer import read_json
from services.runner.batch import BatchRun
from services.runner.config import RunConfig

from .conftest import GEN_MAP, assert_usage_error, run_cdc, start_cdc


# ------------------------------------------------------------------------------------ TNCT bookkeeping
def test_completions_in_the_recording_match_the_summary(tmp_path):
    path = tmp_path / "run.mcap"
    run = BatchRun(RunConfig(map=GEN_MAP, agents=48, steps=70, seed=5, record=str(path)))
    summary = run.run()
    states = read_json(path, "/world/state")
    events = read_json(path, "/world/events")
    (meta,) = read_json(path, "/world/map")
    assert (meta["height"], meta["width"]) == (32, 32) and len(meta["obstacles"]) == int(run.grid.obstacles.sum())
    assert [s["t"] for s in states] == list(range(71)) and [e["t"] for e in events] == list(range(1, 71))
    per_step = [len(e["completed"]) for e in events]
    assert sum(per_step) == summary["tnct"] == states[-1]["completed"] == run.env.episode.completed > 0
    assert [s["completed"] for s in states[1:]] == np.cumsum(per_step).tolist()
    assert [r["completed"] for r in run.metrics.series] == per_step
    assert [r["tnct"] for r in run.metrics.series] == np.cumsum(per_step).tolist()
    assert summary["throughput"] == pytest.approx(summary["tnct"] / 70)
    for prev, cur, ev in zip(states, states[1:], events):
        for i in ev["completed"]:
            assert cur["positions"][i] == prev["goals"][i]  # it stood on its goal...
            assert cur["goals"][i] != prev["goals"][i]  # ...and got a new one
        for i in set(range(48)) - set(ev["completed"]):
            assert cur["goals"][i] == prev["goals"][i]
    # Event and wait counts in the summary are the recording's.
    for name in EVENT_NAMES:
        assert summary["events"][name] == sum(len(e["events"][name]) for e in events)
    waits = Counter(w for e in events for w in e["wait"])
    assert summary["events"]["waits"] == {k: waits.get(k, 0) for k in summary["events"]["waits"]}


def test_cli_recording_matches_its_json(tmp_path):
    rec = tmp_path / "cli.mcap"
    p = run_cdc("run", "--map", GEN_MAP, "--agents", "24", "--steps", "30", "--seed", "2", "--record", rec, "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    events = read_json(rec, "/world/events")
    assert len(events) == 30 and sum(len(e["completed"]) for e in events) == s["tnct"]


# ------------------------------------------------------------------------------------ determinism
def test_same_seed_same_json():
    args = ("run", "--map", GEN_MAP, "--agents", "40", "--steps", "50", "--json")
    procs = [start_cdc(*args, "--seed", str(seed)) for seed in (3, 3, 4)]
    outs = []
    for proc in procs:
        out, err = proc.communicate(timeout=180)
        assert proc.returncode == 0, err
        d = json.loads(out)
        d.pop("wall_s")  # the only wall-clock field
        outs.append(json.dumps(d, sort_keys=True))
    assert outs[0] == outs[1]
    assert outs[0] != outs[2]
    a = json.loads(outs[0])
    assert a["tnct"] == 48 and a["steps"] == 50 and a["agents"] == 40 and a["seed"] == 3
    assert a["config"]["map"] == GEN_MAP and a["controller"] == "local-astar"


# ------------------------------------------------------------------------------------ bad input
def _bad_files(tmp):
    g = random_map(6, 6, 0.0, 0)
    obs = g.obstacles.copy()
    obs[2, 3] = True
    from services.mapf.grid import Grid

    write_map(Grid(obs, name="blocked"), tmp / "blocked.map")
    row = "0\tblocked.map\t6\t6\t{}\t{}\t{}\t{}\t1.0\n"
    (tmp / "start.scen").write_text("version 1\n" + row.format(3, 2, 0, 0) + row.format(1, 1, 2, 2))
    (tmp / "goal.scen").write_text("version 1\n" + row.format(0, 0, 5, 5) + row.format(1, 1, 3, 2))
    (tmp / "broken.map").write_text("type octile\nheight 3\nwidth 3\nmap\n...\n..\n")
    (tmp / "empty_maps").mkdir()


BAD = {
    "unknown-map": (["--map", "no-such-map"], "no-such-map"),
    "name-not-generated": (["--map", "random-32-32-20", "--maps-dir", "{tmp}/empty_maps"], "random-32-32-20"),
    "agents-zero": (["--agents", "0"], "agents"),
    "agents-negative": (["--agents", "-4"], "agents"),
    "agents-too-many": (["--agents", "100000"], "agents"),
    "steps-negative": (["--steps", "-1"], "steps"),
    "eps-stay-negative": (["--eps-stay", "-0.1"], "eps_stay"),
    "eps-side-above-1": (["--eps-side", "1.5"], "eps_side"),
    "eps-back-above-1": (["--eps-back", "2"], "eps_back"),
    "eps-sum": (["--eps-stay", "0.5", "--eps-side", "0.4", "--eps-back", "0.2"], "eps"),
    "scen-start-on-obstacle": (["--map", "{tmp}/blocked.map", "--scen", "{tmp}/start.scen", "--agents", "2"], "start (row 2, col 3)"),
    "scen-goal-on-obstacle": (["--map", "{tmp}/blocked.map", "--scen", "{tmp}/goal.scen", "--agents", "2"], "goal (row 2, col 3)"),
    "scen-missing": (["--scen", "{tmp}/missing.scen"], "missing.scen"),
    "malformed-map": (["--map", "{tmp}/broken.map"], "broken.map"),
    "fov-even": (["--fov", "4"], "fov"),
    "controller": (["--controller", "nope"], "controller"),
    "seed-negative": (["--seed", "-1"], "seed"),
}


@pytest.fixture(scope="module")
def bad_runs(tmp_path_factory):
    """Every bad-input run, a few at a time (they overlap on the cores), then collected."""
    tmp = tmp_path_factory.mktemp("bad")
    _bad_files(tmp)
    todo = list(BAD.items())
    running: dict = {}
    out = {}
    while todo or running:
        while todo and len(running) < 3:
            k, (args, _) = todo.pop()
            running[k] = start_cdc("run", *[a.format(tmp=tmp) for a in args])
        k, p = next(iter(running.items()))
        _, err = p.communicate(timeout=180)
        out[k] = (p.returncode, err)
        del running[k]
    return out


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_one_line_and_exit_2(bad_runs, case):
    rc, err = bad_runs[case]
    assert_usage_error(rc, err, BAD[case][1])


def test_good_run_prints_the_table():
    p = run_cdc("run", "--map", GEN_MAP, "--agents", "16", "--steps", "20")
    assert p.returncode == 0, p.stderr
    assert "TNCT" in p.stdout and "agents 16" in p.stdout and "steps 20" in p.stdout
    assert "Traceback" not in p.stderr


def test_shared_map_by_name(maps_dir):
    p = run_cdc("run", "--map", "random-32-32-20", "--maps-dir", maps_dir, "--agents", "32", "--steps", "20",
                "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["map"] == "random-32-32-20"
    p = run_cdc("run", "--map", "random-32-32-20", "--agents", "8", "--steps", "5", "--json",
                env={"CDC_MAPS_DIR": str(maps_dir)})
    assert p.returncode == 0 and json.loads(p.stdout)["map"] == "random-32-32-20", p.stderr


# ------------------------------------------------------------------------------------ bench sim
def test_bench_sim_json_rows():
    p = run_cdc("bench", "sim", "--map", GEN_MAP, "--agents", "32", "--repeats", "1", "--steps", "20",
                "--no-memory", "--json")
    assert p.returncode == 0, p.stderr
    rows = json.loads(p.stdout)
    assert [r["what"] for r in rows] == ["env", "local-astar"]
    for r in rows:
        assert r["map"] == GEN_MAP and r["agents"] == 32
        assert r["agent_steps_per_s"] > 0 and r["episode_s"] > 0
    from services.experiments.pogema_ref import load_pogema

    pogema, why = load_pogema()
    assert pogema is not None, f"POGEMA, the bench's reference, is installed by make setup: {why}"
    # POGEMA ran on the same map, N, FOV and seed (its speed is the bench's to report, not asserted here)
    assert rows[0]["pogema_agent_steps_per_s"] > 0 and rows[0]["ratio_vs_pogema"] > 0
    assert rows[1]["tnct"] == 115  # local-astar, deterministic for the seed


def test_bench_sim_table_and_selection():
    from services.experiments.sim_bench import DEFAULT_CONFIGS, select_configs

    assert select_configs(None, None) == DEFAULT_CONFIGS
    assert select_configs("random-32-32-20", None) == DEFAULT_CONFIGS[:4]
    assert select_configs(None, 256) == [("random-32-32-20", 256), ("random-64-64-20", 256)]
    assert select_configs("random-64-64-20", 256) == [("random-64-64-20", 256)]
    assert select_configs("gen:empty:8x8", None) == [("gen:empty:8x8", 256)]
    p = run_cdc("bench", "sim", "--map", GEN_MAP, "--agents", "16", "--repeats", "1", "--steps", "10",
                "--no-memory", "--no-pogema")
    assert p.returncode == 0, p.stderr
    assert "agent-steps/s" in p.stdout and "local-astar" in p.stdout and "POGEMA: skipped" in p.stdout


@pytest.mark.parametrize("args,field", [(["--repeats", "0"], "repeats"), (["--map", "no-such-map"], "no-such-map"),
                                        (["--agents", "0"], "agents"), (["--agents", "5000", "--map", GEN_MAP],
                                                                        "agents")])
def test_bench_sim_bad_input(args, field):
    p = run_cdc("bench", "sim", "--no-memory", "--no-pogema", "--repeats", "1", "--steps", "5", *args)
    assert_usage_error(p.returncode, p.stderr, field)


def test_batch_memory_on_den312d(maps_dir):
    """The memory target: a batch run with N=256 on den312d stays under 300 MB RSS."""
    from services.experiments.sim_bench import measure_memory

    row = measure_memory(str(maps_dir), seed=0)
    assert row["what"] == "memory" and row["map"] == "den312d" and row["agents"] == 256
    assert 30 < row["peak_rss_mb"] < 300, row
    assert row["tnct"] == 157  # the same run as `cdc run --map den312d --agents 256 --seed 0`
