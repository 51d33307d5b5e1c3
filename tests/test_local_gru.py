"""The learned local policy: network, NumPy runtime, controller, training stages, checkpoints."""
from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest
import torch

from edge_agent.gru_net import CheckpointError, GruNet
from edge_agent.local_gru import WEIGHTS_DIR, LocalGru
from services.learn.local_net import LocalNet, NetConfig, count, export_npz, load_npz, masked_logits
from services.mapf.controller import select_actions
from services.mapf.env import EnvConfig, LifelongEnv
from services.mapf.heuristics import DistanceCache
from services.mapf.maps import resolve_map
from tests.conftest import GEN_MAP, run_cdc

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory):
    torch.manual_seed(3)
    net = LocalNet()
    with torch.no_grad():  # larger weights than the init: exercises saturation of the gates
        for p in net.parameters():
            p.mul_(2.0)
    path = tmp_path_factory.mktemp("w") / "random.npz"
    export_npz(net, str(path))
    return net, path


def _env(n=24, seed=0, spec="gen:maze:24x24:2:seed=3"):
    grid = resolve_map(spec)
    return grid, LifelongEnv(grid, EnvConfig(agents=n, steps=64, seed=seed), None, DistanceCache(grid))


def test_budget_parameters_and_macs():
    params, macs = count(LocalNet())
    assert params == 151_686 and params <= 200_000
    assert macs == 355_760


@pytest.mark.parametrize("recurrent, in_ch", [(True, 3), (False, 3), (True, 4)])  # 4: local-follow's plan channel
def test_numpy_equals_torch_on_random_inputs(tmp_path, recurrent, in_ch):
    torch.manual_seed(1)
    net = LocalNet(NetConfig(recurrent=recurrent, in_ch=in_ch))
    export_npz(net, str(tmp_path / "w.npz"))
    g = GruNet(tmp_path / "w.npz")
    assert g.in_ch == in_ch
    rng = np.random.default_rng(0)
    b = 53
    fov = rng.uniform(-1, 1, (b, in_ch, 7, 7)).astype(np.float32)
    gv, co = rng.standard_normal((b, 2)).astype(np.float32), rng.random((b, 2)).astype(np.float32)
    h = rng.standard_normal((b, 128)).astype(np.float32)
    logits, value, h1 = g.step(fov, gv, co, h)
    with torch.no_grad():
        tl, tv, th = net.step(*(torch.from_numpy(x) for x in (fov, gv, co, h)))
    np.testing.assert_allclose(logits, tl.numpy(), atol=1e-5, rtol=0)
    np.testing.assert_allclose(value, tv.numpy(), atol=1e-5, rtol=0)
    np.testing.assert_allclose(h1, th.numpy(), atol=1e-5, rtol=0)


