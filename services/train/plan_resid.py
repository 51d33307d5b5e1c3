"""The learned residual on top of ``hybrid-plan``'s plan (``cdc train plan-resid``).

On-policy, as ``cdc train cloud``: every iteration is one real batch run (``BatchRun``) of
``hybrid-plan-resid`` on a random cell and r_ch (FBL channel, the controller's binding DL budget,
intent ULs), its cloud a :class:`cloud_server.hybrid_plan.HybridPlanResid` around the current
network that samples its final DL action from the masked softmax of z instead of taking the
argmax (``cloud_server/plan_residual.py``). After the episode the network is updated on every
decision it made (one sample per step and agent of D, the agents granted a DL)::

    reward:    the neighbourhood's return: the step rewards (rl.step_rewards, x reward_scale) of
               every agent within Chebyshev ``radius`` of the DL receiver at step t, summed, over
               the next ``horizon`` steps discounted by ``gamma`` (yielding for a neighbour is
               credited, an agent's own advantage alone would not)
    weight:    1 where the edge executed the chosen action (the DL arrived, or the choice was the
               intent: no DL needed), 0 where the DL was lost (the edge did its intent instead)
    advantage: return - V(x), normalised per update (V: a value head on the residual's trunk)
    loss:      weighted PPO clipped surrogate (rl.policy_terms) - entropy * H
               + ce_coef * CE(pi, planner's action)    (kept, never annealed: the plan is the prior)
               + value_coef * (V - return)^2

Seeded (``seed``: the episode draws, the sampling, torch's init and minibatch order), one thread
(``threads``). The budget is the iteration count (``iterations`` episodes). Writes ``log.csv``
and ``plan-resid.npz`` into ``out`` (and copies it to ``export`` when given).
"""
from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from cloud_server.hybrid_plan import HybridPlanResid
from cloud_server.plan_residual import FORMAT, N_ACTIONS, PLAN_SCALE, STRENGTH_BIAS, ResidualNet, input_size
from services.learn import npz
from services.runner.batch import BatchRun
from services.runner.config import RunConfig
from services.train.common import Log, start_run
from services.train.rl import RewardConfig, gradient_step, policy_terms, step_rewards, weighted_mean, weighted_nll

TRAIN_PLAN_RESID = 0x726573  # this stage's episode draws (its own stream beside services.mapf.rng's)


@dataclass
class PlanResidConfig(RewardConfig):  # the reward table's fields first (r_goal ... reward_scale)
    seed: int = 0
    maps: tuple[str, ...] = ("random-32-32-20", "maze-32-32-4", "den312d")
    agents: tuple[int, ...] = (64, 128)
    rch: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0)
    maps_dir: str | None = None
    steps: int = 128  # episode horizon: one episode per iteration
    iterations: int = 300  # the training budget (episodes)
    crop: int = 7
    hidden: int = 64
    radius: int = 2  # the neighbourhood of the DL receiver (Chebyshev, cells)
    horizon: int = 4  # steps of the neighbourhood's return
    gamma: float = 0.8
    lr: float = 1e-3
    clip: float = 0.2
    epochs: int = 3
    minibatch: int = 256
    entropy: float = 0.003
    ce_coef: float = 0.05
    value_coef: float = 0.5
    grad_clip: float = 1.0
    threads: int = 1
    out: str = "runs/train/plan-resid"
    export: str | None = None  # also copy the final weights here (cloud_server/weights/plan-resid.npz)


# ---------------------------------------------------------------------------------------- network
@dataclass(frozen=True)
class ResidualConfig:
    crop: int = 7
    hidden: int = 64


