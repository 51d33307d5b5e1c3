"""Actor-critic fine-tuning of the local CNN-GRU policy (``cdc train local --stage ac``).

The paper's stage (ii): from the behaviour-cloned weights (or from scratch: ``init = None``, the
``local-gru-noil`` ablation), an entropy-regularised advantage actor-critic on the paper's reward,
with GAE(beta, lambda), a value loss whose bootstrap targets come from a delayed target network
(a Polyak copy of encoder, GRU and value head that gets no gradient), and an auxiliary BC term
(the expert's action at the states the policy visits) annealed to zero.

Each iteration, as :func:`train` reads top to bottom::

    rollout: `rollout` steps of `envs` lifelong envs at once (one batched forward per step),
             stochastic kernel on, actions sampled from the masked softmax
    rewards: +r_goal on a goal, -c_step, -c_fail per wall/vertex/edge failure,
             -c_wait for a wait away from the goal, +alpha_d * (d_t - d_t+1), -c_comm * (1 - c~)
             (``rl.step_rewards``, shared with the cloud stage)
    targets: GAE with the online values (advantages) and with the target network (returns)
    update:  `epochs` passes over the rollout, recomputed from its first hidden state; the policy
             term is clipped at `clip` (a PPO-style trust region keeps the fine-tuning stable)
    evaluate: every `eval_every` iterations, TNCT through the product's batch runner; the export,
             its snapshot and ``state.pt`` (``resume`` continues from it)
    curriculum: cells with N <= a bound that grows from the smallest N to the largest over
             the first `curriculum_frac` of the iterations

The reward choices the paper leaves open are stated at ``rl.RewardConfig``; rewards, GAE, the PPO
loss and checkpointing are ``rl.py``'s, shared with the cloud stage.
"""
from __future__ import annotations

import copy
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from services.learn.local_net import LocalNet, NetConfig, count, export_npz, load_npz, masked_logits
from services.mapf import rng as streams
from services.mapf.env import EnvConfig, LifelongEnv
from services.mapf.heuristics import DistanceCache
from services.train.common import (Cell, Expert, Log, check_policy, evaluate, net_input, parse_cells,
                                   parse_eval_cells, start_run)
from services.train.rewards import displacement
from services.train.rl import (RewardConfig, anneal, gae, gradient_step, keep_snapshot, load_state, policy_terms,
                               save_state, step_rewards, weighted_nll)


@dataclass
class ACConfig(RewardConfig):
    seed: int = 0
    policy: str = "local-gru"  # or "local-follow" (the on-board plan as a fourth FOV channel)
    init: str | None = "runs/train/local-bc/local-gru.npz"  # None: from scratch (local-gru-noil)
    expert: str = "pibt"  # labels for the auxiliary BC term
    maps: tuple[str, ...] = ("maze-32-32-4", "random-32-32-20", "random-64-64-20", "den312d")
    agents: tuple[int, ...] = (32, 64, 128, 256)
    cells: tuple[str, ...] = ()  # "map/N" training cells added to maps x agents (a map too small for every N)
    maps_dir: str | None = None
    steps: int = 128  # episode horizon (a multiple of rollout)
    eps: tuple[float, float, float] = (0.05, 0.05, 0.0)
    envs: int = 4
    rollout: int = 32
    iterations: int = 600
    wall_budget_s: float = 5400.0  # stop early at this wall time
    curriculum_frac: float = 0.3
    lr: float = 2e-4
    gamma: float = 0.99  # the paper's beta
    lam: float = 0.95
    clip: float = 0.2
    epochs: int = 2
    entropy: float = 0.01
    value_coef: float = 0.5
    target_tau: float = 0.02  # Polyak rate of the delayed target network
    r_follow: float = 0.0  # local-follow: added when a robot enters its plan's next cell (Follower's reward)
    bc_coef: float = 0.5  # auxiliary BC weight at the start, annealed linearly to 0 ...
    bc_anneal_frac: float = 0.5  # ... over this fraction of the iterations
    grad_clip: float = 1.0
    eval_every: int = 50
    eval_cells: tuple[str, ...] = ("maze-32-32-4/128",)
    eval_seeds: tuple[int, ...] = (100, 101)
    threads: int = 1  # one thread: on a shared 2-core box two OpenMP threads spin and run ~50x slower (measured)
    out: str = "runs/train/local-ac"
    resume: bool = False
    tau_ms: float = 20.0


