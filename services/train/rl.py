"""The reinforcement-learning pieces the training stages share (one module, as CleanRL keeps them).

- rewards: :class:`RewardConfig` (the paper's reward table) and :func:`step_rewards`, used by the
  local actor-critic stage and by the cloud stage on every agent and step;
- advantages: :func:`gae` (generalised advantage estimation; a lambda-return is ``gae + values``);
- the PPO loss: :func:`policy_terms` (the clipped surrogate and the entropy of the masked policy),
  :func:`weighted_nll` (the imitation term, also behaviour cloning's loss), :func:`anneal` (the
  imitation weight's linear schedule) and :func:`gradient_step` (one clipped Adam step);
- checkpoint and resume: :func:`save_state` / :func:`load_state` (``state.pt``: the modules, both
  random streams and the loop's counters) and :func:`keep_snapshot` (every evaluated export kept,
  the best one by evaluation score copied beside it).

Each stage composes the loss terms in its own order: floating-point sums are not associative, and
the same seed must keep giving the same checkpoint.
"""
from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn


# ---------------------------------------------------------------------------------------- rewards
# The reward table lives in services/train/rewards.py (NumPy only, so the learning environments
# import it without torch); the stages take it from here with the other shared pieces.
from services.train.rewards import RewardConfig, displacement, step_rewards  # noqa: E402,F401


# ------------------------------------------------------------------------------------- advantages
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


# --------------------------------------------------------------------------------------- PPO loss
def weighted_mean(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return (x * w).sum() / w.sum().clamp_min(1.0)


def policy_terms(logp_all: torch.Tensor, action: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor,
                 clip: float, counted: torch.Tensor, weight: torch.Tensor | None = None):
    """(clipped surrogate loss, entropy) of a masked policy's log-probabilities ``logp_all``
    (..., 5): the PPO objective -min(r A, clip(r, 1 +- clip) A) with r = pi(a) / pi_old(a), and
    -sum p log p over the actions ``counted`` (the legal ones). Both are means over the samples,
    weighted by ``weight`` when given (the cloud stage: 1 where the DL arrived)."""
    logp = logp_all.gather(-1, action.unsqueeze(-1)).squeeze(-1)
    ratio = torch.exp(logp - logp_old)
    pg = -torch.min(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv)
    p = logp_all.exp()
    ent = -(p * torch.where(counted, logp_all, torch.zeros_like(logp_all))).sum(-1)
    if weight is None:
        return pg.mean(), ent.mean()
    return weighted_mean(pg, weight), weighted_mean(ent, weight)


def weighted_nll(logp_all: torch.Tensor, label: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """The imitation term: the expert label's negative log-likelihood, a ``weight``-ed mean
    (behaviour cloning's masked NLL, eq. 4, and the RL stages' auxiliary BC term)."""
    nll = -logp_all.gather(-1, label.unsqueeze(-1)).squeeze(-1)
    return weighted_mean(nll, weight)


def anneal(coef: float, it: int, frac: float, iterations: int) -> float:
    """``coef`` at iteration 0, falling linearly to 0 at ``frac`` of the iterations."""
    return coef * max(0.0, 1.0 - it / max(1.0, frac * iterations))


def gradient_step(opt: torch.optim.Optimizer, net: nn.Module, loss: torch.Tensor, grad_clip: float) -> None:
    opt.zero_grad()
    loss.backward()
    nn.utils.clip_grad_norm_(net.parameters(), grad_clip)
    opt.step()


# ------------------------------------------------------------------------------ checkpoint, resume
def save_state(path: Path, rng: np.random.Generator, modules: dict, **counters) -> None:
    """``state.pt``: the state dicts of ``modules`` (networks, optimiser, scheduler) under their
    names, the NumPy and the torch random streams, and the loop's ``counters``."""
    torch.save({**{k: m.state_dict() for k, m in modules.items()}, "rng": rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(), **counters}, path)


def load_state(path: Path, rng: np.random.Generator, modules: dict) -> dict:
    """Restores what :func:`save_state` wrote into ``modules`` and ``rng``; returns the whole state
    (its counters for the caller)."""
    st = torch.load(path, weights_only=False)
    for k, m in modules.items():
        m.load_state_dict(st[k])
    rng.bit_generator.state = st["rng"]
    torch.set_rng_state(st["torch_rng"])
    return st


def keep_snapshot(path: Path, out: Path, it: int, score: float, best: float, best_name: str) -> float:
    """Copies the export ``path`` to ``snap/it{it}.npz`` (every evaluated export, for model
    selection) and, if ``score`` beats ``best``, to ``best_name``; returns the new best. Selection
    is on the evaluation seeds, never the benchmark's 0..9."""
    (out / "snap").mkdir(exist_ok=True)
    shutil.copyfile(path, out / "snap" / f"it{it}.npz")
    if score > best:
        best = score
        shutil.copyfile(path, out / best_name)
    return best
