"""``python -m deploy.cloud_step``: the per-part thread CPU of a cloud step that docs/scale.md quotes."""
from __future__ import annotations

import pytest

pytestmark = pytest.mark.timeout(300)


def test_it_times_every_part_and_leaves_nothing_wrapped(capsys):
    import cloud_server.core as core
    from deploy import cloud_step

    before = core.Belief.update
    res = cloud_step.measure("hybrid", 16, 8, 0, 1.0, "gen:random:16x16:0.2:seed=1", 2)
    assert core.Belief.update is before  # the timing wrappers are undone
    assert res["cloud step"]["p50"] > 0 and res["plan"]["p50"] > 0
    # the step is the belief update plus the DL batch, which holds the plan
    assert res["cloud step"]["max"] >= res["cloud DL batch"]["p50"] >= res["plan"]["p50"] * 0.999
    assert cloud_step.main(["--agents", "16", "--steps", "7", "--map", "gen:random:16x16:0.2:seed=1"]) == 0
    assert "plan: mirror GRU steps" in capsys.readouterr().out


def test_bad_input_is_one_line_and_exit_2(capsys):
    from deploy import cloud_step

    assert cloud_step.main(["--steps", "3"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("--steps:") and "\n" not in err
    assert cloud_step.main(["--controller", "no-such", "--steps", "7"]) == 2
    err = capsys.readouterr().err.strip()
    assert "controller" in err and "\n" not in err
