"""PPO over the robots vector env (CleanRL style: one file, the loop written out).

One small policy acts for every robot of a lifelong episode (``services.envs.vector_env.RobotsVectorEnv``:
the robots are the sub-environments), under the same channel a batch run has: UL grants, FBL
losses, the DL that reaches a robot carries the cloud controller's move (``controller``, PIBT by
default, with r_ch = 0.25: about a quarter of the robots get a UL grant each step). The observation
is what the edge sees (7x7 FOV: obstacles, agents, guide; goal vector; position) plus that DL; the
reward the paper's local reward table; the legality mask masks the policy's logits.

    PYTHONPATH=. python examples/train_ppo.py                 # the defaults below
    PYTHONPATH=. python examples/train_ppo.py --iterations 5  # any field of Args as --name value

At the end the greedy policy and a uniform-random policy (uniform over the legal moves) are
evaluated on the same held-out seeds; the script prints their TNCT and the ratio as one JSON line.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn


@dataclass
class Args:
    map: str = "random-32-32-20"  # MovingAI name (../shared/maps), or a gen: spec
    maps_dir: str | None = None  # default: ../shared/maps beside the repository when it has the map
    agents: int = 32
    horizon: int = 128  # one episode = one rollout
    controller: str = "pibt"  # the cloud controller behind the channel
    rch: float = 0.25
    seed: int = 1
    iterations: int = 30  # PPO updates (episodes of experience)
    wall_budget_s: float = 540.0  # stop training early at this wall time
    lr: float = 1e-3
    gamma: float = 0.95
    gae_lambda: float = 0.9
    update_epochs: int = 4
    minibatches: int = 4
    clip_coef: float = 0.2
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    reward_scale: float = 0.01
    hidden: int = 64
    eval_episodes: int = 3
    eval_seed: int = 10_000  # held-out episode seeds: eval_seed, eval_seed + 1, ...
    threads: int = 1
    out: str | None = None  # write the result JSON here too


STAND_IN = {"random-32-32-20": "gen:random:32x32:0.2:seed=1"}  # a generated map of the same kind


def resolve(args: Args) -> Args:
    """The map: the named MovingAI map from ../shared/maps when present, else its generated stand-in."""
    if args.map.startswith("gen:") or args.maps_dir is not None:
        return args
    shared = Path(__file__).resolve().parents[1] / ".." / "shared" / "maps"
    if (shared / f"{args.map}.map").is_file():
        return dataclasses.replace(args, maps_dir=str(shared))
    if os.environ.get("CDC_MAPS_DIR") or Path("maps", f"{args.map}.map").is_file():
        return args
    return dataclasses.replace(args, map=STAND_IN.get(args.map, args.map))


def make_env(args: Args):
    from services.envs.vector_env import RobotsVectorEnv
    from services.runner.config import RunConfig

    return RobotsVectorEnv(RunConfig(map=args.map, maps_dir=args.maps_dir, agents=args.agents, steps=args.horizon,
                                     seed=args.seed, controller=args.controller, rch=args.rch))


def layer(i: int, o: int, std: float = 2 ** 0.5) -> nn.Linear:
    lin = nn.Linear(i, o)
    nn.init.orthogonal_(lin.weight, std)
    nn.init.zeros_(lin.bias)
    return lin


class Agent(nn.Module):
    def __init__(self, obs_dim: int, hidden: int):
        super().__init__()
        self.critic = nn.Sequential(layer(obs_dim, hidden), nn.Tanh(), layer(hidden, hidden), nn.Tanh(),
                                    layer(hidden, 1, 1.0))
        self.actor = nn.Sequential(layer(obs_dim, hidden), nn.Tanh(), layer(hidden, hidden), nn.Tanh(),
                                   layer(hidden, 5, 0.01))

    @staticmethod
    def prep(x: torch.Tensor) -> torch.Tensor:
        return x.clamp(-2.0, 2.0)  # the guide channel is unbounded behind walls; the useful range is +-1

    def value(self, x: torch.Tensor) -> torch.Tensor:
        return self.critic(self.prep(x)).squeeze(-1)

    def dist(self, x: torch.Tensor, mask: torch.Tensor) -> torch.distributions.Categorical:
        logits = self.actor(self.prep(x)).masked_fill(~mask, -1e9)
        return torch.distributions.Categorical(logits=logits)


def evaluate(args: Args, agent: Agent | None) -> list[int]:
    """TNCT per held-out episode: the greedy policy, or (agent None) uniform over the legal moves."""
    env = make_env(args)
    rng = np.random.default_rng(args.eval_seed)
    out = []
    for k in range(args.eval_episodes):
        obs, info = env.reset(seed=args.eval_seed + k)
        for _ in range(args.horizon):
            mask = info["action_mask"].astype(bool)
            if agent is None:
                u = rng.random(mask.shape) * mask
                moves = np.argmax(u, axis=1)
            else:
                with torch.no_grad():
                    d = agent.dist(torch.from_numpy(obs), torch.from_numpy(mask))
                moves = d.probs.argmax(1).numpy()
            obs, _, _, _, info = env.step(moves)
        out.append(int(info["tnct"][0]))
    return out


def train(args: Args) -> dict:
    args = resolve(args)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    torch.use_deterministic_algorithms(True)
    gen = torch.Generator().manual_seed(args.seed)
    env = make_env(args)
    n, d, t_len = env.num_envs, env.single_observation_space.shape[0], args.horizon
    agent = Agent(d, args.hidden)
    opt = torch.optim.Adam(agent.parameters(), lr=args.lr, eps=1e-5)

    obs_buf = torch.zeros((t_len, n, d))
    mask_buf = torch.zeros((t_len, n, 5), dtype=torch.bool)
    act_buf = torch.zeros((t_len, n), dtype=torch.long)
    logp_buf = torch.zeros((t_len, n))
    rew_buf = torch.zeros((t_len, n))
    val_buf = torch.zeros((t_len, n))

    t0 = time.perf_counter()
    obs, info = env.reset(seed=args.seed)
    next_obs, next_mask = torch.from_numpy(obs), torch.from_numpy(info["action_mask"].astype(bool))
    log = []
    for it in range(args.iterations):
        if time.perf_counter() - t0 > args.wall_budget_s:
            break
        # ---- rollout: one whole episode (every robot truncated together at the horizon)
        for t in range(t_len):
            obs_buf[t], mask_buf[t] = next_obs, next_mask
            with torch.no_grad():
                dist = agent.dist(next_obs, next_mask)
                action = torch.multinomial(dist.probs, 1, generator=gen).squeeze(1)
                logp_buf[t], val_buf[t] = dist.log_prob(action), agent.value(next_obs)
            act_buf[t] = action
            obs, reward, _, truncated, info = env.step(action.numpy())
            rew_buf[t] = torch.from_numpy(reward) * args.reward_scale
            next_obs = torch.from_numpy(obs)
            next_mask = torch.from_numpy(info["action_mask"].astype(bool))
        tnct = int(info["tnct"][0])
        # the horizon cuts a lifelong episode: bootstrap from the value of its last observation
        final = torch.from_numpy(np.stack(info["final_observation"]).astype(np.float32))
        # ---- GAE
        with torch.no_grad():
            next_value = agent.value(final)
            adv = torch.zeros_like(rew_buf)
            last = torch.zeros(n)
            for t in reversed(range(t_len)):
                nv = next_value if t == t_len - 1 else val_buf[t + 1]
                delta = rew_buf[t] + args.gamma * nv - val_buf[t]
                last = delta + args.gamma * args.gae_lambda * last
                adv[t] = last
            ret = adv + val_buf
        # ---- PPO update
        b_obs, b_mask = obs_buf.reshape(-1, d), mask_buf.reshape(-1, 5)
        b_act, b_logp, b_adv, b_ret = act_buf.reshape(-1), logp_buf.reshape(-1), adv.reshape(-1), ret.reshape(-1)
        size = b_obs.shape[0]
        mb = size // args.minibatches
        for _ in range(args.update_epochs):
            perm = torch.randperm(size, generator=gen)
            for s in range(0, size, mb):
                idx = perm[s:s + mb]
                dist = agent.dist(b_obs[idx], b_mask[idx])
                ratio = (dist.log_prob(b_act[idx]) - b_logp[idx]).exp()
                a = b_adv[idx]
                a = (a - a.mean()) / (a.std() + 1e-8)
                pg = torch.max(-a * ratio, -a * ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)).mean()
                v_loss = 0.5 * ((agent.value(b_obs[idx]) - b_ret[idx]) ** 2).mean()
                loss = pg - args.ent_coef * dist.entropy().mean() + args.vf_coef * v_loss
                opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                opt.step()
        row = {"iteration": it, "tnct": tnct, "reward": round(float(rew_buf.mean()) / args.reward_scale, 3),
               "wall_s": round(time.perf_counter() - t0, 1)}
        log.append(row)
        print(json.dumps(row), flush=True)
    train_s = time.perf_counter() - t0
    ppo, rnd = evaluate(args, agent), evaluate(args, None)
    result = {"map": args.map, "agents": args.agents, "horizon": args.horizon, "controller": args.controller,
              "rch": args.rch, "seed": args.seed, "iterations": len(log), "train_wall_s": round(train_s, 1),
              "total_wall_s": round(time.perf_counter() - t0, 1), "loadavg_1m": round(os.getloadavg()[0], 2),
              "cpus": os.cpu_count(), "ppo_tnct": ppo, "random_tnct": rnd,
              "ratio": round(float(np.mean(ppo)) / max(float(np.mean(rnd)), 1e-9), 2),
              "train_tnct": [r["tnct"] for r in log],
              "weights_sum": float(sum(p.detach().double().sum() for p in agent.parameters()))}
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1))
    return result


def parse(argv: list[str] | None = None) -> Args:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for f in dataclasses.fields(Args):
        kind = {"int": int, "float": float}.get(str(f.type), str)
        p.add_argument(f"--{f.name.replace('_', '-')}", type=kind, default=f.default)
    return Args(**vars(p.parse_args(argv)))


if __name__ == "__main__":
    print(json.dumps(train(parse())))
