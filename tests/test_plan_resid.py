"""``hybrid-plan-resid``: the learned residual on top of hybrid-plan's plan (cloud_server/plan_residual.py).

Pins: the zero-initialised residual (an export of the untrained torch module, loaded as deployed)
is ``hybrid-plan`` action for action, and ``hybrid-plan-noresid`` is too; the final DL actions of a
residual with random weights still never go into a cell another agent's final move claims, nor
swap, nor leave D (property over random small worlds); the NumPy inference equals the torch
module through the ``.npz``; a 2-iteration training run runs and is deterministic for a seed; an
unknown weights file is a one-line error naming it.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cloud_server.hybrid_plan import HybridPlanResid
from cloud_server.plan_on_belief import plan_on_belief
from cloud_server.plan_residual import ResidualCheckpointError, ResidualNet, input_size, residual_step
from services.mapf.controller import CloudView
from services.mapf.heuristics import DistanceCache
from services.mapf.maps import random_map
from services.mapf.pibt import Pibt
from services.runner.batch import BatchRun
from services.runner.config import RunConfig
from services.train import plan_resid as tr

pytestmark = pytest.mark.timeout(300)

CFG = dict(map="gen:random:16x16:0.2:seed=2", agents=24, steps=24, seed=3)
# dense: plan_on_belief itself sends a few DLs into claimed cells there, which the residual keeps
DENSE = dict(map="gen:random:16x16:0.2:seed=2", agents=90, steps=60, seed=1)


def _actions(controller: str, rch: float, cloud=None, cfg=CFG) -> list[np.ndarray]:
    rc = RunConfig(controller=controller, rch=rch, **cfg).validate()
    if cloud is not None:
        cloud.configure(rc)
    run = BatchRun(rc, cloud=cloud)
    out = []
    while not run.done:
        out.append(run.step().actions.copy())
    return out


def _random_module(seed: int, scale: float = 1.0) -> tr.ResidualModule:
    torch.manual_seed(seed)
    net = tr.ResidualModule(tr.ResidualConfig())
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0.0, scale)
    return net


@pytest.mark.parametrize("rch", [0.5, 1.0])
def test_zero_init_residual_is_hybrid_plan_action_for_action(tmp_path, monkeypatch, rch):
    path = tmp_path / "zero.npz"
    tr.export(tr.ResidualModule(tr.ResidualConfig()), path)
    monkeypatch.setenv("CDC_PLAN_RESID_WEIGHTS", str(path))
    ref = _actions("hybrid-plan", rch)
    for got in (_actions("hybrid-plan-resid", rch), _actions("hybrid-plan-noresid", rch),
                _actions("hybrid-plan-resid", rch, HybridPlanResid(untrained=True))):
        assert len(got) == len(ref) and all((a == b).all() for a, b in zip(got, ref))


def test_zero_init_residual_is_hybrid_plan_in_a_dense_world():
    ref = _actions("hybrid-plan", 1.0, cfg=DENSE)
    got = _actions("hybrid-plan-resid", 1.0, HybridPlanResid(untrained=True), cfg=DENSE)
    assert all((a == b).all() for a, b in zip(got, ref))


def test_a_trained_looking_residual_changes_actions(tmp_path, monkeypatch):
    """The comparison above is not vacuous: a residual with random weights does act differently."""
    path = tmp_path / "rand.npz"
    tr.export(_random_module(0), path)
    monkeypatch.setenv("CDC_PLAN_RESID_WEIGHTS", str(path))
    ref, got = _actions("hybrid-plan", 1.0), _actions("hybrid-plan-resid", 1.0)
    assert any((a != b).any() for a, b in zip(got, ref))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), n=st.integers(2, 14), c_dl=st.integers(1, 14),
       frac_answer=st.floats(0.2, 1.0), net_seed=st.integers(0, 3))
def test_final_dls_respect_the_mask(seed, n, c_dl, frac_answer, net_seed, tmp_path_factory):
    grid = random_map(8, 8, 0.15, seed)
    rng = np.random.default_rng(seed)
    free = np.flatnonzero(~grid.obstacles.ravel())
    n = min(n, len(free) // 2)
    pos = rng.choice(free, n, replace=False).astype(np.int64)
    goals = rng.choice(free, n).astype(np.int64)
    intents = np.array([rng.choice(np.flatnonzero(grid.neighbors[p] >= 0)) for p in pos], np.int64)
    answer = rng.random(n) < frac_answer
    view = CloudView(3, pos.copy(), np.full(n, 3), goals, answer.copy(), answer.copy(), None, intents)
    pibt = Pibt(grid, n, DistanceCache(grid), seed)
    res = plan_on_belief(pibt, view, c_dl, rng.random(n))
    path = tmp_path_factory.mktemp("net") / "r.npz"
    tr.export(_random_module(net_seed, 2.0), path)
    for u in (None, rng.random(int(res.granted.sum()))):  # deployed argmax, and training's sampling
        rs = residual_step(pibt, view, res, ResidualNet(path), u)
        nbr = grid.neighbors
        s = np.flatnonzero(rs.send)
        assert not (rs.send & ~res.granted).any()  # only D, so within C_DL
        assert (rs.scores[~rs.send] == 0).all() and (rs.scores[s] > 0).all()
        nxt = res.expected.copy()
        nxt[s] = nbr[pos[s], rs.actions[s]]
        assert (nbr[pos[s], rs.actions[s]] >= 0).all()  # a legal move
        assert (nxt[s] != res.expected[s]).all()  # a DL only where it changes the move
        planner_nxt = res.expected.copy()
        ps = np.flatnonzero(res.send)
        planner_nxt[ps] = nbr[pos[ps], res.actions[ps]]
        for i in s:
            # the one exemption: the planner's own DL, unchanged, conflicting under its own moves
            if res.send[i] and rs.actions[i] == res.actions[i] and _conflicts(pos, planner_nxt, i):
                continue
            assert not _conflicts(pos, nxt, i), "a DL into a claimed cell or a swap"
        c = res.candidates & ~rs.send
        assert (rs.actions[c] == intents[c]).all()  # without a DL: its own intent


def _conflicts(pos: np.ndarray, nxt: np.ndarray, i: int) -> bool:
    """Agent i moving to nxt[i] meets another agent's next cell, or swaps with it."""
    if nxt[i] in np.delete(nxt, i):
        return True
    j = np.flatnonzero(pos == nxt[i])
    return bool(len(j) and j[0] != i and nxt[j[0]] == pos[i])


