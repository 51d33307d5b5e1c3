"""Cloud residual training (``cdc train cloud``): the paper's cloud stage, local policy frozen.

On-policy: every episode is a real batch run (``BatchRun``) of ``hybrid`` (or ``hybrid-noeem``:
``eem = False``) on a random cell and r_ch, FBL channel, stochastic kernel; the cloud controller
behind the link is a :class:`cloud_server.hybrid.Hybrid` around the network being trained, so the
training distribution is the deployed one: the same belief, context, gating, DL scores, grants,
losses and deadlines. Each ``rollout`` steps the network is updated on what the cloud planned
(:func:`train` reads config -> episode -> rollout -> update -> evaluate, top to bottom; rewards,
GAE, the PPO terms and checkpointing are ``rl.py``'s, shared with the local stage)::

    samples:   one per (step, agent the cloud planned): the gated crop x, the mirrored local logits
               l, the legality, Δl_old, V_psi, the action the edge executed, and g = DL delivered
    rewards:   the local stage's table (services.train.rl.step_rewards) for every agent, every
               step, x reward_scale
    returns:   GAE(gamma, lambda) along each agent's own reward stream, bootstrapped by the frozen
               local critic V_L(h_t) (the edge's value head on its true hidden state): the cloud
               sees an agent only at some steps, the local critic is defined at all of them
    advantage: GAE on the local critic (``baseline = "local"``, the default: defined at every step and
               already trained, so the first updates are not driven by an untrained V_psi), or
               A = R^lambda - V_psi(c_t) (``baseline = "cloud"``); normalised per update. V_psi is
               trained on R^lambda either way (its loss is logged)
    loss:      - sum g * min(r A, clip(r) A) / sum g      policy gradient weighted by DL success
               - entropy * H(pi_cloud) over delivered samples
               + value_coef * (V_psi - R^lambda)^2
               + kl_coef * KL(pi_local || pi_cloud)        (the paper's lambda_KL * ΔD)
               + risk_coef * class-balanced BCE(rho, y)    (EEM targets, eq. 6)
               + relief_coef * (sigma - max(Δy, 0))^2      (counterfactual relief, L_P)
               + bc_weight * CE(pi_cloud, a_expert)        (auxiliary imitation, annealed to 0)

The auxiliary term is ours (the paper's cloud loss has none): as in the local stage, the labels
are a full-information planner's actions (``expert``, PIBT by default) at the states the policy
visits, on the agents the cloud planned; its weight falls linearly from ``bc_coef`` to 0 over
``bc_anneal_frac`` of the iterations, after which the loss is the paper's.

pi_cloud = masked softmax(l + Δl), r = pi_theta(a) / pi_old(a). The edge samples with the true
local logits (the mirror's differ by the int8 quantization of h, ≤ 1e-2): the ratio uses the
mirror's, consistently. EEM and relief targets are computed every ``eem_every`` steps from the
true state (``cloud_server.events.counterfactual_targets``: the no-cloud branch with the local
logits held, the with-cloud branch with l + g Δl; their y^(0) is the risk target, Δy the relief
target; NumPy, no gradient through the with-cloud actor). ``eem = False`` drops both heads' losses
(and their targets' cost). Seeded and resumable (``state.pt``, written at every evaluation): a
resume from a checkpoint at an episode's end (``eval_every`` a multiple of ``steps / rollout``)
continues bit for bit as the uninterrupted run; from a mid-episode one (a wall-budget stop) the
episode's first steps are replayed with the current network, so it goes on but not identically.
``log.csv`` and ``curve.png``/``.svg``
(TNCT of the periodic evaluations against ``local-gru`` on the same seeds, means and per seed); exports ``hybrid.npz``
(or ``hybrid-noeem.npz``) at every evaluation and the best of them as ``*-best.npz``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cloud_server.events import TargetConfig, class_weights, counterfactual_targets
from cloud_server.hybrid import Hybrid, HybridNoEem
from cloud_server.context import channel_names
from services.learn import cloud_net
from services.mapf import rng as streams
from services.runner.batch import BatchRun
from services.runner.config import RunConfig
from services.train.common import Expert, Log, start_run
from services.train.rl import (RewardConfig, anneal, gae, gradient_step, keep_snapshot, load_state, policy_terms,
                               save_state, step_rewards, weighted_nll)


@dataclass
class CloudConfig(RewardConfig):  # the reward table's fields first (r_goal ... reward_scale)
    seed: int = 0
    eem: bool = True  # False: the hybrid-noeem ablation (no belief, no risk/relief heads)
    init: str | None = None  # a cloud checkpoint to start from (None: Δl = 0, the local policy)
    maps: tuple[str, ...] = ("random-32-32-20", "random-64-64-20", "maze-32-32-4", "den312d")
    agents: tuple[int, ...] = (64, 128)
    rch: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0)
    maps_dir: str | None = None
    steps: int = 128  # episode horizon (a multiple of rollout)
    rollout: int = 32
    iterations: int = 400  # updates (4 per 128-step episode)
    wall_budget_s: float = 3600.0
    lr: float = 3e-4
    gamma: float = 0.99
    lam: float = 0.95
    clip: float = 0.2
    epochs: int = 3
    minibatch: int = 512
    entropy: float = 0.003
    value_coef: float = 0.5
    kl_coef: float = 0.02  # lambda_KL
    risk_coef: float = 0.5
    relief_coef: float = 0.5
    grad_clip: float = 1.0
    baseline: str = "local"  # advantage baseline: "local" (the frozen local critic, GAE) or "cloud" (V_psi)
    expert: str = "pibt"  # labels for the auxiliary imitation term (a full-information planner)
    bc_coef: float = 0.5  # its weight at the start, annealed linearly to 0 ...
    bc_anneal_frac: float = 0.5  # ... over this fraction of the iterations
    eem_every: int = 4  # EEM / relief targets every this many steps
    eem_rollouts: int = 16
    eem_horizon: int = 6
    eem_xi: float = 0.9
    eval_every: int = 40
    eval_cells: tuple[str, ...] = ("maze-32-32-4/128", "den312d/128")
    eval_rch: float = 0.5
    eval_seeds: tuple[int, ...] = (100, 101)
    threads: int = 1
    out: str = "runs/train/cloud"
    resume: bool = False


def make_cloud(cfg: CloudConfig, net: cloud_net.CloudNet) -> Hybrid:
    return (Hybrid if cfg.eem else HybridNoEem)(net=net, threads=cfg.threads)


def run_config(cfg: CloudConfig, map_name: str, agents: int, rch: float, seed: int) -> RunConfig:
    return RunConfig(map=map_name, agents=int(agents), steps=cfg.steps, seed=int(seed), rch=float(rch),
                     controller="hybrid" if cfg.eem else "hybrid-noeem", maps_dir=cfg.maps_dir)


# ---------------------------------------------------------------------------------------- rollout
class LocalCapture:
    """Wraps the edge controller so the trainer sees the local logits of each step."""

    def __init__(self, run: BatchRun):
        self.inner = run.edge
        self.run = run
        run.edge = self

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def act(self, obs):
        lg = self.inner.act(obs)
        self.run.last_local = np.asarray(lg, np.float32).copy()
        return lg


def new_episode(cfg: CloudConfig, net: cloud_net.CloudNet, it: int) -> tuple[BatchRun, Hybrid, str]:
    """The batch run of iteration ``it``'s episode (a cell and r_ch drawn per episode from its own
    stream, so a resume draws the same), its cloud controller and the cell's name. Resuming
    mid-episode, the episode's first steps are replayed with the current network."""
    per_episode = cfg.steps // cfg.rollout
    ep = it // per_episode
    erng = np.random.default_rng([cfg.seed, streams.TRAIN_CLOUD, ep])
    m = cfg.maps[int(erng.integers(len(cfg.maps)))]
    n_ag = cfg.agents[int(erng.integers(len(cfg.agents)))]
    rch = cfg.rch[int(erng.integers(len(cfg.rch)))]
    rc = run_config(cfg, m, n_ag, rch, 20_000 + 1000 * cfg.seed + ep)
    cloud = make_cloud(cfg, net)
    cloud.configure(rc)
    run = BatchRun(rc, cloud=cloud)
    LocalCapture(run)
    run.expert = Expert(cfg.expert, run.grid, n_ag, run.env.cache, rc.seed) if cfg.bc_coef > 0 else None
    for _ in range((it % per_episode) * cfg.rollout):
        run.step()
    return run, cloud, f"{m}/{n_ag}@{rch}"


