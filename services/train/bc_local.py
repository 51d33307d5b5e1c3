"""Behaviour cloning of the local CNN-GRU policy (``cdc train local --stage bc``).

The paper's stage (i): masked negative log-likelihood (eq. 4) of expert actions, Adam, truncated
back-propagation through time over whole agent trajectories; then optional DAgger rounds in
which the student drives and the expert relabels the states it visits.

    for round in 0..dagger_rounds (as :func:`train` reads top to bottom):
        rollout:  round 0: expert episodes (every (map, N) cell) -> pool of (T, agents) trajectories;
                  later rounds: student episodes relabelled by the expert join the pool
        update:   epochs over the pool: unroll 128 steps, gradient cut every ``tbptt`` steps
        evaluate: through BatchRun (TNCT); log, checkpoint (``state.pt`` and the pool)

Stay bias: the experts wait a lot (ODrM ~46 % of samples, PIBT ~14 %), and a cloned policy that
waits too often deadlocks. Samples whose only legal action is stay carry no information and get
weight 0; stay labels are down-weighted so that their weighted share is at most ``stay_share``
(``stay_share = 1`` turns the remedy off). Its measured effect is in the README's ablation table.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from services.learn.local_net import LocalNet, NetConfig, count, export_npz, masked_logits
from services.mapf import rng as streams
from services.mapf.env import EnvConfig, LifelongEnv
from services.mapf.heuristics import DistanceCache
from services.train.common import (Cell, Expert, Log, check_policy, evaluate, net_input, parse_cells,
                                   parse_eval_cells, start_run)
from services.train.rl import gradient_step, load_state, save_state, weighted_nll


@dataclass
class BCConfig:
    seed: int = 0
    policy: str = "local-gru"  # or "local-follow" (the on-board plan as a fourth FOV channel)
    expert: str = "pibt"  # "pibt" or "odrm" (the paper's ODrM* expert)
    maps: tuple[str, ...] = ("maze-32-32-4", "random-32-32-20", "random-64-64-20", "den312d")
    agents: tuple[int, ...] = (32, 64, 128, 256)
    cells: tuple[str, ...] = ()  # "map/N" training cells added to maps x agents (a map too small for every N)
    maps_dir: str | None = None
    episodes: int = 2  # expert episodes per cell (seeds 1000 + ...; evaluation uses seeds < 1000)
    steps: int = 128
    eps: tuple[float, float, float] = (0.05, 0.05, 0.0)  # the stochastic kernel, on in training too
    epochs: int = 6  # per round
    dagger_rounds: int = 2
    dagger_episodes: int = 1  # student episodes per cell and round
    batch: int = 64  # trajectories per minibatch
    tbptt: int = 32  # gradient cut every tbptt steps
    lr: float = 1e-3
    lr_final: float = 2e-4  # cosine decay to this over all epochs
    grad_clip: float = 1.0
    stay_share: float = 0.15
    recurrent: bool = True
    eval_cells: tuple[str, ...] = ("maze-32-32-4/128",)
    eval_seeds: tuple[int, ...] = (100, 101)
    threads: int = 1  # one thread: on a shared 2-core box two OpenMP threads spin and run ~50x slower (measured)
    out: str = "runs/train/local-bc"
    resume: bool = False
    stop_after: int = -1  # stop after this round (-1: run every round); --resume continues from there
    tau_ms: float = 20.0


POOL = ("fov", "goal_vec", "coords", "mask", "label")  # the columns of a trajectory pool


def collect(cfg: BCConfig, cells: list[Cell], episodes: int, seed0: int, student: LocalNet | None,
            rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Episodes on every cell -> trajectories (T, M, ...) with the expert's label at every state.
    ``student`` None: the expert drives; else the student samples its actions and drives."""
    cols: dict[str, list] = {k: [] for k in POOL}
    for ci, c in enumerate(cells):
        grid = c.grid(cfg.maps_dir)
        for e in range(episodes):
            seed = seed0 + 97 * ci + e
            cache = DistanceCache(grid)
            env = LifelongEnv(grid, EnvConfig(agents=c.agents, steps=cfg.steps, seed=seed, eps=cfg.eps), None, cache)
            expert = Expert(cfg.expert, grid, c.agents, cache, seed, cfg.tau_ms)
            fov_of = net_input(cfg.policy, grid, c.agents, seed)
            h = None if student is None else student.zero_state(c.agents)
            traj = {k: [] for k in cols}
            while not env.done:
                obs = env.observe()
                fov = fov_of(obs)
                label = expert.actions(env.t, obs)
                act = label
                if student is not None:
                    with torch.no_grad():
                        logits, _, h = student.step(torch.from_numpy(fov), torch.from_numpy(obs.goal_vec),
                                                    torch.from_numpy(obs.coords), h)
                        p = torch.softmax(masked_logits(logits, torch.from_numpy(obs.mask)), -1).numpy()
                    act = (p.cumsum(1) < rng.random((c.agents, 1))).sum(1).clip(0, 4)
                for k, v in (("fov", fov), ("goal_vec", obs.goal_vec), ("coords", obs.coords),
                             ("mask", obs.mask), ("label", label)):
                    traj[k].append(v)
                env.step(act)
            for k in cols:
                cols[k].append(np.stack(traj[k]))  # (T, N, ...)
    return {k: np.concatenate(v, axis=1) for k, v in cols.items()}