@pytest.mark.parametrize("recurrent", [True, False])
def test_an_agents_step_is_the_same_bits_in_any_batch(tmp_path, recurrent):
    """Bit for bit, not to a tolerance: an edge process runs the agents it hosts as one batch and
    batch mode runs all agents as one, and the sampled action (an inverse CDF against a uniform)
    and the int8 h_t on the UL must not depend on the split. A single 2-D GEMM over all rows
    breaks this on some CPUs and batch sizes (see edge_agent/gru_net.py); run under
    `make test-portable`'s dispatches too."""
    torch.manual_seed(2)
    export_npz(LocalNet(NetConfig(recurrent=recurrent)), str(tmp_path / "w.npz"))
    g = GruNet(tmp_path / "w.npz")
    rng = np.random.default_rng(4)
    n = 97
    fov = (rng.random((n, 3, 7, 7)) < 0.3).astype(np.float32)
    gv, co = rng.standard_normal((n, 2)).astype(np.float32), rng.random((n, 2)).astype(np.float32)
    h = (0.5 * rng.standard_normal((n, 128))).astype(np.float32)
    whole = g.step(fov, gv, co, h)
    for size in (1, 2, 3, 5, 7, 12, 16, 31, 33, 64):
        for start in sorted({0, 1, (n - size) // 2, n - size}):
            part = slice(start, start + size)
            got = g.step(fov[part], gv[part], co[part], h[part])
            for name, a, b in zip(("logits", "value", "h_t"), got, whole):
                np.testing.assert_array_equal(a, b[part], err_msg=f"{name}, agents {start}..{start + size - 1}")
    perm = rng.permutation(n)  # and in any order
    for a, b in zip(g.step(fov[perm], gv[perm], co[perm], h[perm]), whole):
        np.testing.assert_array_equal(a, b[perm])


def test_numpy_equals_torch_on_real_observations_over_an_episode(random_weights):
    net, path = random_weights
    g = GruNet(path)
    _, env = _env()
    h_np, h_t = g.zero_state(env.n), net.zero_state(env.n)
    rng = np.random.default_rng(1)
    for _ in range(20):  # the recurrence over many steps: errors must not grow
        obs = env.observe()
        logits, _, h_np = g.step(obs.fov, obs.goal_vec, obs.coords, h_np)
        with torch.no_grad():
            tl, _, h_t = net.step(torch.from_numpy(obs.fov), torch.from_numpy(obs.goal_vec),
                                  torch.from_numpy(obs.coords), h_t)
        np.testing.assert_allclose(logits, tl.numpy(), atol=1e-5, rtol=0)
        np.testing.assert_allclose(h_np, h_t.numpy(), atol=1e-5, rtol=0)
        env.step(select_actions(logits, obs.mask, True, rng.random(env.n)))


def test_mask_gives_illegal_actions_zero_probability(random_weights):
    net, path = random_weights
    _, env = _env(n=40)
    obs = env.observe()
    assert (~obs.mask).any()  # the map has walls next to some agents
    ctrl = LocalGru(path)
    ctrl.reset(env.grid, np.arange(env.n), env.cache, 0)
    logits = ctrl.act(obs)
    p = torch.softmax(masked_logits(torch.from_numpy(logits), torch.from_numpy(obs.mask)), -1).numpy()
    assert (p[~obs.mask] == 0).all()
    np.testing.assert_allclose(p.sum(1), 1.0, atol=1e-6)
    # Sampling at every quantile never returns an illegal action.
    for u in np.linspace(0, 1 - 1e-12, 101):
        a = select_actions(logits, obs.mask, True, np.full(env.n, u))
        assert obs.mask[np.arange(env.n), a].all()


def test_hidden_state_carried_and_reset(random_weights):
    _, path = random_weights
    grid, env = _env(n=8)
    ctrl = LocalGru(path)
    ctrl.reset(grid, np.arange(8), env.cache, 0)
    assert ctrl.hidden_dim == 128 and not ctrl.hidden.any()
    obs = env.observe()
    ctrl.act(obs)
    h1 = ctrl.hidden.copy()
    assert np.abs(h1).min(axis=1).max() > 0  # every robot's state changed from zero
    ctrl.act(obs)  # same observation, different history -> different state
    assert not np.allclose(ctrl.hidden, h1)
    # Carried: the second step equals one GruNet step from h1.
    _, _, expect = GruNet(path).step(obs.fov, obs.goal_vec, obs.coords, h1)
    np.testing.assert_array_equal(ctrl.hidden, expect)
    # A subset of the hosted agents updates only their rows.
    before = ctrl.hidden.copy()
    sub = obs.subset(np.array([2, 5]))
    ctrl.act(sub)
    changed = np.flatnonzero(np.abs(ctrl.hidden - before).max(1) > 0)
    assert changed.tolist() == [2, 5]
    np.testing.assert_array_equal(ctrl.hidden_of_rows(sub), ctrl.hidden[[2, 5]])
    ctrl.reset(grid, np.arange(8), env.cache, 0)  # a restarted robot starts from zeros
    assert not ctrl.hidden.any()


def test_gae_against_hand_computed_example():
    from services.train.ac_local import gae

    r = np.array([[1.0], [0.0], [2.0]], np.float32)
    v = np.array([[0.5], [1.0], [0.0]], np.float32)
    v_next = np.array([3.0], np.float32)
    g, lam = 0.9, 0.5
    d2 = 2.0 + g * 3.0 - 0.0  # 4.7
    d1 = 0.0 + g * 0.0 - 1.0  # -1.0
    d0 = 1.0 + g * 1.0 - 0.5  # 1.4
    a2 = d2
    a1 = d1 + g * lam * a2  # 1.115
    a0 = d0 + g * lam * a1  # 1.90175
    np.testing.assert_allclose(gae(r, v, v_next, g, lam)[:, 0], [a0, a1, a2], rtol=1e-6)


def test_step_rewards_follow_the_paper_table():
    from services.train.ac_local import ACConfig, step_rewards

    grid = resolve_map("gen:empty:8x8")
    env = LifelongEnv(grid, EnvConfig(agents=2, steps=4, seed=0, eps=(0.0, 0.0, 0.0)), None, DistanceCache(grid))
    env.pos[:] = [grid.cell(0, 0), grid.cell(0, 2)]
    env.occ[:] = -1
    env.occ[env.pos] = [0, 1]
    env.goals[:] = [grid.cell(0, 1), grid.cell(5, 5)]
    env._refresh_fields(np.arange(2))
    obs = env.observe()
    pos0 = env.pos.copy()
    info = env.step(np.array([4, 3]))  # both move right/left into (0, 1): a vertex conflict
    r = step_rewards(ACConfig(), obs, info, pos0, env.pos, grid.width)
    moved = info.moved
    assert moved.sum() == 1  # one winner
    w = int(np.flatnonzero(moved)[0])
    loser = 1 - w
    # The loser: step penalty, conflict, wait, no distance change.
    assert r[loser] == pytest.approx(-0.1 - 10 - 1)
    if w == 0:  # agent 0 reached its goal: +100, -0.1, -10 (it was a contender), +1 closer
        assert r[0] == pytest.approx(100 - 0.1 - 10 + 1)
    else:  # agent 1 moved left, one step further from (5, 5)
        assert r[1] == pytest.approx(-0.1 - 10 - 1)


def _tiny_bc(out, seed=0, epochs=2, rounds=0, **kw):
    from services.train.bc_local import BCConfig, train

    return train(BCConfig(seed=seed, maps=("gen:maze:16x16:2:seed=1",), agents=(12,), episodes=2, steps=32,
                          epochs=epochs, dagger_rounds=rounds, batch=8, tbptt=16, lr=3e-3,
                          eval_cells=("gen:maze:16x16:2:seed=1/12",), eval_seeds=(100,), out=str(out), **kw),
                 progress=False)


def test_bc_loss_falls_on_a_tiny_dataset(tmp_path):
    _tiny_bc(tmp_path, epochs=6)
    rows = list(csv.DictReader(open(tmp_path / "log.csv")))
    losses = [float(r["loss"]) for r in rows]
    assert len(losses) == 6
    assert losses[-1] < 0.8 * losses[0]
    assert float(rows[-1]["val_acc"]) > 0.4  # well above a uniform guess over the legal moves
    assert (tmp_path / "curve.png").stat().st_size > 0 and (tmp_path / "curve.svg").stat().st_size > 0
    GruNet(tmp_path / "local-gru.npz")  # the export loads on the edge


def test_bc_with_dagger_and_resume(tmp_path):
    full = _tiny_bc(tmp_path / "a", epochs=1, rounds=1)
    first = _tiny_bc(tmp_path / "b", epochs=1, rounds=1, stop_after=0)  # round 0 only ...
    assert first["round"] == 0
    resumed = _tiny_bc(tmp_path / "b", epochs=1, rounds=1, resume=True)  # ... then resume into round 1
    assert full["samples"] == resumed["samples"] == 32 * 12 * 3  # 2 expert episodes + 1 DAgger episode
    wa, wb = np.load(tmp_path / "a" / "local-gru.npz"), np.load(tmp_path / "b" / "local-gru.npz")
    for k in wa.files:
        if k != "__info__":
            np.testing.assert_array_equal(wa[k], wb[k])


def test_bc_training_is_deterministic_for_a_seed(tmp_path):
    _tiny_bc(tmp_path / "a", epochs=1)
    _tiny_bc(tmp_path / "b", epochs=1)
    _tiny_bc(tmp_path / "c", seed=1, epochs=1)
    a, b, c = (np.load(tmp_path / d / "local-gru.npz") for d in "abc")
    assert all(np.array_equal(a[k], b[k]) for k in a.files if k != "__info__")
    assert not np.array_equal(a["fc.weight"], c["fc.weight"])


def _tiny_ac(out, init, seed=0):
    from services.train.ac_local import ACConfig, train

    return train(ACConfig(seed=seed, init=init, maps=("gen:maze:16x16:2:seed=1",), agents=(8, 12), steps=16,
                          envs=2, rollout=8, iterations=2, epochs=2, eval_every=2,
                          eval_cells=("gen:maze:16x16:2:seed=1/8",), eval_seeds=(100,), out=str(out)), progress=False)


def test_ac_two_iterations_are_deterministic_and_update_the_weights(tmp_path, random_weights):
    _, path = random_weights
    ra = _tiny_ac(tmp_path / "a", str(path))
    _tiny_ac(tmp_path / "b", str(path))
    a, b = np.load(tmp_path / "a" / "local-gru.npz"), np.load(tmp_path / "b" / "local-gru.npz")
    assert all(np.array_equal(a[k], b[k]) for k in a.files if k != "__info__")
    init = np.load(path)
    assert not np.array_equal(a["pi.weight"], init["pi.weight"])
    rows = list(csv.DictReader(open(tmp_path / "a" / "log.csv")))
    assert ra["iteration"] == 1 and len(rows) == 2
    assert float(rows[0]["bc_weight"]) == 0.5 and float(rows[0]["bc"]) > 0  # the auxiliary BC term, annealed
    assert float(rows[1]["bc_weight"]) == 0.0
    _tiny_ac(tmp_path / "c", None)  # from scratch (the no-imitation ablation)
    c = np.load(tmp_path / "c" / "local-gru.npz")
    assert json.loads(str(c["__info__"]))["meta"]["init"] is None


@pytest.mark.parametrize("name", ["local-gru.npz", "local-gru-noil.npz", "local-follow.npz"])
def test_shipped_checkpoints_are_small_and_load(name):
    p = WEIGHTS_DIR / name
    assert p.stat().st_size < 5 * 2**20
    g = GruNet(p)
    assert g.d_h == 128 and g.recurrent
    assert g.meta.get("seed") is not None and g.meta.get("stage") == "ac"


def test_cdc_run_with_shipped_local_gru_beats_stay():
    env = {k: v for k, v in os.environ.items() if not k.startswith("CDC_LOCAL_GRU")}
    out = {}
    for c in ("local-gru", "stay", "astar-plain"):
        r = run_cdc("run", "--mode", "batch", "--controller", c, "--map", GEN_MAP, "--agents", "64", "--steps", "128",
                    "--seed", "3", "--json", env=env)
        assert r.returncode == 0, r.stderr
        out[c] = json.loads(r.stdout)["tnct"]
    assert out["stay"] == 0
    assert out["local-gru"] > out["astar-plain"] > 0


@pytest.mark.parametrize("damage", ["missing", "garbage", "wrong-shape", "wrong-format", "nan"])
def test_bad_checkpoint_is_one_line_error_naming_file_and_field(tmp_path, random_weights, damage):
    net, _ = random_weights
    p = tmp_path / "bad.npz"
    field = None
    if damage == "garbage":
        p.write_bytes(b"not a zip file at all")
    elif damage != "missing":
        export_npz(net, str(p))
        z = dict(np.load(p))
        if damage == "wrong-shape":
            z["gru.weight_hh"] = z["gru.weight_hh"][:, :64]
            field = "gru.weight_hh"
        elif damage == "wrong-format":
            info = json.loads(str(z["__info__"]))
            info["format"] = "something-else"
            z["__info__"] = np.array(json.dumps(info))
            field = "format"
        else:
            z["pi.bias"] = np.full(5, np.nan, np.float32)
            field = "pi.bias"
        np.savez(p, **z)
    with pytest.raises(CheckpointError) as e:
        GruNet(p)
    msg = str(e.value)
    assert "\n" not in msg and str(p) in msg
    if field:
        assert field in msg
    r = run_cdc("run", "--mode", "batch", "--controller", "local-gru", "--map", GEN_MAP, "--agents", "8",
                "--steps", "4", env={"CDC_LOCAL_GRU_WEIGHTS": str(p)})
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cdc: error:") and str(p) in lines[0], r.stderr


def test_lockstep_service_equals_batch_with_shipped_local_gru(tmp_path):
    """The shipped policy alone (no cloud) over 2 edge processes, lockstep: the same TNCT and
    events as batch mode (sampling keyed by (seed, step, agent), hidden states per edge)."""
    from services.runner.batch import BatchRun
    from services.runner.config import RunConfig
    from services.runner.service import run_service

    cfg = dict(map=GEN_MAP, agents=24, steps=24, seed=2, controller="local-gru", edge_processes=2)
    b = BatchRun(RunConfig(**cfg)).run()
    s = run_service(RunConfig(mode="service", lockstep=True, **cfg), run_dir=tmp_path / "svc")
    assert b["tnct"] > 0
    assert s["tnct"] == b["tnct"] and s["events"] == b["events"]
    assert s["handler_errors"]["edges"] == 0 and s["bad_messages"]["edges"] == 0


@pytest.mark.parametrize("splits", [(1, 23), (5, 7, 12), (3, 3, 3, 3, 3, 3, 3, 3)])
def test_edge_splits_give_the_same_logits_hidden_states_and_sampled_actions_as_one_batch(splits):
    """What lockstep service mode relies on, in-process and over uneven splits: edges hosting
    agents (1, 23), (5, 7, 12), ... each run one LocalGru over their own rows, and every step's
    logits, h_t (the int8 UL payload is a function of it) and sampled actions are the bits one
    controller over all 24 agents gives, with the shipped weights and uniforms keyed by agent."""
    from edge_agent.core import selection_uniforms

    path = WEIGHTS_DIR / "local-gru.npz"  # the shipped policy, whatever CDC_LOCAL_GRU_WEIGHTS says
    grid, world = _env(n=24, seed=1)
    bounds = np.cumsum((0,) + splits)
    parts = [np.arange(a, b) for a, b in zip(bounds[:-1], bounds[1:])]
    whole = LocalGru(path)
    whole.reset(grid, np.arange(24), world.cache, 0)
    edges = [LocalGru(path) for _ in parts]
    for e, ids in zip(edges, parts):
        e.reset(grid, ids, world.cache, 0)
    for _ in range(12):
        obs = world.observe()
        logits = whole.act(obs)
        u = selection_uniforms(7, obs)
        actions = select_actions(logits, obs.mask, True, u)
        for e, ids in zip(edges, parts):
            sub = obs.subset(ids)
            np.testing.assert_array_equal(e.act(sub), logits[ids])
            np.testing.assert_array_equal(e.hidden_of_rows(sub), whole.hidden[ids])
            np.testing.assert_array_equal(select_actions(logits[ids], sub.mask, True, selection_uniforms(7, sub)),
                                          actions[ids])
        world.step(actions)