class Segment:
    """What one ``rollout``-step stretch of an episode left for the update."""

    def __init__(self):
        self.samples: dict[str, list] = {k: [] for k in ("x", "logits", "mask", "delta", "value", "action", "g",
                                                         "agent", "step", "risk_y", "relief_y", "has_y", "label")}
        self.rewards: list[np.ndarray] = []  # (N,) per step
        self.v_local: list[np.ndarray] = []  # (N,) V_L(h_t) per step


def eem_targets(cfg: CloudConfig, run: BatchRun, pos0: np.ndarray, goals0: np.ndarray, delivered: np.ndarray,
                agents: np.ndarray, delta: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(risk target y^(0), relief target clip(Δy, 0, 1)) of the planned ``agents`` at this step.
    The no-cloud branch holds the edge's local logits; the with-cloud branch adds the residual
    where the DL arrived (g Δl), exactly what the edges acted on at this step."""
    res = np.zeros((len(pos0), 5), np.float32)
    res[agents] = delta
    local_logits = run.last_local
    tc = TargetConfig(horizon=cfg.eem_horizon, xi=cfg.eem_xi, rollouts=cfg.eem_rollouts)
    y0, _, dy = counterfactual_targets(run.grid, pos0, goals0, local_logits, None,
                                       local_logits + np.where(delivered[:, None], res, 0.0), rng, tc,
                                       cache=run.env.cache)
    return y0.y[agents], np.clip(dy[agents], 0.0, 1.0)


def collect(run: BatchRun, cloud: Hybrid, cfg: CloudConfig, rng: np.random.Generator, seg: Segment, k: int) -> int:
    """One step of the episode into ``seg`` (step index ``k`` within the segment); returns completions."""
    env = run.env
    pos0, goals0 = env.pos.copy(), env.goals.copy()
    cloud.last = None
    rec = run.step()
    obs = rec.obs
    labels = run.expert.actions(obs.t, obs) if run.expert is not None else np.zeros(obs.n, np.int64)
    r = step_rewards(cfg, obs, rec.info, pos0, rec.positions, run.grid.width) * cfg.reward_scale
    seg.rewards.append(r.astype(np.float32))
    seg.v_local.append(cloud.mirror.value(run.edge.hidden).astype(np.float32))
    last = cloud.last
    if last is None or not len(last["agents"]):
        return int(rec.info.completed.sum())
    a = last["agents"]
    got = rec.link.connected[a].astype(np.float32)
    risk_y = np.zeros((len(a), 4), np.float32)
    relief_y = np.zeros((len(a), 4), np.float32)
    has_y = np.zeros(len(a), bool)
    if cfg.eem and (rec.t % cfg.eem_every == 0):
        risk_y[:], relief_y[:] = eem_targets(cfg, run, pos0, goals0, rec.link.connected, a, last["delta"], rng)
        has_y[:] = True
    s = seg.samples
    for key, v in (("x", last["x"]), ("logits", last["logits"]), ("mask", last["mask"]), ("delta", last["delta"]),
                   ("value", last["value"]), ("action", rec.actions[a]), ("g", got), ("agent", a),
                   ("step", np.full(len(a), k)), ("risk_y", risk_y), ("relief_y", relief_y), ("has_y", has_y),
                   ("label", labels[a])):
        s[key].append(v)
    return int(rec.info.completed.sum())


def rollout(cfg: CloudConfig, run: BatchRun, cloud: Hybrid, rng: np.random.Generator) -> tuple[Segment, int, np.ndarray]:
    """``rollout`` steps of the episode -> (the segment, goals completed, V_L after its last step)."""
    seg = Segment()
    completed = 0
    for k in range(cfg.rollout):
        completed += collect(run, cloud, cfg, rng, seg, k)
    return seg, completed, cloud.mirror.value(run.edge.hidden).astype(np.float32)


# ----------------------------------------------------------------------------------------- update
def masked_log_softmax(z: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return torch.log_softmax(z.masked_fill(~mask, -1e9), dim=-1)


def segment_batch(cfg: CloudConfig, seg: Segment, v_next: np.ndarray) -> dict[str, torch.Tensor]:
    """The segment's samples as tensors (empty if the cloud planned nobody), with ``ret`` (the
    lambda-return on the local critic), ``adv`` (normalised) and ``logp_old`` (pi_old(a))."""
    rew = np.stack(seg.rewards)  # (T, N)
    vl = np.stack(seg.v_local)
    gae_local = gae(rew, vl, v_next, cfg.gamma, cfg.lam)
    ret = gae_local + vl  # (T, N) lambda-returns on the local critic
    s = {k: np.concatenate(v) for k, v in seg.samples.items() if v}
    if not s:
        return {}
    target = ret[s["step"], s["agent"]].astype(np.float32)
    adv = gae_local[s["step"], s["agent"]] if cfg.baseline == "local" else target - s["value"]
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    t = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in s.items()}
    t["mask"] = t["mask"].bool()
    t["action"], t["label"] = t["action"].long(), t["label"].long()
    with torch.no_grad():
        lp_old_all = masked_log_softmax(t["logits"] + t["delta"], t["mask"])
        t["logp_old"] = lp_old_all.gather(1, t["action"][:, None]).squeeze(1)
    t["adv"] = torch.from_numpy(adv.astype(np.float32))
    t["ret"] = torch.from_numpy(target)
    return t


def loss_terms(net: cloud_net.CloudNet, cfg: CloudConfig, b: dict[str, torch.Tensor], pw, alpha, bc_w: float):
    """The module doc's loss on one minibatch ``b`` -> (loss, its terms for the log)."""
    out = net(b["x"], b["logits"])
    m = b["mask"]
    lp_all = masked_log_softmax(b["logits"] + out.delta, m)
    pg, ent = policy_terms(lp_all, b["action"], b["logp_old"], b["adv"], cfg.clip, m, weight=b["g"])
    lq = masked_log_softmax(b["logits"], m)
    kl = (lq.exp() * torch.where(m, lq - lp_all, torch.zeros_like(lq))).sum(1).mean()
    v_loss = ((out.value - b["ret"]) ** 2).mean()
    loss = pg - cfg.entropy * ent + cfg.value_coef * v_loss + cfg.kl_coef * kl
    risk = relief = torch.zeros(())
    hy = b["has_y"]
    if pw is not None and hy.any():
        risk = cloud_net.balanced_bce(out.risk_logits[hy], b["risk_y"][hy], pw, alpha)
        relief = ((out.relief[hy] - b["relief_y"][hy]) ** 2).mean()
        loss = loss + cfg.risk_coef * risk + cfg.relief_coef * relief
    bc = torch.zeros(())
    if bc_w > 0:
        bc = weighted_nll(lp_all, b["label"], (m.sum(1) >= 2).float())  # informative samples only
        loss = loss + bc_w * bc
    return loss, (pg.item(), v_loss.item(), ent.item(), kl.item(), risk.item(), relief.item(), bc.item())