class Envs:
    """``envs`` lifelong episodes stepped together; agents of all envs concatenated."""

    def __init__(self, cfg: ACConfig, cells: list[Cell], rng: np.random.Generator, episode: int, n_max: int):
        self.cfg = cfg
        pool = [c for c in cells if c.agents <= n_max] or [min(cells, key=lambda c: c.agents)]
        self.cells = [pool[int(rng.integers(len(pool)))] for _ in range(cfg.envs)]
        self.envs, self.experts, self.inputs = [], [], []
        for k, c in enumerate(self.cells):
            grid = c.grid(cfg.maps_dir)
            seed = 10_000 + 1000 * cfg.seed + 16 * episode + k
            cache = DistanceCache(grid)
            env = LifelongEnv(grid, EnvConfig(agents=c.agents, steps=cfg.steps, seed=seed, eps=cfg.eps), None, cache)
            self.envs.append(env)
            self.inputs.append(net_input(cfg.policy, grid, c.agents, seed))
            self.experts.append(Expert(cfg.expert, grid, c.agents, cache, seed, cfg.tau_ms) if cfg.bc_coef > 0 else None)
        self.sizes = [c.agents for c in self.cells]
        self.bounds = np.concatenate([[0], np.cumsum(self.sizes)])

    @property
    def done(self) -> bool:
        return self.envs[0].done

    def observe(self):
        return [e.observe() for e in self.envs]

    def fov(self, obs_list) -> np.ndarray:
        """The network's FOV input of every agent (the policy's own input rule, per env)."""
        return np.concatenate([rule(o) for rule, o in zip(self.inputs, obs_list)])


def on_plan(fov: np.ndarray, pos0: np.ndarray, pos1: np.ndarray, width: int) -> np.ndarray:
    """1 where a robot moved onto a cell of the plan it was shown (the FOV's last channel), else 0."""
    dr, dc = displacement(pos0, pos1, width)
    c = fov.shape[-1] // 2
    return fov[np.arange(len(pos0)), -1, c + dr, c + dc] * ((dr != 0) | (dc != 0))


def cat(obs_list, name):
    return np.concatenate([getattr(o, name) for o in obs_list])


def make_nets(cfg: ACConfig) -> tuple[LocalNet, LocalNet]:
    """The policy (from ``init``, or a uniform policy from scratch) and its delayed target copy."""
    in_ch = check_policy(cfg.policy)
    net = load_npz(cfg.init) if cfg.init else LocalNet(NetConfig(in_ch=in_ch))
    if net.cfg.in_ch != in_ch:
        raise ValueError(f"--init: {cfg.init} has {net.cfg.in_ch} FOV channels, --policy {cfg.policy} needs {in_ch}")
    if not cfg.init:
        nn.init.zeros_(net.pi.weight)  # a uniform policy at the start
        nn.init.zeros_(net.pi.bias)
    print("local net: %d parameters, %d multiply-adds per agent-step" % count(net))
    target = copy.deepcopy(net)
    for p in target.parameters():
        p.requires_grad_(False)
    return net, target


