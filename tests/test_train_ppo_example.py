"""examples/train_ppo.py runs end to end on a tiny budget and is deterministic for a seed."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

import torch  # noqa: E402,F401  (make setup installs it)
import pettingzoo  # noqa: E402,F401  (make setup installs it: a missing reference is an error, never a skip)

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "train_ppo.py"


def _load():
    spec = importlib.util.spec_from_file_location("train_ppo_example", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def test_train_ppo_runs_and_is_deterministic_for_a_seed():
    ppo = _load()
    args = ppo.parse(["--map", "gen:random:16x16:0.2:seed=3", "--agents", "8", "--horizon", "16",
                      "--iterations", "2", "--eval-episodes", "1", "--seed", "4"])
    a = ppo.train(args)
    b = ppo.train(args)
    assert a["iterations"] == 2 and len(a["train_tnct"]) == 2
    for k in ("weights_sum", "train_tnct", "ppo_tnct", "random_tnct"):
        assert a[k] == b[k], k
    c = ppo.train(ppo.parse(["--map", "gen:random:16x16:0.2:seed=3", "--agents", "8", "--horizon", "16",
                             "--iterations", "2", "--eval-episodes", "1", "--seed", "5"]))
    assert c["weights_sum"] != a["weights_sum"]