def update(net: cloud_net.CloudNet, opt, cfg: CloudConfig, seg: Segment, v_next: np.ndarray,
           rng: np.random.Generator, bc_w: float = 0.0) -> dict:
    """``epochs`` passes of shuffled minibatches over the segment; returns the log's columns."""
    t = segment_batch(cfg, seg, v_next)
    if not t:
        return {}
    pw = alpha = None
    if cfg.eem and t["has_y"].any():
        pw_np, al_np = class_weights(t["risk_y"][t["has_y"]].numpy())
        pw, alpha = torch.from_numpy(pw_np.astype(np.float32)), torch.from_numpy(al_np.astype(np.float32))
    n = len(t["ret"])
    stats = []
    for _ in range(cfg.epochs):
        order = rng.permutation(n)
        for b0 in range(0, n, cfg.minibatch):
            idx = torch.from_numpy(order[b0:b0 + cfg.minibatch])
            loss, terms = loss_terms(net, cfg, {k: v[idx] for k, v in t.items()}, pw, alpha, bc_w)
            gradient_step(opt, net, loss, cfg.grad_clip)
            stats.append(terms)
    st = np.mean(stats, axis=0)
    return {"batch": n, "dl_share": round(float(t["g"].numpy().mean()), 3), "pg": st[0], "value_loss": st[1],
            "entropy": st[2], "kl": st[3], "risk_bce": st[4], "relief_mse": st[5], "bc": st[6], "bc_weight": bc_w}


