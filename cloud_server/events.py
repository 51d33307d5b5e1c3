"""Event-estimator (EEM) training targets: Monte-Carlo rollouts of the real dynamics (issue 13, part 4).

The paper's EEM predicts, per agent i and event type e in ``EVENTS`` = (vertex, edge, wall, wait),
the near-future probability ŷ_{i,e} of the event. Its targets come from M rollouts of horizon H from
the current state, following the current local policy through the real stochastic kernel and
arbitration, with a time decay ξ. This module computes those targets and the class-balanced BCE
weights of eq. (6). Pure: NumPy only, no torch (so there is no gradient path through any branch,
in particular not through a with-cloud branch of the counterfactual pairs).

Decisions (the paper leaves them open):

- **Events**, per agent per step, read from the world's own :class:`~services.mapf.env.StepInfo`:
  ``vertex`` = ``EV_VERTEX`` bit, ``edge`` = ``EV_EDGE`` bit (a swap attempt), ``wall`` =
  ``EV_WALL`` bit (a kernel slip into a wall or off the map: bounce-to-stay), ``wait`` = the agent
  did not move and its wait cause is not ``WAIT_GOAL`` — the same definition as the local reward
  table's wait penalty (``services.train.rewards.step_rewards``).
- **Target form: the decayed first occurrence** (the "decayed max"), not the noisy-or product.
  For rollout m let τ_m ∈ {1..H} be the first step at which event e happens to agent i; the
  rollout contributes ``ξ^(τ_m - 1)`` (0 if it never happens) and ``y = mean_m``. With ξ = 1 this is
  exactly the Monte-Carlo estimate of P(e happens within H steps), the probability the paper says
  the EEM estimates; ξ < 1 discounts events that come later. The product form
  ``1 - Π_k (1 - ξ^k 1[e at k])`` would count a repeated event as extra evidence and so mix
  frequency into the probability; the first occurrence does not.
- **Decay offset**: the paper writes ξ^τ for τ ∈ {1..H}; we use ξ^(τ-1), i.e. the paper's weights
  divided by ξ, so that an event certain at the very next step has target exactly 1 (a target is a
  probability, the BCE's label). Both are the same family; ``xi`` is the same parameter.
- **Policy**: step 1 samples from the given local logits (the logits the edge acts on now:
  ``Context.logits`` / the mirror's head of ĥ). Later steps either hold those logits (default:
  re-masked by the legality at the agent's current cell, so an agent keeps its intent; exact for a
  corridor or open floor, the same mean-field simplification as the belief rollout) or call
  ``policy(k, obs)``, a caller-supplied batched policy (e.g. the local GRU carrying one hidden state
  per rollout) that gets the M rollouts' observations at step k ≥ 1 and returns (M, N, 5) logits.
  Actions: the edge's masked-softmax sampling (``select_actions``, inverse CDF of one uniform per
  agent per step) or greedy (``sample=False``), as the edge's controller does.
- **Dynamics**: every rollout is a clone of one :class:`~services.mapf.env.LifelongEnv` set to the
  state (positions, goals, occupancy, distance fields; :func:`env_at` / :func:`clone_env`) and
  stepped by ``LifelongEnv.step`` itself: kernel ε, bounce-to-stay, arbitration and lifelong goal
  reassignment are the world's code, nothing re-implemented. A goal reached inside the horizon is
  replaced by a uniform draw in the agent's component (the env's own rule without a scenario; the
  task manager's next order is not part of the state).
- **Randomness**: one seeded :class:`numpy.random.Generator` (or an int seed) draws three 63-bit
  seeds per rollout (kernel, goals, actions), in rollout order, before anything runs, and every
  stream draws a fixed amount per step; so the targets are a function of (state, logits, seed).
  :func:`counterfactual_targets` reuses the same per-rollout seeds for both branches (common random
  numbers), so Δy = y⁽⁰⁾ − y⁽¹⁾ measures the policy difference, not sampling noise.
- **Communication outcomes**: a local-only (no-cloud) branch has none. A with-cloud branch is the
  caller's ``policy`` (it decides per step and agent whether a residual arrived); the DL draws are
  the caller's, from its own seeded stream.

**Class-balanced BCE** (:func:`class_weights`, :func:`balanced_bce`): targets are soft, so the
positive rate of event e in a batch is ``p_e = mean(y[:, e])``. ``pos_weight_e = (1 - p_e) / p_e``
(clipped to ``[1/max_weight, max_weight]``, 1 when the batch has no positive mass) makes positives
and negatives of each event weigh the same; ``alpha_e = 1 / (p_e pos_weight_e + 1 - p_e)`` (the
inverse of the mean per-sample weight) then gives every event type the same total weight, which is
eq. (6)'s α_e. The loss per sample is ``Σ_e α_e [-pos_weight_e y log σ(z) - (1 - y) log(1 - σ(z))]``,
the definition of ``torch.nn.BCEWithLogitsLoss(pos_weight=...)`` times α_e, so a trainer can use
either.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from services.mapf.controller import Observation, select_actions
from services.mapf.env import EnvConfig, Episode, LifelongEnv
from services.mapf.grid import Grid
from services.mapf.heuristics import DistanceCache
from services.mapf.kernel import EV_EDGE, EV_VERTEX, EV_WALL, WAIT_GOAL

EVENTS = ("vertex", "edge", "wall", "wait")
E_VERTEX, E_EDGE, E_WALL, E_WAIT = range(4)
N_ACTIONS = 5

Policy = Callable[[int, Sequence[Observation]], np.ndarray]


@dataclass(frozen=True)
class TargetConfig:
    horizon: int = 8  # H: rollout steps
    xi: float = 0.9  # ξ in (0, 1]: weight ξ^(τ-1) of a first occurrence at step τ
    rollouts: int = 32  # M
    eps: tuple[float, float, float] = (0.05, 0.05, 0.0)  # the kernel's (stay, side, back), as the world
    sample: bool = True  # sample actions from the masked softmax (the edge's local-gru); False: greedy

    def validate(self) -> "TargetConfig":
        if not isinstance(self.horizon, (int, np.integer)) or self.horizon < 1:
            raise ValueError(f"horizon: must be an integer >= 1, got {self.horizon!r}")
        if not isinstance(self.rollouts, (int, np.integer)) or self.rollouts < 1:
            raise ValueError(f"rollouts: must be an integer >= 1, got {self.rollouts!r}")
        if not (0.0 < float(self.xi) <= 1.0):
            raise ValueError(f"xi: must be in (0, 1], got {self.xi!r}")
        if len(self.eps) != 3 or any(not 0.0 <= float(e) <= 1.0 for e in self.eps) or sum(self.eps) > 1 + 1e-12:
            raise ValueError(f"eps: three probabilities (stay, side, back) summing to at most 1, got {self.eps!r}")
        return self


@dataclass
class EventTargets:
    """Targets of one state: ``y`` (N, 4) in [0, 1], columns ``EVENTS``; ``first`` (M, N, 4) int:
    the first step (1..H) each event happened in each rollout, 0 if it did not."""

    y: np.ndarray
    first: np.ndarray
    config: TargetConfig


# ---------------------------------------------------------------------------- state cloning
def env_at(grid: Grid, pos: np.ndarray, goals: np.ndarray, eps=(0.05, 0.05, 0.0),
           cache: DistanceCache | None = None, fov: int = 7) -> LifelongEnv:
    """A :class:`LifelongEnv` standing in the given state: agent i at cell ``pos[i]`` with goal
    ``goals[i]`` (flat cells), occupancy and distance fields set as the env keeps them. Its random
    streams are placeholders: :func:`clone_env` gives every rollout its own."""
    pos = np.asarray(pos, np.int64)
    goals = np.asarray(goals, np.int64)
    n = len(pos)
    if pos.ndim != 1 or goals.shape != pos.shape or n == 0:
        raise ValueError(f"pos, goals: two (N,) arrays of flat cells, got {pos.shape} and {goals.shape}")
    for name, c in (("pos", pos), ("goals", goals)):
        if (c < 0).any() or (c >= grid.size).any() or grid.obstacles.ravel()[c].any():
            raise ValueError(f"{name}: every cell must be a free cell of {grid.name}")
    if len(np.unique(pos)) != n:
        raise ValueError("pos: two agents share a cell")
    if (grid.component[goals] != grid.component[pos]).any():
        raise ValueError("goals: a goal lies outside its agent's connected component")
    env = LifelongEnv(grid, EnvConfig(agents=n, steps=1, seed=0, fov=fov, eps=tuple(float(e) for e in eps)), None, cache)
    env.pos = pos.copy()
    env.goals[:] = goals
    env.occ[:] = -1
    env.occ[env.pos] = np.arange(n)
    env._refresh_fields(np.arange(n))
    return env


def clone_env(env: LifelongEnv, kernel_seed: int, goal_seed: int, observe: bool = True) -> LifelongEnv:
    """An independent copy of ``env``'s state with fresh kernel and goal streams. Copies every array
    ``LifelongEnv.step`` writes in place (goals, occupancy, scratch, the padded distance fields);
    shares the static tables. ``observe=False`` skips the distance fields (they only feed
    observations): the clone's goal reassignment then leaves them stale and ``observe()`` must not
    be called on it."""
    c = copy.copy(env)
    c.goals = env.goals.copy()
    c.occ = env.occ.copy()
    c._scratch = env._scratch.copy()
    c.pos = env.pos.copy()
    c.episode = Episode()
    c._rng_kernel = np.random.default_rng(int(kernel_seed))
    c._rng_goals = np.random.default_rng(int(goal_seed))
    c._u_block = np.empty((0, 3, env.n))
    c._u_next = 0
    if observe:
        c._goal_pad = env._goal_pad.copy()
    else:
        c._goal_pad = None
        c._refresh_fields = lambda agents: None  # fields unused without observations
    return c


def step_events(info) -> np.ndarray:
    """(N, 4) bool events of one :class:`StepInfo`, columns ``EVENTS`` (module doc)."""
    ev = info.events
    out = np.empty((len(ev), 4), bool)
    out[:, E_VERTEX] = (ev & EV_VERTEX) != 0
    out[:, E_EDGE] = (ev & EV_EDGE) != 0
    out[:, E_WALL] = (ev & EV_WALL) != 0
    out[:, E_WAIT] = ~info.moved & (info.wait != WAIT_GOAL)
    return out


def legal_mask(grid: Grid, pos: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """(N, 5) the edge's legality mask (as ``observe``): stay always; a move if its neighbour is a
    free cell and the agent is not on its goal."""
    m = grid.neighbors[pos] >= 0
    m[:, 0] = True
    m[pos == goals, 1:] = False
    return m


def rollout_seeds(rng: np.random.Generator | int, rollouts: int) -> np.ndarray:
    """(M, 3) int64 per-rollout seeds (kernel, goals, actions), drawn in rollout order."""
    g = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(int(rng))
    return g.integers(0, 2**63 - 1, size=(int(rollouts), 3), dtype=np.int64)


# ---------------------------------------------------------------------------- targets
def _first_occurrences(env: LifelongEnv, logits: np.ndarray, seeds: np.ndarray, cfg: TargetConfig,
                       policy: Policy | None) -> np.ndarray:
    m_r, n, hz = len(seeds), env.n, int(cfg.horizon)
    envs = [clone_env(env, s[0], s[1], observe=policy is not None) for s in seeds]
    act_rng = [np.random.default_rng(int(s[2])) for s in seeds]
    first = np.zeros((m_r, n, 4), np.int64)
    grid = env.grid
    for k in range(hz):
        lg = None
        if k > 0 and policy is not None:
            obs = [e.observe() for e in envs]
            lg = np.asarray(policy(k, obs), np.float32)
            if lg.shape != (m_r, n, N_ACTIONS):
                raise ValueError(f"policy: expected ({m_r}, {n}, {N_ACTIONS}) logits, got {lg.shape}")
        for m, e in enumerate(envs):
            u = act_rng[m].random(n)  # one uniform per agent per step, drawn whether sampling or not
            if lg is None:
                row, mask = logits, legal_mask(grid, e.pos, e.goals)
            else:
                row, mask = lg[m], obs[m].mask
            acts = select_actions(row, mask, cfg.sample, u if cfg.sample else None)
            hit = step_events(e.step(acts))
            new = hit & (first[m] == 0)
            first[m][new] = k + 1
    return first


def event_targets(grid: Grid, pos: np.ndarray, goals: np.ndarray, logits: np.ndarray,
                  rng: np.random.Generator | int, config: TargetConfig = TargetConfig(),
                  policy: Policy | None = None, cache: DistanceCache | None = None,
                  env: LifelongEnv | None = None) -> EventTargets:
    """EEM targets of one state (module doc): ``logits`` (N, 5) the local logits now (unmasked;
    masked at each step by the legality at the agent's cell), ``rng`` a seeded generator or seed,
    ``policy`` the optional batched policy for steps 2..H. ``env``: an :func:`env_at` of the same
    state to reuse (skips building one)."""
    cfg = config.validate()
    if env is None:
        env = env_at(grid, pos, goals, cfg.eps, cache)
    lg = np.asarray(logits, np.float32)
    if lg.shape != (env.n, N_ACTIONS):
        raise ValueError(f"logits: expected ({env.n}, {N_ACTIONS}), got {lg.shape}")
    seeds = rollout_seeds(rng, cfg.rollouts)
    first = _first_occurrences(env, lg, seeds, cfg, policy)
    return EventTargets(decayed_mean(first, cfg.xi), first, cfg)


def decayed_mean(first: np.ndarray, xi: float) -> np.ndarray:
    """``mean_m ξ^(τ_m - 1)`` over rollouts (axis 0), 0 where ``first`` is 0."""
    f = np.asarray(first)
    w = np.where(f > 0, np.power(float(xi), np.maximum(f - 1, 0).astype(np.float64)), 0.0)
    return w.mean(axis=0)


def counterfactual_targets(grid: Grid, pos: np.ndarray, goals: np.ndarray, logits: np.ndarray,
                           with_cloud: Policy, cloud_logits: np.ndarray, rng: np.random.Generator | int,
                           config: TargetConfig = TargetConfig(), local: Policy | None = None,
                           cache: DistanceCache | None = None) -> tuple[EventTargets, EventTargets, np.ndarray]:
    """Relief targets: branch (0) follows the local policy (``logits``, then ``local`` or held),
    branch (1) the hybrid (``cloud_logits`` (N, 5) at step 1 — local + g Δℓ, the caller's DL
    outcome — then ``with_cloud``), from the same state and the same per-rollout seeds. Returns
    (y⁽⁰⁾, y⁽¹⁾, Δy = y⁽⁰⁾ − y⁽¹⁾). Everything is NumPy: the with-cloud actor is a fixed function
    here, no gradient can flow through it."""
    cfg = config.validate()
    env = env_at(grid, pos, goals, cfg.eps, cache)
    seeds = rollout_seeds(rng, cfg.rollouts)
    out = []
    for lg, pol in ((logits, local), (cloud_logits, with_cloud)):
        lg = np.asarray(lg, np.float32)
        if lg.shape != (env.n, N_ACTIONS):
            raise ValueError(f"logits: expected ({env.n}, {N_ACTIONS}), got {lg.shape}")
        first = _first_occurrences(env, lg, seeds, cfg, pol)
        out.append(EventTargets(decayed_mean(first, cfg.xi), first, cfg))
    return out[0], out[1], out[0].y - out[1].y


# ---------------------------------------------------------------------------- class-balanced BCE
def class_weights(y: np.ndarray, max_weight: float = 100.0) -> tuple[np.ndarray, np.ndarray]:
    """``(pos_weight, alpha)``, each (4,), from a batch of targets ``y`` (B, 4) (module doc)."""
    y = np.asarray(y, np.float64).reshape(-1, len(EVENTS))
    if ((y < 0) | (y > 1)).any() or np.isnan(y).any():
        raise ValueError("y: targets must lie in [0, 1]")
    p = y.mean(axis=0) if len(y) else np.zeros(len(EVENTS))
    with np.errstate(divide="ignore", invalid="ignore"):
        pw = np.where(p > 0, (1.0 - p) / np.where(p > 0, p, 1.0), 1.0)
    pw = np.clip(pw, 1.0 / max_weight, max_weight)
    alpha = 1.0 / (p * pw + (1.0 - p))
    return pw, alpha


def balanced_bce(z: np.ndarray, y: np.ndarray, pos_weight: np.ndarray, alpha: np.ndarray) -> float:
    """Eq. (6): mean over samples of ``Σ_e α_e BCE_pw(σ(z_e), y_e)`` for logits ``z`` (B, 4)."""
    z = np.asarray(z, np.float64)
    y = np.asarray(y, np.float64)
    log_p = -np.logaddexp(0.0, -z)  # log σ(z), stable
    log_q = -np.logaddexp(0.0, z)  # log (1 - σ(z))
    per = -(np.asarray(pos_weight) * y * log_p + (1.0 - y) * log_q)
    return float((per * np.asarray(alpha)).sum(axis=1).mean())


__all__ = ["EVENTS", "TargetConfig", "EventTargets", "event_targets", "counterfactual_targets", "env_at",
           "clone_env", "step_events", "legal_mask", "rollout_seeds", "decayed_mean", "class_weights",
           "balanced_bce"]
