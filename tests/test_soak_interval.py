"""``cdc bench service --batch-seeds``: the soak's TNCT against batch mode over seeds."""
from __future__ import annotations

import subprocess
import sys

from services.experiments.service_bench import batch_interval
from services.runner.batch import run_batch
from services.runner.config import RunConfig


def test_batch_interval_reads_the_seeds_it_ran():
    cfg = RunConfig(mode="service", map="gen:random:16x16:0.2:seed=1", agents=12, steps=30, seed=2,
                    controller="local-astar").validate()
    own = run_batch(RunConfig(map=cfg.map, agents=12, steps=30, seed=2, controller="local-astar"))["tnct"]
    r = batch_interval(cfg, {"steps": 30, "tnct": own}, 4)
    assert r["seeds"] == [2, 3, 4, 5] and r["tnct"][0] == own and r["same_seed_diff"] == 0
    assert abs(r["mean"] - sum(r["tnct"]) / 4) < 0.01
    assert r["prediction95"] > r["ci95"] > 0  # one more draw is less certain than the mean
    far = batch_interval(cfg, {"steps": 30, "tnct": own + 10_000}, 4)
    assert not far["inside"] and not far["inside_prediction"] and far["same_seed_diff"] == 10_000


def test_negative_batch_seeds_is_one_line():
    p = subprocess.run([sys.executable, "-m", "services.cli", "bench", "service", "--batch-seeds", "-1"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stderr.strip().splitlines() == [
        "cdc: error: --batch-seeds: must be a non-negative integer, got -1"]