# --------------------------------------------------------------------------------------- evaluate
_LOCAL_TNCT: dict = {}  # local-gru's TNCT per (cell, seed, steps): fixed, computed once per process


def evaluate(cfg: CloudConfig, net: cloud_net.CloudNet) -> dict:
    """Mean TNCT per eval cell at ``eval_rch``: the network as the cloud, and ``local-gru`` alone."""
    out = {}
    for spec in cfg.eval_cells:
        m, n = spec.split("/")
        got, base = [], []
        for s in cfg.eval_seeds:
            rc = run_config(cfg, m, int(n), cfg.eval_rch, s)
            cloud = make_cloud(cfg, net)
            cloud.configure(rc)
            got.append(BatchRun(rc, cloud=cloud).run()["tnct"])
            key = (m, int(n), s, cfg.steps)
            if key not in _LOCAL_TNCT:
                _LOCAL_TNCT[key] = BatchRun(RunConfig(map=m, agents=int(n), steps=cfg.steps, seed=s,
                                                      controller="local-gru", maps_dir=cfg.maps_dir)).run()["tnct"]
            base.append(_LOCAL_TNCT[key])
        out[f"eval/{spec}"] = float(np.mean(got))
        out[f"local/{spec}"] = float(np.mean(base))
        # per seed too (";"-joined, in eval_seeds order): bands and paired differences over training
        out[f"eval_seeds/{spec}"] = ";".join(str(int(v)) for v in got)
        out[f"local_seeds/{spec}"] = ";".join(str(int(v)) for v in base)
    return out