def merge(pool: dict | None, new: dict) -> dict:
    return new if pool is None else {k: np.concatenate([pool[k], new[k]], axis=1) for k in pool}


def sample_weights(mask: np.ndarray, label: np.ndarray, stay_share: float) -> tuple[np.ndarray, float]:
    """Per-sample loss weights: 0 where stay is the only legal action; stay labels scaled so that
    their weighted share of the informative samples is at most ``stay_share``."""
    informative = mask.sum(-1) >= 2
    stay = informative & (label == 0)
    frac = stay.sum() / max(informative.sum(), 1)
    w_stay = 1.0
    if 0 < stay_share < 1 and frac > stay_share:
        w_stay = stay_share * (1 - frac) / (frac * (1 - stay_share))
    w = informative.astype(np.float32)
    w[stay] = w_stay
    return w, float(w_stay)


def bc_loss(net: LocalNet, batch: dict, h0: torch.Tensor, weights: torch.Tensor):
    """Masked NLL over a (T, B) chunk -> (loss, correct count, counted samples, h_T)."""
    logits, _, h = net.unroll(batch["fov"], batch["goal_vec"], batch["coords"], h0)
    logp = torch.log_softmax(masked_logits(logits, batch["mask"]), -1)
    loss = weighted_nll(logp, batch["label"], weights)
    counted = weights > 0
    correct = ((logp.argmax(-1) == batch["label"]) & counted).sum()
    return loss, int(correct), int(counted.sum()), h


def to_torch(pool: dict, cols: np.ndarray, t0: int, t1: int) -> dict:
    return {k: torch.from_numpy(np.ascontiguousarray(v[t0:t1, cols])) for k, v in pool.items()}


def accuracy(net: LocalNet, pool: dict, cfg: BCConfig) -> float:
    """Greedy accuracy on the informative samples (the held-out split)."""
    correct = total = 0
    m = pool["label"].shape[1]
    with torch.no_grad():
        for s in range(0, m, 256):
            cols = np.arange(s, min(m, s + 256))
            b = to_torch(pool, cols, 0, pool["label"].shape[0])
            w = torch.from_numpy((b["mask"].numpy().sum(-1) >= 2).astype(np.float32))
            _, c, n, _ = bc_loss(net, b, net.zero_state(len(cols)), w)
            correct, total = correct + c, total + n
    return correct / max(total, 1)


def fit_epoch(cfg: BCConfig, net: LocalNet, opt, pool: dict, weights: np.ndarray, rng: np.random.Generator,
              bar) -> tuple[float, float]:
    """One epoch over the pool in shuffled minibatches of trajectories, truncated BPTT every
    ``tbptt`` steps -> (mean loss, training accuracy on the counted samples)."""
    t_len, m = pool["label"].shape
    perm = rng.permutation(m)
    losses, correct, counted = [], 0, 0
    for s in range(0, m, cfg.batch):
        cols = np.sort(perm[s:s + cfg.batch])
        h = net.zero_state(len(cols))
        for t0 in range(0, t_len, cfg.tbptt):
            b = to_torch(pool, cols, t0, t0 + cfg.tbptt)
            w = torch.from_numpy(np.ascontiguousarray(weights[t0:t0 + cfg.tbptt, cols]))
            loss, c, n, h = bc_loss(net, b, h, w)
            gradient_step(opt, net, loss, cfg.grad_clip)
            h = h.detach()
            losses.append(loss.item())
            correct, counted = correct + c, counted + n
        bar.update(1)
        bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}")
    return float(np.mean(losses)), correct / max(counted, 1)


