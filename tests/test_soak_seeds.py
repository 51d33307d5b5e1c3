"""``cdc bench service --combine``: soaks at several seeds against batch mode at the same seeds."""
from __future__ import annotations

import copy
import json
import os
import subprocess
import sys

import pytest

from services.experiments.service_bench import soak
from services.experiments.soak_seeds import combine, combine_files
from services.runner.batch import run_batch
from services.runner.config import RunConfig

MAP = "gen:random:16x16:0.2:seed=1"


@pytest.fixture(scope="module")
def rows(tmp_path_factory):
    """Two real lockstep soaks (seeds 3 and 4) of a small fleet: lockstep service mode is batch mode
    step for step, so each soak's TNCT is its batch TNCT."""
    out, cwd = [], os.getcwd()
    os.chdir(tmp_path_factory.mktemp("soaks"))  # the service runs' directories, runs/<id>/
    try:
        for seed in (3, 4):
            cfg = RunConfig(mode="service", map=MAP, agents=8, steps=25, seed=seed, controller="local-astar",
                            edge_processes=2, lockstep=True).validate()
            out.append(soak(cfg, ref_rounds=0, floor_steps=0, batch_ul=True))
    finally:
        os.chdir(cwd)
    return out


def test_rows_carry_their_seed_and_batch_modes_tnct(rows):
    for row, seed in zip(rows, (3, 4)):
        assert row["seed"] == seed
        own = run_batch(RunConfig(map=MAP, agents=8, steps=25, seed=seed, controller="local-astar"))["tnct"]
        assert row["ul_attempts_per_step"]["batch_tnct"] == own


def test_combine_pairs_service_with_batch_by_seed(rows, tmp_path):
    paths = []
    for row in reversed(rows):  # file order does not matter: rows are paired by seed
        p = tmp_path / f"s{row['seed']}.json"
        p.write_text(json.dumps(row))
        paths.append(str(p))
    out = combine_files(paths)
    assert out["seeds"] == [3, 4]
    assert [p["tnct"] for p in out["per_seed"]] == [rows[0]["tnct"], rows[1]["tnct"]]
    assert out["paired"]["mean"] == 0 and out["paired"]["equal"] == 2 and out["inside"]
    assert out["service"] == out["batch"]
    assert out["messages_lost_unmodelled"] == 0


def test_a_service_tnct_far_from_batch_is_outside(rows):
    far = copy.deepcopy(rows)
    far[1]["tnct"] += 10_000
    out = combine(far)
    assert out["paired"]["mean"] == 5_000 and out["paired"]["above"] == 1 and out["paired"]["equal"] == 1
    assert out["service"]["mean"] > out["batch"]["mean"] + 4_000 and not out["inside"]


def test_mismatched_or_repeated_rows_are_refused(rows):
    other = copy.deepcopy(rows[1])
    other["agents"] = 16
    with pytest.raises(ValueError, match=r"^--combine: b: agents 16 differs from a's 8$"):
        combine([rows[0], other], ["a", "b"])
    with pytest.raises(ValueError, match=r"^--combine: b: seed 3 is a's too$"):
        combine([rows[0], copy.deepcopy(rows[0])], ["a", "b"])
    with pytest.raises(ValueError, match="at least two soak rows, got 1"):
        combine(rows[:1])


@pytest.mark.parametrize("content, message", [
    (None, "no such file"),
    ("{not json", "not JSON (JSONDecodeError)"),
    ("[1, 2]", "not a soak row"),
    ('{"map": "m"}', "no field 'agents'"),
])
def test_bad_files_are_one_line_errors(tmp_path, content, message):
    bad = tmp_path / "bad.json"
    if content is not None:
        bad.write_text(content)
    p = subprocess.run([sys.executable, "-m", "services.cli", "bench", "service", "--combine", str(bad), str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"cdc: error: --combine: {bad}: ") and message in lines[0]
