"""deploy/scale.py's model: the fit recovers known coefficients, predictions and capacities follow
from them, bad --sizes/--fit are one-line errors. (The measurements themselves are
`python -m deploy.scale measure`, quoted in docs/scale.md.)"""
from __future__ import annotations

import subprocess
import sys

import pytest

from deploy.scale import BUDGET, capacity, fit, predict

SIZES = [(64, 8), (512, 8), (64, 16), (256, 16)]


def _rows(coef: dict) -> list[dict]:
    return [{"agents": n, "edge_processes": p,
             "cpu_ms_per_step": {role: c[0] + c[1] * n + c[2] * p for role, c in coef.items()}} for n, p in SIZES]


def test_fit_recovers_the_coefficients_and_predicts_an_unseen_size():
    coef = {"router": (1.5, 0.003, 0.11), "world": (3.2, 0.004, 0.10), "edge": (2.0, 0.004, -0.015)}
    model = fit(_rows(coef), SIZES[:3])
    for role, c in coef.items():
        assert model[role] == pytest.approx(list(c), abs=1e-5)
    assert predict(model, "router", 256, 16) == pytest.approx(1.5 + 0.003 * 256 + 0.11 * 16, rel=1e-5)
    assert predict(model, "channel", 256, 16) is None  # a role without data has no model


def test_capacity_is_the_n_where_a_role_reaches_its_budget():
    coef = {"router": (2.0, 0.002, 0.1)}
    cap = capacity(fit(_rows(coef), SIZES[:3]), tpkt=0.1, agents_per_edge=8, n_max_measured=512)
    per_agent = 0.002 + 0.1 / 8
    want = int((BUDGET["router"] * 100 - 2.0) / per_agent)
    assert cap["router"]["max_agents"] == want and cap["router"]["extrapolated"] == (want > 512)
    assert predict(fit(_rows(coef), SIZES[:3]), "router", want, want / 8) == pytest.approx(
        BUDGET["router"] * 100, rel=1e-3)


@pytest.mark.parametrize("args,needle", [(["--sizes", "64"], "--sizes"), (["--sizes", "8x64"], "--sizes"),
                                         (["--sizes", "64x8,128x8", "--fit", "64x8,128x8"], "--fit"),
                                         (["--steps", "10"], "--steps")])
def test_bad_input_is_one_line(args, needle):
    r = subprocess.run([sys.executable, "-m", "deploy.scale", "measure", *args], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr


def test_auto_counts_the_on_board_controller_and_d2d():
    from services.runner.config import RunConfig
    from services.runner.scale_model import D2D_EDGE_MS, auto_dilation, d2d_exchanged, edge_extra_ms

    def cfg(c):
        return RunConfig(mode="service", map="gen:random:32x32:0.2:seed=1", agents=64, edge_processes=16,
                         controller=c).validate()

    assert edge_extra_ms(cfg("pibt")) == 0.0 == edge_extra_ms(cfg("local-astar"))  # the fit's own edges
    plan = edge_extra_ms(cfg("hybrid-plan"))  # local-gru edges exchanging intents over d2d
    assert D2D_EDGE_MS["intents"] <= plan < D2D_EDGE_MS["intents"] + 5.0
    assert 0.0 <= edge_extra_ms(cfg("local-gru")) < 5.0  # no cloud: no d2d, the net's act only
    assert auto_dilation(256, 64, 0.1, 2, 0.0, edge_extra=plan) > auto_dilation(256, 64, 0.1, 2, 0.0)
    # with d2d the fan-out must fit the d2d window (0.2 T_pkt), not the UL window (0.3 T_pkt)
    assert d2d_exchanged(cfg("hybrid-plan")) and d2d_exchanged(cfg("hybrid"))
    assert not d2d_exchanged(cfg("pibt")) and not d2d_exchanged(cfg("local-gru"))
    assert auto_dilation(256, 64, 0.1, 2, 0.0, ul=0.2, edge_extra=plan) > auto_dilation(256, 64, 0.1, 2, 0.0,
                                                                                        edge_extra=plan)
