"""Actor-critic fine-tuning of the local CNN-GRU policy (``cdc train local --stage ac``).

The paper's stage (ii): from the behaviour-cloned weights (or from scratch: ``init = None``, the
``local-gru-noil`` ablation), an entropy-regularised advantage actor-critic on the paper's reward,
with GAE(beta, lambda), a value loss whose bootstrap targets come from a delayed target network
(a Polyak copy of encoder, GRU and value head that gets no gradient), and an auxiliary BC term
(the expert's action at the states the policy visits) annealed to zero.

Each iteration::

    rollout: `rollout` steps of `envs` lifelong envs at once (one batched forward per step),
             stochastic kernel on, actions sampled from the masked softmax
    rewards: +r_goal on a goal, -c_step, -c_fail per wall/vertex/edge failure,
             -c_wait for a wait away from the goal, +alpha_d * (d_t - d_t+1), -c_comm * (1 - c~)
    targets: GAE with the online values (advantages) and with the target network (returns)
    update:  `epochs` passes over the rollout, recomputed from its first hidden state; the policy
             term is clipped at `clip` (a PPO-style trust region keeps the fine-tuning stable)
    curriculum: cells with N <= a bound that grows from the smallest N to the largest over
             the first `curriculum_frac` of the iterations

Reward choices the paper leaves open: ``alpha_d = 1`` with the distance measured along the grid
(the BFS distance, read from the guide channel: Manhattan distance rewards walking into a dead end
of a maze that points at the goal); ``c_comm = 0`` here, since a local policy never communicates
and a constant penalty changes no gradient (the cloud stage uses it). Rewards are scaled by
``reward_scale`` for the value regression.
"""
from __future__ import annotations

import copy
import json
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from services.learn.local_net import LocalNet, NetConfig, count, export_npz, load_npz, masked_logits
from services.mapf import rng as streams
from services.mapf.env import EnvConfig, LifelongEnv
from services.mapf.heuristics import DistanceCache
from services.train.common import Cell, Expert, Log, evaluate, parse_cells, seed_everything
from services.train.rewards import RewardConfig, displacement, step_rewards  # noqa: F401  (re-exported: cloud.py)


@dataclass
class ACConfig(RewardConfig):
    seed: int = 0
    init: str | None = "runs/train/local-bc/local-gru.npz"  # None: from scratch (local-gru-noil)
    expert: str = "pibt"  # labels for the auxiliary BC term
    maps: tuple[str, ...] = ("maze-32-32-4", "random-32-32-20", "random-64-64-20", "den312d")
    agents: tuple[int, ...] = (32, 64, 128, 256)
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


def gae(r: np.ndarray, v: np.ndarray, v_next: np.ndarray, gamma: float, lam: float) -> np.ndarray:
    """Generalised advantage estimates for (T, A) rewards and values, bootstrapped by v_next (A,).
    The lifelong episode never terminates inside a rollout (a horizon cut is bootstrapped)."""
    t_len = r.shape[0]
    adv = np.zeros_like(r)
    last = np.zeros(r.shape[1], np.float32)
    for t in reversed(range(t_len)):
        nv = v_next if t == t_len - 1 else v[t + 1]
        delta = r[t] + gamma * nv - v[t]
        last = delta + gamma * lam * last
        adv[t] = last
    return adv


class Envs:
    """``envs`` lifelong episodes stepped together; agents of all envs concatenated."""

    def __init__(self, cfg: ACConfig, cells: list[Cell], rng: np.random.Generator, episode: int, n_max: int):
        self.cfg = cfg
        pool = [c for c in cells if c.agents <= n_max] or [min(cells, key=lambda c: c.agents)]
        self.cells = [pool[int(rng.integers(len(pool)))] for _ in range(cfg.envs)]
        self.envs, self.experts = [], []
        for k, c in enumerate(self.cells):
            grid = c.grid(cfg.maps_dir)
            seed = 10_000 + 1000 * cfg.seed + 16 * episode + k
            cache = DistanceCache(grid)
            env = LifelongEnv(grid, EnvConfig(agents=c.agents, steps=cfg.steps, seed=seed, eps=cfg.eps), None, cache)
            self.envs.append(env)
            self.experts.append(Expert(cfg.expert, grid, c.agents, cache, seed, cfg.tau_ms) if cfg.bc_coef > 0 else None)
        self.sizes = [c.agents for c in self.cells]
        self.bounds = np.concatenate([[0], np.cumsum(self.sizes)])

    @property
    def done(self) -> bool:
        return self.envs[0].done

    def observe(self):
        return [e.observe() for e in self.envs]


