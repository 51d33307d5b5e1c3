"""Core invariants of the environment and the batch runner (the lead's smoke set)."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
from hypothesis import assume, given, settings, strategies as st

from services.mapf.env import EnvConfig, LifelongEnv
from services.mapf.maps import random_map
from services.runner.batch import run_batch
from services.runner.config import RunConfig


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(2, 60), density=st.floats(0.0, 0.35))
def test_arbitration_invariants(seed, n, density):
    grid = random_map(10, 10, density, seed)
    usable = int(grid.component_size[grid.component_size >= 2].sum())
    assume(usable >= n)
    env = LifelongEnv(grid, EnvConfig(agents=n, steps=8, seed=seed, eps=(0.1, 0.2, 0.1)))
    rng = np.random.default_rng(seed)
    for _ in range(8):
        before = env.pos.copy()
        env.step(rng.integers(0, 5, n))
        after = env.pos
        assert len(np.unique(after)) == n  # no shared cell
        assert not grid.obstacles.ravel()[after].any()
        dr = np.abs(after // grid.width - before // grid.width)
        dc = np.abs(after % grid.width - before % grid.width)
        assert np.all(dr + dc <= 1)  # at most one cell
        where = {int(c): i for i, c in enumerate(before)}
        for i in range(n):
            j = where.get(int(after[i]))
            if j is not None and j != i:
                assert after[j] != before[i]  # no swap


def test_same_seed_same_json():
    a = run_batch(RunConfig(agents=32, steps=40, seed=7))
    b = run_batch(RunConfig(agents=32, steps=40, seed=7))
    a.pop("wall_s"), b.pop("wall_s")
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    c = run_batch(RunConfig(agents=32, steps=40, seed=8))
    assert c["tnct"] != a["tnct"] or c["events"] != a["events"]


def test_cli_bad_input_is_one_line():
    for args, field in ((["--agents", "0"], "agents"), (["--steps", "-3"], "steps"),
                        (["--map", "no-such-map"], "no-such-map"), (["--eps-side", "1.5"], "eps_side"),
                        (["--rch", "2"], "rch"), (["--agents", "100000"], "agents")):
        p = subprocess.run([sys.executable, "-m", "services.cli", "run", *args], capture_output=True, text=True,
                           timeout=120)
        assert p.returncode == 2, args
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("cdc: error:") and field in lines[0], p.stderr
        assert "Traceback" not in p.stderr


def test_bench_service_bad_reference_sizes_are_one_line():
    for flag in ("--floor-steps", "--ref-rounds"):
        p = subprocess.run([sys.executable, "-m", "services.cli", "bench", "service", flag, "-1"],
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 2, flag
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("cdc: error:") and flag in lines[0], p.stderr