def evaluate_export(cfg: BCConfig, net: LocalNet, out: Path, eval_cells: list[Cell], val: dict, rnd: int,
                    row: dict) -> None:
    """At a round's end: held-out accuracy, the exports (``local-gru.npz`` and the round's own;
    BC-only = round 0) and their evaluation TNCT, into ``row``."""
    row["val_acc"] = accuracy(net, val, cfg)
    export_npz(net, str(out / f"{cfg.policy}.npz"), meta=_meta(cfg, row))
    export_npz(net, str(out / f"{cfg.policy}-round{rnd}.npz"), meta=_meta(cfg, row))
    ev = evaluate(str(out / f"{cfg.policy}.npz"), eval_cells, list(cfg.eval_seeds), cfg.maps_dir, cfg.steps,
                  controller=cfg.policy)
    row.update({f"eval/{k}": v for k, v in ev.items()})


def train(cfg: BCConfig, progress: bool = True) -> dict:
    from tqdm import tqdm

    in_ch = check_policy(cfg.policy)
    out = start_run(cfg)
    cells, eval_cells = parse_cells(cfg.maps, cfg.agents) + parse_eval_cells(cfg.cells), parse_eval_cells(cfg.eval_cells)
    net = LocalNet(NetConfig(recurrent=cfg.recurrent, in_ch=in_ch))
    params, macs = count(net)
    print(f"local net: {params} parameters, {macs} multiply-adds per agent-step")
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    total_epochs = cfg.epochs * (cfg.dagger_rounds + 1)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=total_epochs, eta_min=cfg.lr_final)
    rng = np.random.default_rng([cfg.seed, streams.TRAIN_BC])
    log = Log(out, cfg.resume)
    state_path, modules = out / "state.pt", {"net": net, "opt": opt, "sched": sched}
    start_round, pool = 0, None
    if cfg.resume and state_path.exists():
        st = load_state(state_path, rng, modules)
        start_round = st["round"] + 1
        pool = {k: np.load(out / f"pool_{k}.npy") for k in POOL}
        print(f"resumed after round {st['round']} ({pool['label'].shape[1]} trajectories)")
    val = collect(cfg, cells, 1, 5000 + cfg.seed, None, rng) if start_round <= cfg.dagger_rounds else None
    t_start = time.perf_counter()
    result = {}
    for rnd in range(start_round, cfg.dagger_rounds + 1):
        # ---------------------------------------------------------------- rollout (expert, then DAgger)
        if rnd == 0:
            pool = collect(cfg, cells, cfg.episodes, 1000 + 10 * cfg.seed, None, rng)
        else:
            pool = merge(pool, collect(cfg, cells, cfg.dagger_episodes, 2000 + 100 * rnd + 10 * cfg.seed, net, rng))
        weights, w_stay = sample_weights(pool["mask"], pool["label"], cfg.stay_share)
        t_len, m = pool["label"].shape
        bar = tqdm(total=cfg.epochs * ((m + cfg.batch - 1) // cfg.batch), desc=f"bc round {rnd}", file=None,
                   disable=not progress)
        for epoch in range(cfg.epochs):
            # ------------------------------------------------------------ update
            loss, train_acc = fit_epoch(cfg, net, opt, pool, weights, rng, bar)
            sched.step()
            # ------------------------------------------------------------ evaluate (at the round's end), log
            row = {"round": rnd, "epoch": epoch, "epochs_total": rnd * cfg.epochs + epoch + 1,
                   "samples": int(t_len * m), "loss": loss, "train_acc": train_acc,
                   "stay_weight": w_stay, "wall_s": round(time.perf_counter() - t_start, 1)}
            last = epoch == cfg.epochs - 1
            if last:
                evaluate_export(cfg, net, out, eval_cells, val, rnd, row)
            log.write(row)
            if last:
                log.plot("epochs_total", f"BC ({cfg.expert} expert), eval TNCT")
                result = row
        bar.close()
        # ---------------------------------------------------------------- checkpoint
        save_state(state_path, rng, modules, round=rnd)
        for k, v in pool.items():
            np.save(out / f"pool_{k}.npy", v)
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in result.items()}))
        if rnd == cfg.stop_after:
            break
    return result


def _meta(cfg: BCConfig, row: dict) -> dict:
    return {"stage": "bc", "policy": cfg.policy, "seed": cfg.seed, "expert": cfg.expert, "dagger_rounds": cfg.dagger_rounds,
            "epochs": row.get("epochs_total"), "wall_s": row.get("wall_s"), "val_acc": row.get("val_acc")}