class ResidualModule(nn.Module):
    """The torch twin of :class:`cloud_server.plan_residual.ResidualNet`, plus a value head."""

    def __init__(self, cfg: ResidualConfig):
        super().__init__()
        self.cfg = cfg
        self.fc1 = nn.Linear(input_size(cfg.crop), cfg.hidden)
        self.fc2 = nn.Linear(cfg.hidden, cfg.hidden)
        self.delta = nn.Linear(cfg.hidden, N_ACTIONS)
        self.strength = nn.Linear(cfg.hidden, 1)
        self.value = nn.Linear(cfg.hidden, 1)
        nn.init.zeros_(self.delta.weight)  # Δℓ = 0 and g = sigmoid(STRENGTH_BIAS): the plan exactly
        nn.init.zeros_(self.delta.bias)
        nn.init.zeros_(self.strength.weight)
        nn.init.constant_(self.strength.bias, STRENGTH_BIAS)

    def forward(self, x: torch.Tensor, plan: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(z (B, 5) the DL logits before the mask, V (B,))."""
        h = torch.relu(self.fc2(torch.relu(self.fc1(x))))
        g = torch.sigmoid(self.strength(h))
        z = self.delta(h) + g * PLAN_SCALE * nn.functional.one_hot(plan, N_ACTIONS).float()
        return z, self.value(h).squeeze(-1)


def export(net: ResidualModule, path: str | Path, meta: dict | None = None) -> None:
    npz.save(net, str(path), FORMAT, meta)


def to_numpy(net: ResidualModule, path: Path) -> ResidualNet:
    """The inference network of the current weights (written to ``path``, read back as deployed)."""
    export(net, path)
    return ResidualNet(path)


# ---------------------------------------------------------------------------------------- rollout
def run_config(cfg: PlanResidConfig, it: int) -> RunConfig:
    """Iteration ``it``'s episode: a cell and r_ch drawn from its own stream."""
    erng = np.random.default_rng([cfg.seed, TRAIN_PLAN_RESID, it])
    m = cfg.maps[int(erng.integers(len(cfg.maps)))]
    n = cfg.agents[int(erng.integers(len(cfg.agents)))]
    rch = cfg.rch[int(erng.integers(len(cfg.rch)))]
    return RunConfig(map=m, agents=int(n), steps=cfg.steps, seed=30_000 + 1000 * cfg.seed + it, rch=float(rch),
                     controller="hybrid-plan-resid", maps_dir=cfg.maps_dir).validate()


def rollout(cfg: PlanResidConfig, rc: RunConfig, inference: ResidualNet, rng: np.random.Generator) -> dict:
    """One episode -> its samples (x, plan, allowed, chosen, logp, weight, step, agent), the step
    rewards (T, N) and the true cells before each step (T, N)."""
    cloud = HybridPlanResid(net=inference, sample_rng=rng)
    cloud.configure(rc)
    run = BatchRun(rc, cloud=cloud)
    keys = ("x", "plan", "allowed", "chosen", "logp", "weight", "step", "agent")
    s: dict[str, list] = {k: [] for k in keys}
    rewards, cells = [], []
    for t in range(cfg.steps):
        pos0 = run.env.pos.copy()
        cloud.last_residual = None
        rec = run.step()
        rewards.append(step_rewards(cfg, rec.obs, rec.info, pos0, rec.positions, run.grid.width) * cfg.reward_scale)
        cells.append(pos0)
        rs = cloud.last_residual
        if rs is None or not len(rs.agents):
            continue
        for k, v in (("x", rs.x), ("plan", rs.plan), ("allowed", rs.allowed), ("chosen", rs.chosen),
                     ("logp", rs.logp), ("weight", rec.actions[rs.agents] == rs.chosen),
                     ("step", np.full(len(rs.agents), t)), ("agent", rs.agents)):
            s[k].append(v)
    out = {k: np.concatenate(v) if v else np.zeros(0) for k, v in s.items()}
    out["rewards"], out["cells"] = np.stack(rewards).astype(np.float32), np.stack(cells)
    out["tnct"] = run.summary()["tnct"]
    out["width"] = run.grid.width
    return out


def neighbourhood_returns(cfg: PlanResidConfig, ep: dict) -> np.ndarray:
    """(samples,) the module doc's reward: the discounted ``horizon``-step return of every agent
    within ``radius`` of the sample's agent at its step, summed."""
    r = ep["rewards"]  # (T, N)
    t_len = len(r)
    disc = np.zeros_like(r)
    for h in range(cfg.horizon):
        disc[:t_len - h] += cfg.gamma ** h * r[h:]
    steps, agents = ep["step"].astype(np.int64), ep["agent"].astype(np.int64)
    cells = ep["cells"][steps]  # (S, N)
    w = ep["width"]
    own = cells[np.arange(len(steps)), agents]
    near = (np.abs(cells // w - (own // w)[:, None]) <= cfg.radius) & \
           (np.abs(cells % w - (own % w)[:, None]) <= cfg.radius)
    return (near * disc[steps]).sum(1).astype(np.float32)


# ----------------------------------------------------------------------------------------- update
def masked_log_softmax(z: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return torch.log_softmax(z.masked_fill(~mask, -1e9), dim=-1)


def update(cfg: PlanResidConfig, net: ResidualModule, opt, ep: dict, rng: np.random.Generator) -> dict:
    n = len(ep["chosen"])
    if not n:
        return {"samples": 0}
    ret = neighbourhood_returns(cfg, ep)
    t = {"x": torch.from_numpy(ep["x"].astype(np.float32)), "plan": torch.from_numpy(ep["plan"].astype(np.int64)),
         "allowed": torch.from_numpy(ep["allowed"].astype(bool)),
         "chosen": torch.from_numpy(ep["chosen"].astype(np.int64)),
         "logp_old": torch.from_numpy(ep["logp"].astype(np.float32)),
         "weight": torch.from_numpy(ep["weight"].astype(np.float32)), "ret": torch.from_numpy(ret)}
    with torch.no_grad():
        _, v = net(t["x"], t["plan"])
    adv = t["ret"] - v
    t["adv"] = (adv - adv.mean()) / (adv.std() + 1e-8)
    # the CE toward the plan only where the mask still allows the planned action
    t["plan_ok"] = t["allowed"].gather(1, t["plan"][:, None]).squeeze(1).float()
    stats = []
    for _ in range(cfg.epochs):
        order = rng.permutation(n)
        for b0 in range(0, n, cfg.minibatch):
            idx = torch.from_numpy(order[b0:b0 + cfg.minibatch])
            b = {k: val[idx] for k, val in t.items()}
            z, value = net(b["x"], b["plan"])
            lp_all = masked_log_softmax(z, b["allowed"])
            pg, ent = policy_terms(lp_all, b["chosen"], b["logp_old"], b["adv"], cfg.clip, b["allowed"],
                                   weight=b["weight"])
            ce = weighted_nll(lp_all, b["plan"], b["plan_ok"])
            v_loss = weighted_mean((value - b["ret"]) ** 2, torch.ones_like(value))
            loss = pg - cfg.entropy * ent + cfg.ce_coef * ce + cfg.value_coef * v_loss
            gradient_step(opt, net, loss, cfg.grad_clip)
            stats.append((pg.item(), ent.item(), ce.item(), v_loss.item()))
    st = np.mean(stats, axis=0)
    changed = float((ep["chosen"] != ep["plan"]).mean())
    return {"samples": n, "executed": round(float(ep["weight"].mean()), 3), "changed": round(changed, 4),
            "return": round(float(ret.mean()), 4), "pg": st[0], "entropy": st[1], "ce": st[2], "value_loss": st[3]}


# ------------------------------------------------------------------------------------------ train
def train(cfg: PlanResidConfig, progress: bool = True) -> dict:
    from threadpoolctl import threadpool_limits
    from tqdm import tqdm

    for name in ("radius", "horizon", "crop", "hidden", "minibatch"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"--{name}: must be >= 1, got {getattr(cfg, name)}")
    if cfg.crop % 2 == 0:
        raise ValueError(f"--crop: must be odd, got {cfg.crop}")
    out = start_run(cfg)
    threadpool_limits(cfg.threads)
    net = ResidualModule(ResidualConfig(cfg.crop, cfg.hidden))
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    rng = np.random.default_rng([cfg.seed, TRAIN_PLAN_RESID])
    log = Log(out, False)
    path = out / "plan-resid.npz"
    t0 = time.perf_counter()
    row: dict = {}
    for it in tqdm(range(cfg.iterations), desc="plan-resid", disable=not progress):
        rc = run_config(cfg, it)
        ep = rollout(cfg, rc, to_numpy(net, path), rng)
        stats = update(cfg, net, opt, ep, rng)
        row = {"iteration": it, "cell": f"{rc.map}/{rc.agents}@{rc.rch}", "tnct": ep["tnct"], **stats,
               "wall_s": round(time.perf_counter() - t0, 1)}
        log.write(row)
    export(net, path, meta={"stage": "plan-resid", "seed": cfg.seed, "iterations": cfg.iterations,
                            "wall_s": round(time.perf_counter() - t0, 1)})
    if cfg.export:
        shutil.copyfile(path, cfg.export)
    return row
