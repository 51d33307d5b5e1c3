"""The ``hybrid`` controller end to end: the residual on the local policy, the channel granting
the DL by the cloud's scores, the ablation's context, training determinism, bad input."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from channel_emulator.core import ChannelCore
from channel_emulator.process import _scores
from cloud_server.context import channel_names
from cloud_server.hybrid import Hybrid, HybridNoEem, belief_channels
from services.learn import cloud_net
from services.runner.batch import BatchRun
from services.runner.config import RunConfig
from services.runner.controllers import CONTROLLERS

MAP = "gen:random:24x24:0.15:seed=3"


@pytest.fixture(scope="module")
def zero_net(tmp_path_factory):
    """An untrained cloud network: Δℓ ≡ 0 (the residual head's last layer is zero)."""
    path = tmp_path_factory.mktemp("cloud") / "zero.npz"
    cloud_net.export_npz(cloud_net.CloudNet(cloud_net.CloudNetConfig.for_channels(channel_names(3))), str(path))
    return path


def _trace(cfg: RunConfig, cloud=None):
    run = BatchRun(cfg, cloud=cloud)
    pos, links = [], []
    summary = run.run(on_step=lambda rec: (pos.append(rec.positions.copy()), links.append(rec.link)))
    return summary, np.stack(pos), links


def _hybrid(cls, cfg: RunConfig, **kw):
    c = cls(**kw)
    c.configure(cfg)
    return c


@pytest.mark.parametrize("cls", [Hybrid, HybridNoEem])
def test_a_zero_residual_gives_exactly_local_gru(zero_net, cls):
    base = dict(map=MAP, agents=24, steps=30, seed=4, rch=0.75)
    local, pos_local, _ = _trace(RunConfig(controller="local-gru", **base))
    cfg = RunConfig(controller=cls.name, **base)
    hyb, pos_hyb, links = _trace(cfg, _hybrid(cls, cfg, weights=zero_net))
    assert sum(int(li.connected.sum()) for li in links) > 50  # residuals really arrived, and changed nothing
    assert np.array_equal(pos_local, pos_hyb)
    assert hyb["tnct"] == local["tnct"] > 0 and hyb["events"] == local["events"]


def _core(c_dl: int, n: int = 12, seed: int = 1):
    cfg = RunConfig(map=MAP, agents=n, steps=5, seed=seed, rch=1.0, channel="ideal", radio={"c_dl": c_dl})
    from services.mapf.maps import resolve_map

    grid = resolve_map(MAP)
    return ChannelCore(grid, cfg, hidden_dim=0, defer_dl=True), grid


def test_the_deferred_dl_grant_follows_the_cloud_scores_within_c_dl():
    core, grid = _core(c_dl=4)
    pos = np.asarray(grid.free_cells[:12], np.int64)
    rng = np.random.default_rng(0)
    for t in range(5):
        ul_ids, _ = core.begin(t, pos)
        delivered, candidates = core.uplink(t, {int(i): bytes(20) for i in ul_ids})
        assert set(candidates.tolist()) == set(delivered)  # every delivered UL is a DL candidate
        scores = rng.random(12)
        dl = {int(i): bytes(10) for i in candidates}
        got = core.downlink(t, dl, scores=scores)
        want = sorted(candidates[np.argsort(-scores[candidates], kind="stable")][:4].tolist())
        assert sorted(core.answer.tolist()) == want and sorted(got) == want  # ideal channel: all arrive
        assert core.step_record()[0]["dl_ids"] == core.answer.tolist()
        assert core.step_counts()["dl"]["attempted"] == 4  # the ungranted DL packets never went on the air
    again, _ = _core(c_dl=4)
    ul_ids, _ = again.begin(0, pos)
    again.uplink(0, {int(i): bytes(20) for i in ul_ids})
    assert again.downlink(0, {int(i): bytes(10) for i in ul_ids}, scores=np.arange(12.0)).keys() == {8, 9, 10, 11}


def test_malformed_scores_from_the_wire_fall_back_to_the_snr_rank():
    assert _scores(None, 3) is None
    assert _scores([1.0, 2.0], 3) is None
    assert _scores("x", 3) is None
    assert np.array_equal(_scores([1, 2, 3], 3), [1.0, 2.0, 3.0])


def test_hybrid_grants_the_dl_to_its_top_scores_and_the_snr_variant_does_not_defer(zero_net):
    base = dict(map=MAP, agents=24, steps=12, seed=2, rch=1.0, radio={"c_dl": 3})
    cfg = RunConfig(controller="hybrid", **base)
    cloud = _hybrid(Hybrid, cfg, weights=zero_net)
    seen = []

    def check(rec):
        granted = np.flatnonzero(rec.link.dl_granted)
        assert len(granted) <= 3
        if cloud.last is not None and len(cloud.last["agents"]) > 3:
            s = cloud._scores
            cand = cloud.last["agents"]
            top = np.sort(cand[np.argsort(-s[cand], kind="stable")][:3])
            assert np.array_equal(granted, top)
            seen.append(1)

    run = BatchRun(cfg, cloud=cloud)
    assert run.link.channel.defer_dl
    run.run(on_step=check)
    assert seen
    assert CONTROLLERS["hybrid"].allocates_dl and not CONTROLLERS["hybrid-snr"].allocates_dl
    snr = RunConfig(controller="hybrid-snr", **base)
    from cloud_server.hybrid import HybridSnr

    assert not BatchRun(snr, cloud=_hybrid(HybridSnr, snr, weights=zero_net)).link.channel.defer_dl


def test_noeem_context_has_no_belief_and_hybrid_gates_it(zero_net):
    cfg = RunConfig(controller="hybrid", map=MAP, agents=24, steps=6, seed=1, rch=1.0)
    for cls in (Hybrid, HybridNoEem):
        cloud = _hybrid(cls, cfg, weights=zero_net)
        xs = []
        BatchRun(cfg, cloud=cloud).run(on_step=lambda rec: xs.append(None if cloud.last is None else cloud.last["x"]))
        x = np.concatenate([v for v in xs if v is not None])
        zero = belief_channels(channel_names(3))
        assert zero == [4, 5, 6, 7, 8, 9]
        if cls is HybridNoEem:
            assert not x[:, zero].any() and x[:, 3].any()
        else:
            assert x[:, zero].any()


def test_a_missing_cloud_checkpoint_is_a_one_line_error(tmp_path):
    env = {"CDC_HYBRID_WEIGHTS": str(tmp_path / "none.npz")}
    import os

    p = subprocess.run([sys.executable, "-m", "services.cli", "run", "--map", MAP, "--agents", "4", "--steps", "2",
                        "--controller", "hybrid"], capture_output=True, text=True, env={**os.environ, **env},
                       timeout=120)
    assert p.returncode != 0
    lines = [ln for ln in p.stderr.strip().splitlines() if ln]
    assert len(lines) == 1 and "none.npz" in lines[0] and "Traceback" not in p.stderr


def test_a_seeded_two_iteration_cloud_training_is_deterministic(tmp_path):
    from services.train.cloud import CloudConfig, train

    outs = []
    for k in range(2):
        cfg = CloudConfig(maps=(MAP,), agents=(12,), rch=(0.5, 1.0), steps=32, rollout=16, iterations=2,
                          eval_every=2, eval_cells=(f"{MAP}/12",), eval_seeds=(1,), eem_rollouts=4, eem_horizon=3,
                          eem_every=2, out=str(tmp_path / f"r{k}"))
        outs.append(train(cfg, progress=False))
        assert (tmp_path / f"r{k}" / "hybrid.npz").exists()
    a = cloud_net.load_npz(str(tmp_path / "r0" / "hybrid.npz")).state_dict()
    b = cloud_net.load_npz(str(tmp_path / "r1" / "hybrid.npz")).state_dict()
    assert all(torch_equal(a[k], b[k]) for k in a)
    assert any(bool((a[k] != 0).any()) for k in a if k.startswith("actor2"))  # the residual moved off zero
    drop = ("wall_s",)
    assert {k: v for k, v in outs[0].items() if k not in drop} == {k: v for k, v in outs[1].items() if k not in drop}
    assert outs[0]["eval/" + f"{MAP}/12"] > 0


def torch_equal(x, y) -> bool:
    import torch

    return bool(torch.equal(x, y))


@pytest.mark.parametrize("argv, field", [
    (["--rch", "2"], "--rch"),
    (["--parts", "nope"], "--parts"),
    (["--seeds", "1"], "--seeds"),
    (["--dl-share", "0"], "--dl-share"),
    (["--agents", "x"], "--agents"),
    (["--ablation-dl-share", "1.5"], "--ablation-dl-share"),
    (["--channel", "lossy"], "--channel"),
])
def test_bench_hybrid_bad_input_is_a_one_line_error(argv, field, tmp_path):
    p = subprocess.run([sys.executable, "-m", "services.cli", "bench", "hybrid", "--maps", MAP,
                        "--data-dir", str(tmp_path / "store"), *argv], capture_output=True, text=True, timeout=120)
    lines = [ln for ln in p.stderr.strip().splitlines() if ln]
    assert p.returncode == 2 and len(lines) == 1 and field in lines[0] and "Traceback" not in p.stderr


def test_bench_hybrid_names_a_missing_checkpoint(tmp_path):
    import os

    env = {**os.environ, "CDC_HYBRID_WEIGHTS": str(tmp_path / "gone.npz")}
    p = subprocess.run([sys.executable, "-m", "services.cli", "bench", "hybrid", "--maps", MAP, "--parts", "grid",
                        "--data-dir", str(tmp_path / "store")], capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 2 and "gone.npz" in p.stderr and "Traceback" not in p.stderr


@pytest.mark.timeout(600)  # 14 episodes, each a worker process of the store's queue
def test_bench_hybrid_runs_resumes_and_reports_paired_verdicts(tmp_path):
    """A tiny real bench through the sweep store: every episode runs once, a rerun reads them all back."""
    argv = [sys.executable, "-m", "services.cli", "bench", "hybrid", "--maps", MAP, "--agents", "12", "--seeds", "2",
            "--steps", "12", "--rch", "0,1", "--parts", "grid,ablation", "--workers", "2", "--json",
            "--data-dir", str(tmp_path / "store"), "--verbose"]
    first = subprocess.run(argv, capture_output=True, text=True, timeout=540)
    assert first.returncode == 0, first.stderr
    import json

    out = json.loads(first.stdout)
    rows = {(r["map"], r["rch"]): r for r in out["grid"]}
    assert rows[(MAP, 0.0)]["vs_local"]["mean"] == 0.0  # r_ch = 0: no DL, hybrid is local-gru exactly
    assert "vs_odrm-astar" in rows[(MAP, 1.0)] and out["ablation"] and out["verdicts"]
    again = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert "0 to run" in again.stderr and json.loads(again.stdout)["grid"] == out["grid"]


def test_bench_hybrid_on_the_ideal_channel_with_a_binding_ablation_budget(tmp_path):
    """``--channel ideal`` loses no packet and keys its own cells; ``--ablation-dl-share`` runs
    the ablation's two controllers under C_DL = round(share K_o), apart from the grid's hybrid."""
    import json

    from services.experiments.grids import hybrid_jobs
    from services.experiments.hybrid import cell_key, checkpoints, hybrid_sweeps, stored_results

    jobs = hybrid_jobs(("grid", "ablation"), (MAP,), (12,), (0.5,), (0, 1), 12, None, 0.25, 1000.0,
                    channel="ideal", ablation_dl_share=0.25)
    abl = [j for j in jobs if j.get("c_dl")]
    assert {j["controller"] for j in abl} == {"hybrid", "hybrid-noeem"} and {j["c_dl"] for j in abl} == {2}
    assert all(j["channel"] == "ideal" for j in jobs)
    ck = {"hybrid": "cloud_server/weights/hybrid.npz"}
    fbl = dict(jobs[1], channel="fbl")
    assert "channel" in json.loads(cell_key(jobs[1], ck)) and "channel" not in json.loads(cell_key(fbl, ck))
    argv = [sys.executable, "-m", "services.cli", "bench", "hybrid", "--maps", MAP, "--agents", "12", "--seeds", "2",
            "--steps", "12", "--rch", "0.5", "--parts", "grid,ablation", "--workers", "2", "--json",
            "--only", "hybrid,hybrid-noeem", "--channel", "ideal", "--ablation-dl-share", "0.25",
            "--data-dir", str(tmp_path / "store")]
    p = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["channel"] == "ideal" and out["ablation"][0]["c_dl"] == 2
    ran = [j for j in jobs if j["controller"] in ("hybrid", "hybrid-noeem")]
    rows = list(stored_results(tmp_path / "store", hybrid_sweeps(ran, checkpoints())).values())
    assert len(rows) == 6 and all(r.get("ul_fbl_loss", 0.0) == 0.0 and r.get("dl_fbl_loss", 0.0) == 0.0 for r in rows)
    assert any(r.get("ul_delivered", 0) > 0 for r in rows)


def test_a_resumed_cloud_training_logs_each_iteration_once_and_ends_where_a_straight_run_does(tmp_path):
    import csv

    from services.train.cloud import CloudConfig, train

    # bc_coef 0: the imitation weight's schedule depends on `iterations`, which differs between the two legs
    base = dict(maps=(MAP,), agents=(12,), rch=(0.5, 1.0), steps=32, rollout=16, eval_every=2, bc_coef=0.0,
                eval_cells=(f"{MAP}/12",), eval_seeds=(1,), eem_rollouts=4, eem_horizon=3, eem_every=2)
    train(CloudConfig(**base, iterations=4, out=str(tmp_path / "straight")), progress=False)
    # a run cut after iteration 1 (its checkpoint falls at an episode's end, as every eval_every
    # that is a multiple of steps / rollout does), then resumed to the end
    cut = str(tmp_path / "cut")
    train(CloudConfig(**base, iterations=2, out=cut), progress=False)
    with open(tmp_path / "cut" / "log.csv", "a") as f:  # a row logged after the checkpoint, then killed
        f.write("2" + "," * (open(tmp_path / "cut" / "log.csv").readline().count(",")) + "\n")
    train(CloudConfig(**base, iterations=4, resume=True, out=cut), progress=False)
    with open(tmp_path / "cut" / "log.csv") as f:
        assert [int(r["iteration"]) for r in csv.DictReader(f)] == [0, 1, 2, 3]
    a = cloud_net.load_npz(str(tmp_path / "straight" / "hybrid.npz")).state_dict()
    b = cloud_net.load_npz(str(tmp_path / "cut" / "hybrid.npz")).state_dict()
    assert all(torch_equal(a[k], b[k]) for k in a)


def test_bench_hybrids_jobs_pack_into_sweeps_that_hold_exactly_those_cells():
    """Every episode of the default bench is one cell of exactly one sweep, and no sweep holds another."""
    import itertools
    import json

    from services.experiments.grids import BENCH_MAPS, hybrid_jobs
    from services.experiments.hybrid import hybrid_sweeps, run_cell

    jobs = hybrid_jobs(("grid", "ablation", "allocator", "timing"), BENCH_MAPS, (64, 128, 256),
                       (0.0, 0.25, 0.5, 0.75, 1.0), list(range(10)), 128, None, 0.25, 1000.0)
    ck = {"hybrid": "cloud_server/weights/hybrid.npz", "hybrid-snr": "cloud_server/weights/hybrid.npz",
          "hybrid-noeem": "cloud_server/weights/hybrid-noeem.npz"}
    sweeps = hybrid_sweeps(jobs, ck)
    cells = []
    for sw in sweeps:
        axes = list(sw["grid"])
        for values in itertools.product(*(sw["grid"][a] for a in axes)):
            cells.append(json.dumps({**sw["base"], **dict(zip(axes, values))}, sort_keys=True))
    assert len(cells) == len(jobs) == len(set(cells)) and len(sweeps) < 20
    assert set(cells) == {json.dumps(run_cell(j), sort_keys=True) for j in jobs}
    assert len({sw["name"] for sw in sweeps}) == len(sweeps)


# The shipped checkpoint, judged as tests/test_local_gru.py judges local-gru: docs/cloud_policy.md's
# claim C3 (`hybrid` >= `local-gru`) on a dense map where the cloud has something to add. Measured
# on random-32-32-20-like gen:random:32x32:0.2:seed=1, 128 agents, 64 steps, r_ch = 0.5, FBL
# channel, batch mode: hybrid - local-gru = +3, +5, +5, +5 for seeds 0-3 (+6.0 mean, 7 of 8 won over
# seeds 0-7, the worst -6), so the margin asked for, a mean of +2 and 3 of 4 seeds, leaves room for
# a CPU on which the episodes take other turns. At r_ch = 1 on 32 steps it was noise (-2.0 mean over
# seeds 0-3), and r_ch = 0.25 was no cheaper. About 25 s of CPU (75 s wall on a loaded 2-core machine).
JUDGE = dict(map="gen:random:32x32:0.2:seed=1", agents=128, steps=64, rch=0.5)
JUDGE_SEEDS = (0, 1, 2, 3)


def test_the_shipped_hybrid_checkpoint_beats_local_gru_paired_over_seeds(monkeypatch):
    from cloud_server.hybrid import WEIGHTS_DIR

    for var in ("CDC_LOCAL_GRU_WEIGHTS", "CDC_HYBRID_WEIGHTS"):
        monkeypatch.delenv(var, raising=False)  # the shipped weights, both sides
    diffs = []
    for seed in JUDGE_SEEDS:
        local = BatchRun(RunConfig(controller="local-gru", seed=seed, **JUDGE)).run()
        run = BatchRun(RunConfig(controller="hybrid", seed=seed, **JUDGE))
        assert run.link.cloud.net is not None and run.link.cloud.weights_path == str(WEIGHTS_DIR / "hybrid.npz")
        hyb = run.run()
        assert hyb["packets"]["delivered"] > 0  # residuals arrived
        diffs.append(hyb["tnct"] - local["tnct"])
    assert np.mean(diffs) >= 2.0 and sum(d > 0 for d in diffs) >= 3, diffs