def test_npz_round_trip_numpy_equals_torch(tmp_path):
    net = _random_module(1, 0.3)
    path = tmp_path / "r.npz"
    tr.export(net, path, meta={"note": "test"})
    np_net = ResidualNet(path)
    assert np_net.meta == {"note": "test"} and np_net.crop == 7
    rng = np.random.default_rng(0)
    x = rng.random((9, input_size(7))).astype(np.float32)
    plan = rng.integers(0, 5, 9)
    delta, g = np_net.forward(x)
    z = delta + 4.0 * g[:, None] * np.eye(5, dtype=np.float32)[plan]
    with torch.no_grad():
        zt, _ = net(torch.from_numpy(x), torch.from_numpy(plan))
    np.testing.assert_allclose(z, zt.numpy(), rtol=1e-5, atol=1e-5)
    assert ((g > 0) & (g < 1)).all()


def test_tiny_training_runs_and_is_deterministic(tmp_path):
    outs = []
    for k in range(2):
        cfg = tr.PlanResidConfig(seed=4, maps=("gen:random:16x16:0.2:seed=1",), agents=(16,), rch=(1.0,), steps=10,
                                 iterations=2, out=str(tmp_path / f"run{k}"))
        row = tr.train(cfg, progress=False)
        assert row["iteration"] == 1 and row["samples"] > 0
        with np.load(tmp_path / f"run{k}" / "plan-resid.npz") as z:
            outs.append({f: z[f].copy() for f in z.files if f != "__info__"})
    assert outs[0].keys() == outs[1].keys()
    # Same seed, shapes and thread count: equal up to float noise (1e-6: GEMM blocking differs between CPUs).
    for f in outs[0]:
        np.testing.assert_allclose(outs[0][f], outs[1][f], rtol=0, atol=1e-6, err_msg=f)
    zero = tr.ResidualModule(tr.ResidualConfig()).state_dict()
    # it learned something: the zero-initialised last layer moved well beyond that noise
    assert np.abs(outs[0]["delta.weight"] - zero["delta.weight"].numpy()).max() > 1e-4


def test_unknown_weights_file_is_one_line_naming_it(tmp_path):
    missing = tmp_path / "nope.npz"
    with pytest.raises(ResidualCheckpointError, match=f"^{missing}: residual weights file not found$"):
        HybridPlanResid(weights=missing)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ResidualCheckpointError) as e:
        ResidualNet(bad)
    assert str(bad) in str(e.value) and "\n" not in str(e.value)