def new_episode(cfg: ACConfig, cells: list[Cell], rng: np.random.Generator, it: int, net: LocalNet,
                target: LocalNet) -> tuple[Envs, torch.Tensor, torch.Tensor]:
    """The next episode's envs, on the cells the curriculum allows at iteration ``it``, and zero
    hidden states for the policy and the target network."""
    n_lo, n_hi = min(cfg.agents), max(cfg.agents)
    frac = min(1.0, it / max(1.0, cfg.curriculum_frac * cfg.iterations))
    n_max = int(round(n_lo + frac * (n_hi - n_lo)))
    envs = Envs(cfg, cells, rng, it // (cfg.steps // cfg.rollout), n_max)
    a_total = int(envs.bounds[-1])
    return envs, net.zero_state(a_total), target.zero_state(a_total)


@dataclass
class Rollout:
    """``rollout`` steps of every agent: observations as tensors (T, A, ...), the rest (T, A)."""

    data: dict[str, torch.Tensor]  # fov, goal_vec, coords, mask
    action: np.ndarray
    logp: np.ndarray  # log pi_old(action)
    value: np.ndarray
    reward: np.ndarray  # x reward_scale
    label: np.ndarray  # the expert's action (zeros without the BC term)
    completed: int
    h: torch.Tensor  # the policy's hidden state after the last step
    next_obs: list[torch.Tensor]  # fov, goal_vec, coords after the last step


def rollout(cfg: ACConfig, net: LocalNet, envs: Envs, h: torch.Tensor, rng: np.random.Generator) -> Rollout:
    """Steps the envs ``rollout`` times: one batched forward per step, actions sampled from the
    masked softmax, the expert's labels and the rewards of every agent."""
    buf = {k: [] for k in ("fov", "goal_vec", "coords", "mask", "action", "logp", "value", "reward", "label")}
    completed = 0
    for _ in range(cfg.rollout):
        ol = envs.observe()
        fov = envs.fov(ol)
        gv, co, mask = (cat(ol, k) for k in ("goal_vec", "coords", "mask"))
        with torch.no_grad():
            logits, value, h = net.step(torch.from_numpy(fov), torch.from_numpy(gv), torch.from_numpy(co), h)
            logp_all = torch.log_softmax(masked_logits(logits, torch.from_numpy(mask)), -1)
        p = logp_all.exp().numpy()
        act = np.minimum((p.cumsum(1) < rng.random((len(p), 1))).sum(1), 4)
        labels = np.zeros(len(act), np.int64)
        rew = np.empty(len(act), np.float32)
        for k, (env, o) in enumerate(zip(envs.envs, ol)):
            a, b = envs.bounds[k], envs.bounds[k + 1]
            if envs.experts[k] is not None:
                labels[a:b] = envs.experts[k].actions(env.t, o)
            pos0 = env.pos.copy()
            info = env.step(act[a:b])
            rew[a:b] = step_rewards(cfg, o, info, pos0, env.pos, env.grid.width)
            if cfg.r_follow:
                rew[a:b] += cfg.r_follow * on_plan(fov[a:b], pos0, env.pos, env.grid.width)
            completed += int(info.completed.sum())
        for k, v in (("fov", fov), ("goal_vec", gv), ("coords", co), ("mask", mask), ("action", act),
                     ("logp", logp_all.numpy()[np.arange(len(act)), act]), ("value", value.numpy()),
                     ("reward", rew * cfg.reward_scale), ("label", labels)):
            buf[k].append(v)
    ol = envs.observe()
    return Rollout({k: torch.from_numpy(np.stack(buf[k])) for k in ("fov", "goal_vec", "coords", "mask")},
                   *(np.stack(buf[k]) for k in ("action", "logp", "value", "reward", "label")), completed, h,
                   [torch.from_numpy(envs.fov(ol))] + [torch.from_numpy(cat(ol, k)) for k in ("goal_vec", "coords")])


def targets(cfg: ACConfig, net: LocalNet, target: LocalNet, ro: Rollout,
            h0_tgt: torch.Tensor) -> tuple[np.ndarray, np.ndarray, torch.Tensor]:
    """(advantages: GAE on the online values; returns: GAE on the target network's values plus
    those values; the target network's hidden state after the rollout)."""
    d = ro.data
    with torch.no_grad():
        _, v_next, _ = net.step(*ro.next_obs, ro.h)
        _, v_tgt, h_tgt = target.unroll(d["fov"], d["goal_vec"], d["coords"], h0_tgt)
        _, v_tgt_next, _ = target.step(*ro.next_obs, h_tgt)
    adv = gae(ro.reward, ro.value, v_next.numpy(), cfg.gamma, cfg.lam)
    ret = gae(ro.reward, v_tgt.numpy(), v_tgt_next.numpy(), cfg.gamma, cfg.lam) + v_tgt.numpy()
    return adv, ret, h_tgt


def update(cfg: ACConfig, net: LocalNet, opt, ro: Rollout, h0: torch.Tensor, adv: np.ndarray, ret: np.ndarray,
           bc_w: float) -> np.ndarray:
    """``epochs`` passes over the rollout, unrolled from its first hidden state ``h0``: clipped
    policy gradient + value regression - entropy (+ the annealed BC term). Returns the mean
    (pg, value loss, entropy, bc) over the passes."""
    d = ro.data
    adv_t = torch.from_numpy((adv - adv.mean()) / (adv.std() + 1e-8))
    ret_t = torch.from_numpy(ret.astype(np.float32))
    act_t, logp_old, label_t = (torch.from_numpy(v) for v in (ro.action, ro.logp, ro.label))
    informative = (d["mask"].sum(-1) >= 2).float()
    stats = []
    for _ in range(cfg.epochs):
        logits, values, _ = net.unroll(d["fov"], d["goal_vec"], d["coords"], h0)
        logp_all = torch.log_softmax(masked_logits(logits, d["mask"]), -1)
        # the entropy counts the actions with p > 0: the illegal ones are at -inf
        pg, ent = policy_terms(logp_all, act_t, logp_old, adv_t, cfg.clip, logp_all.exp() > 0)
        v_loss = ((values - ret_t) ** 2).mean()
        loss = pg + cfg.value_coef * v_loss - cfg.entropy * ent
        bc = torch.zeros(())
        if bc_w > 0:
            bc = weighted_nll(logp_all, label_t, informative)
            loss = loss + bc_w * bc
        gradient_step(opt, net, loss, cfg.grad_clip)
        stats.append((pg.item(), v_loss.item(), ent.item(), bc.item()))
    return np.mean(stats, axis=0)


def carry_over(cfg: ACConfig, net: LocalNet, target: LocalNet, ro: Rollout, h0: torch.Tensor) -> torch.Tensor:
    """The hidden state for the next rollout, from the updated network recomputed over this one;
    the target network moves ``target_tau`` of the way to the policy (Polyak)."""
    with torch.no_grad():
        _, _, h = net.unroll(ro.data["fov"], ro.data["goal_vec"], ro.data["coords"], h0)
        for pt, po in zip(target.parameters(), net.parameters()):
            pt.mul_(1 - cfg.target_tau).add_(po, alpha=cfg.target_tau)
    return h


def evaluate_export(cfg: ACConfig, net: LocalNet, out: Path, eval_cells: list[Cell], it: int, row: dict,
                    best: float) -> float:
    """Exports ``POLICY.npz``, adds its evaluation TNCT to ``row``, keeps the snapshot and the
    best export; returns the best score."""
    path = out / f"{cfg.policy}.npz"
    export_npz(net, str(path), meta={"stage": "ac", "policy": cfg.policy, "seed": cfg.seed, "init": cfg.init,
                                      "iteration": it, "wall_s": row["wall_s"]})
    ev = evaluate(str(path), eval_cells, list(cfg.eval_seeds), cfg.maps_dir, 128, controller=cfg.policy)
    row.update({f"eval/{k}": v for k, v in ev.items()})
    score = float(np.mean(list(ev.values()))) if ev else float("-inf")
    return keep_snapshot(path, out, it, score, best, f"{cfg.policy}-best.npz")


def train(cfg: ACConfig, progress: bool = True) -> dict:
    from tqdm import tqdm

    if cfg.steps % cfg.rollout:
        raise ValueError(f"steps: must be a multiple of rollout ({cfg.rollout}), got {cfg.steps}")
    out = start_run(cfg)
    cells, eval_cells = parse_cells(cfg.maps, cfg.agents) + parse_eval_cells(cfg.cells), parse_eval_cells(cfg.eval_cells)
    net, target = make_nets(cfg)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    rng = np.random.default_rng([cfg.seed, streams.TRAIN_AC])
    log = Log(out, cfg.resume)
    state_path, modules = out / "state.pt", {"net": net, "target": target, "opt": opt}
    start, agent_steps, best = 0, 0, float("-inf")
    if cfg.resume and state_path.exists():
        st = load_state(state_path, rng, modules)
        start, agent_steps, best = st["iteration"] + 1, st.get("agent_steps", 0), st.get("best", float("-inf"))
        log.keep_before(start)
        print(f"resumed at iteration {start}")
    t_start = time.perf_counter()
    bar = tqdm(total=cfg.iterations, initial=start, desc="ac", disable=not progress)
    result: dict = {}
    envs = h = h_tgt = None
    for it in range(start, cfg.iterations):
        if envs is None or envs.done:
            envs, h, h_tgt = new_episode(cfg, cells, rng, it, net, target)
        bc_w = anneal(cfg.bc_coef, it, cfg.bc_anneal_frac, cfg.iterations) if cfg.init else 0.0
        # ---------------------------------------------------------------- rollout
        h0, h0_tgt = h.clone(), h_tgt.clone()
        ro = rollout(cfg, net, envs, h, rng)
        adv, ret, h_tgt = targets(cfg, net, target, ro, h0_tgt)
        # ---------------------------------------------------------------- update
        s = update(cfg, net, opt, ro, h0, adv, ret, bc_w)
        h = carry_over(cfg, net, target, ro, h0)
        # ---------------------------------------------------------------- evaluate, checkpoint, log
        agent_steps += cfg.rollout * int(envs.bounds[-1])
        row = {"iteration": it, "agent_steps": agent_steps, "agents": int(envs.bounds[-1]),
               "cells": ";".join(f"{c.map}/{c.agents}" for c in envs.cells), "completed": ro.completed,
               "reward": float(ro.reward.mean() / cfg.reward_scale), "pg": s[0], "value_loss": s[1], "entropy": s[2],
               "bc": s[3], "bc_weight": bc_w, "wall_s": round(time.perf_counter() - t_start, 1)}
        last = it == cfg.iterations - 1 or (time.perf_counter() - t_start) > cfg.wall_budget_s
        if (it + 1) % cfg.eval_every == 0 or last:
            best = evaluate_export(cfg, net, out, eval_cells, it, row, best)
            save_state(state_path, rng, modules, iteration=it, agent_steps=agent_steps, best=best)
        log.write(row)
        if "eval/" + (f"{eval_cells[0].map}/{eval_cells[0].agents}" if eval_cells else "") in row:
            log.plot("iteration", "actor-critic, eval TNCT" + (" (from BC)" if cfg.init else " (from scratch)"))
            result = row
            bar.set_postfix({k[5:]: v for k, v in row.items() if k.startswith("eval/")})
        bar.update(1)
        if last:
            break
    bar.close()
    return result