def evaluate_export(cfg: CloudConfig, net: cloud_net.CloudNet, out: Path, name: str, it: int, row: dict,
                    best: float) -> float:
    """Exports ``{name}.npz``, adds its evaluation to ``row``, keeps the snapshot and the best
    export; returns the best score."""
    path = out / f"{name}.npz"
    cloud_net.export_npz(net, str(path), meta={"stage": "cloud", "eem": cfg.eem, "seed": cfg.seed,
                                               "iteration": it, "wall_s": row["wall_s"], "init": cfg.init})
    net.eval()
    ev = evaluate(cfg, net)
    row.update(ev)
    score = float(np.mean([v for k, v in ev.items() if k.startswith("eval/")]))
    return keep_snapshot(path, out, it, score, best, f"{name}-best.npz")


# ------------------------------------------------------------------------------------------ train
def train(cfg: CloudConfig, progress: bool = True) -> dict:
    from threadpoolctl import threadpool_limits
    from tqdm import tqdm

    if cfg.steps % cfg.rollout:
        raise ValueError(f"steps: must be a multiple of rollout ({cfg.rollout}), got {cfg.steps}")
    out = start_run(cfg)
    # BLAS (the edge's NumPy GRU, the context's matmuls) one thread too: two spinning OpenMP pools on
    # two shared cores cost more than they give (the same effect as torch's, docs/local_policy.md).
    threadpool_limits(cfg.threads)
    name = "hybrid" if cfg.eem else "hybrid-noeem"
    net = cloud_net.load_npz(cfg.init) if cfg.init else \
        cloud_net.CloudNet(cloud_net.CloudNetConfig.for_channels(channel_names(3)))
    print("cloud net: %d parameters, %d multiply-adds per agent" % cloud_net.count(net))
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    rng = np.random.default_rng([cfg.seed, streams.TRAIN_CLOUD])
    log = Log(out, cfg.resume)
    state_path, modules = out / "state.pt", {"net": net, "opt": opt}
    start, best, samples = 0, float("-inf"), 0
    if cfg.resume and state_path.exists():
        st = load_state(state_path, rng, modules)
        start, best, samples = st["iteration"] + 1, st["best"], st["samples"]
        log.keep_before(start)
        print(f"resumed at iteration {start}")
    t_start = time.perf_counter()
    bar = tqdm(total=cfg.iterations, initial=start, desc=f"cloud ({name})", disable=not progress)
    run = cloud = None
    result: dict = {}
    for it in range(start, cfg.iterations):
        if run is None or run.done or it % (cfg.steps // cfg.rollout) == 0:
            run, cloud, cell = new_episode(cfg, net, it)
        # ---------------------------------------------------------------- rollout
        net.eval()
        seg, completed, v_next = rollout(cfg, run, cloud, rng)
        # ---------------------------------------------------------------- update
        net.train()
        bc_w = anneal(cfg.bc_coef, it, cfg.bc_anneal_frac, cfg.iterations)
        stats = update(net, opt, cfg, seg, v_next, rng, bc_w)
        samples += int(stats.get("batch", 0))
        # ---------------------------------------------------------------- evaluate, checkpoint, log
        row = {"iteration": it, "samples": samples, "cell": cell, "completed": completed,
               "reward": float(np.mean(seg.rewards) / cfg.reward_scale), **stats,
               "wall_s": round(time.perf_counter() - t_start, 1)}
        last = it == cfg.iterations - 1 or (time.perf_counter() - t_start) > cfg.wall_budget_s
        if (it + 1) % cfg.eval_every == 0 or last:
            best = evaluate_export(cfg, net, out, name, it, row, best)
            save_state(state_path, rng, modules, iteration=it, best=best, samples=samples)
        log.write(row)
        if any(k.startswith("eval/") for k in row):
            log.plot("iteration", f"cloud training ({name}), eval TNCT at r_ch = {cfg.eval_rch}")
            result = row
            bar.set_postfix({k[5:]: v for k, v in row.items() if k.startswith("eval/")})
        bar.update(1)
        if last:
            break
    bar.close()
    return result