def cat(obs_list, name):
    return np.concatenate([getattr(o, name) for o in obs_list])


def train(cfg: ACConfig, progress: bool = True) -> dict:
    from tqdm import tqdm

    if cfg.steps % cfg.rollout:
        raise ValueError(f"steps: must be a multiple of rollout ({cfg.rollout}), got {cfg.steps}")
    seed_everything(cfg.seed, cfg.threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=1))
    cells = parse_cells(cfg.maps, cfg.agents)
    eval_cells = [Cell(s.split("/")[0], int(s.split("/")[1])) for s in cfg.eval_cells]
    net = load_npz(cfg.init) if cfg.init else LocalNet(NetConfig())
    if not cfg.init:
        nn.init.zeros_(net.pi.weight)  # a uniform policy at the start
        nn.init.zeros_(net.pi.bias)
    print("local net: %d parameters, %d multiply-adds per agent-step" % count(net))
    target = copy.deepcopy(net)
    for p in target.parameters():
        p.requires_grad_(False)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    rng = np.random.default_rng([cfg.seed, streams.TRAIN_AC])
    log = Log(out, cfg.resume)
    start = agent_steps = 0
    best_resumed = float("-inf")
    state_path = out / "state.pt"
    if cfg.resume and state_path.exists():
        st = torch.load(state_path, weights_only=False)
        net.load_state_dict(st["net"])
        target.load_state_dict(st["target"])
        opt.load_state_dict(st["opt"])
        rng.bit_generator.state = st["rng"]
        torch.set_rng_state(st["torch_rng"])
        start = st["iteration"] + 1
        agent_steps = st.get("agent_steps", 0)
        best_resumed = st.get("best", float("-inf"))
        log.keep_before(start)
        print(f"resumed at iteration {start}")
    n_lo, n_hi = min(cfg.agents), max(cfg.agents)
    per_episode = cfg.steps // cfg.rollout
    t_start = time.perf_counter()
    bar = tqdm(total=cfg.iterations, initial=start, desc="ac", disable=not progress)
    result: dict = {}
    envs = h = h_tgt = None
    best = best_resumed
    for it in range(start, cfg.iterations):
        if envs is None or envs.done:
            frac = min(1.0, it / max(1.0, cfg.curriculum_frac * cfg.iterations))
            n_max = int(round(n_lo + frac * (n_hi - n_lo)))
            envs = Envs(cfg, cells, rng, it // per_episode, n_max)
            a_total = int(envs.bounds[-1])
            h, h_tgt = net.zero_state(a_total), target.zero_state(a_total)
        bc_w = cfg.bc_coef * max(0.0, 1.0 - it / max(1.0, cfg.bc_anneal_frac * cfg.iterations)) if cfg.init else 0.0
        # ---------------------------------------------------------------- rollout
        h0, h0_tgt = h.clone(), h_tgt.clone()
        buf = {k: [] for k in ("fov", "goal_vec", "coords", "mask", "action", "logp", "value", "reward", "label")}
        completed = 0
        for _ in range(cfg.rollout):
            ol = envs.observe()
            fov, gv, co, mask = (cat(ol, k) for k in ("fov", "goal_vec", "coords", "mask"))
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
                completed += int(info.completed.sum())
            for k, v in (("fov", fov), ("goal_vec", gv), ("coords", co), ("mask", mask), ("action", act),
                         ("logp", logp_all.numpy()[np.arange(len(act)), act]), ("value", value.numpy()),
                         ("reward", rew * cfg.reward_scale), ("label", labels)):
                buf[k].append(v)
        ol = envs.observe()
        with torch.no_grad():
            nxt = [torch.from_numpy(cat(ol, k)) for k in ("fov", "goal_vec", "coords")]
            _, v_next, _ = net.step(*nxt, h)
            data = {k: torch.from_numpy(np.stack(buf[k])) for k in ("fov", "goal_vec", "coords", "mask")}
            _, v_tgt, h_tgt_new = target.unroll(data["fov"], data["goal_vec"], data["coords"], h0_tgt)
            _, v_tgt_next, _ = target.step(*nxt, h_tgt_new)
        rew = np.stack(buf["reward"])
        adv = gae(rew, np.stack(buf["value"]), v_next.numpy(), cfg.gamma, cfg.lam)
        ret = gae(rew, v_tgt.numpy(), v_tgt_next.numpy(), cfg.gamma, cfg.lam) + v_tgt.numpy()
        h_tgt = h_tgt_new
        adv_t = torch.from_numpy((adv - adv.mean()) / (adv.std() + 1e-8))
        ret_t = torch.from_numpy(ret.astype(np.float32))
        act_t = torch.from_numpy(np.stack(buf["action"]))
        logp_old = torch.from_numpy(np.stack(buf["logp"]))
        label_t = torch.from_numpy(np.stack(buf["label"]))
        informative = (data["mask"].sum(-1) >= 2).float()
        # ---------------------------------------------------------------- update
        stats = []
        for _ in range(cfg.epochs):
            logits, values, _ = net.unroll(data["fov"], data["goal_vec"], data["coords"], h0)
            logp_all = torch.log_softmax(masked_logits(logits, data["mask"]), -1)
            logp = logp_all.gather(-1, act_t.unsqueeze(-1)).squeeze(-1)
            ratio = torch.exp(logp - logp_old)
            pg = -torch.min(ratio * adv_t, ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * adv_t).mean()
            probs = logp_all.exp()
            ent = -(probs * torch.where(probs > 0, logp_all, torch.zeros_like(logp_all))).sum(-1).mean()
            v_loss = ((values - ret_t) ** 2).mean()
            loss = pg + cfg.value_coef * v_loss - cfg.entropy * ent
            bc = torch.zeros(())
            if bc_w > 0:
                nll = -logp_all.gather(-1, label_t.unsqueeze(-1)).squeeze(-1)
                bc = (nll * informative).sum() / informative.sum().clamp_min(1)
                loss = loss + bc_w * bc
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
            opt.step()
            stats.append((pg.item(), v_loss.item(), ent.item(), bc.item()))
        # Hidden state for the next rollout from the updated network, recomputed over this rollout.
        with torch.no_grad():
            _, _, h = net.unroll(data["fov"], data["goal_vec"], data["coords"], h0)
            for pt, po in zip(target.parameters(), net.parameters()):
                pt.mul_(1 - cfg.target_tau).add_(po, alpha=cfg.target_tau)
        s = np.mean(stats, axis=0)
        agent_steps += cfg.rollout * int(envs.bounds[-1])
        row = {"iteration": it, "agent_steps": agent_steps, "agents": int(envs.bounds[-1]),
               "cells": ";".join(f"{c.map}/{c.agents}" for c in envs.cells), "completed": completed,
               "reward": float(rew.mean() / cfg.reward_scale), "pg": s[0], "value_loss": s[1], "entropy": s[2],
               "bc": s[3], "bc_weight": bc_w, "wall_s": round(time.perf_counter() - t_start, 1)}
        last = it == cfg.iterations - 1 or (time.perf_counter() - t_start) > cfg.wall_budget_s
        if (it + 1) % cfg.eval_every == 0 or last:
            path = out / "local-gru.npz"
            export_npz(net, str(path), meta={"stage": "ac", "seed": cfg.seed, "init": cfg.init, "iteration": it,
                                              "wall_s": row["wall_s"]})
            ev = evaluate(str(path), eval_cells, list(cfg.eval_seeds), cfg.maps_dir, 128)
            row.update({f"eval/{k}": v for k, v in ev.items()})
            (out / "snap").mkdir(exist_ok=True)
            shutil.copyfile(path, out / "snap" / f"it{it}.npz")  # every evaluated export, for model selection
            score = float(np.mean(list(ev.values()))) if ev else float("-inf")
            if score > best:  # model selection on the evaluation seeds (never the benchmark's 0..9)
                best = score
                shutil.copyfile(path, out / "local-gru-best.npz")
            torch.save({"net": net.state_dict(), "target": target.state_dict(), "opt": opt.state_dict(),
                        "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(), "iteration": it,
                        "agent_steps": agent_steps, "best": best}, state_path)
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
