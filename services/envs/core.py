"""The episode the learning environments step: a batch run with an external policy in the edge's seat.

One control step, exactly batch mode's (``services.runner.batch.BatchRun``), split where a policy
decides::

    observe(t):  world obs(t) -> [UL grants -> UL FBL -> cloud plan -> DL grants -> DL FBL]   (exchange)
                 -> the policy's observation: obs(t) + the DL that reached each robot
    step(a):     the policy's moves a(t) -> world step (kernel, arbitration, tasks)           (apply)
                 -> the paper's local rewards r(t) -> observe(t+1)

The radio and cloud part is ``BatchRun.exchange`` (``CloudLink``: the channel emulator's grants,
FBL draws and DL grants, the cloud controller ``config.controller``'s plan) and the world part is
``BatchRun.apply``: the same calls in the same order with the same seeded streams as ``cdc run``, so
replaying a batch run's actions reproduces it exactly (tests/test_envs.py). The policy has no
recurrent state to upload, so the UL carries positions only (``hidden_dim`` 0), and a cloud controller
that reads uploaded hidden states (``hybrid*``) is refused with a one-line error.

Everything here works on all robots at once (arrays of N rows); the wrappers in this package only
repackage those arrays.

Observation of one robot, a float32 vector (:func:`obs_layout` gives the slices):
``fov`` (3, F, F) flattened (obstacles, other agents, guide: services/mapf/observe.py), ``goal_vec``
(2), ``coords`` (2), ``dl`` (6): a DL that reached the robot this step (1/0), then the DL's action
distribution (softmax of its logits over the legal moves: one-hot of the cloud's action for an
override cloud, the residual's own distribution for a residual cloud; zeros without a DL).
The legality mask (N, 5) comes beside it (``mask``). The policy's move is executed as given: an
illegal move bounces to a stay and is counted as a wall hit, as the world does with any intent.

Seeding: ``reset(seed)`` starts episode 0 of that seed; each later ``reset()`` without a seed starts
the next episode, whose run seed is the previous one + 1 (so a sequence of episodes is reproducible).
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from edge_agent import core as edge_core
from services.mapf.controller import Observation
from services.mapf.grid import ACTIONS, ConfigError
from services.mapf.maps import resolve_map
from services.runner.batch import BatchRun, StepRecord
from services.runner.config import RunConfig
from services.runner.controllers import CONTROLLERS
from services.train.rewards import RewardConfig, step_rewards

N_ACTIONS = len(ACTIONS)
DL_WIDTH = 1 + N_ACTIONS


def obs_layout(fov: int = 7) -> dict[str, slice]:
    """The slices of one robot's observation vector, by part."""
    f = 3 * fov * fov
    return {"fov": slice(0, f), "goal_vec": slice(f, f + 2), "coords": slice(f + 2, f + 4),
            "dl": slice(f + 4, f + 4 + DL_WIDTH)}


def obs_size(fov: int = 7) -> int:
    return 3 * fov * fov + 4 + DL_WIDTH


def obs_bounds(fov: int, cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-component bounds of the observation vector on a map of ``cells`` cells. The guide channel
    lies in +-cells / (F - 1): two cells' distances to a goal differ by at most the path between
    them, which can run far outside the window (around a wall), but never past the map's size."""
    lay = obs_layout(fov)
    low = np.zeros(obs_size(fov), np.float32)
    high = np.ones(obs_size(fov), np.float32)
    guide = slice(lay["fov"].start + 2 * fov * fov, lay["fov"].stop)
    low[guide] = -float(cells) / max(fov - 1, 1)
    high[guide] = float(cells) / max(fov - 1, 1)
    low[lay["goal_vec"]] = -1.0
    return low, high


class PolicySeat:
    """The edge controller's seat held for an external policy: no recurrent state, no logits of its
    own (the policy's moves arrive through :meth:`EpisodeCore.step`)."""

    name = "external-policy"
    sample = False
    hidden_dim = 0

    def reset(self, grid, agent_ids, cache, seed) -> None:
        self.n = len(agent_ids)

    def act(self, obs: Observation) -> np.ndarray:
        return np.zeros((obs.n, N_ACTIONS), np.float32)


class EpisodeCore:
    """All robots of one lifelong episode under the channel; see the module doc.

    ``config``: the run (map, agents, horizon, kernel noise, the cloud controller whose plan reaches
    the robots over the channel, scheduler, r_ch, radio); its ``local`` must be unset (the policy is
    the on-board controller). ``rewards``: the reward table's weights (rewards come unscaled).
    """

    def __init__(self, config: RunConfig, rewards: RewardConfig | None = None):
        if config.local is not None:
            raise ConfigError("local: the environment's policy is the on-board controller; leave local unset")
        if config.mode != "batch":
            raise ConfigError(f"mode: the environment steps a batch episode, got mode {config.mode!r}")
        if config.record:
            raise ConfigError("record: the environment does not record (run the replayed moves with cdc run --record)")
        self.config = config.validate()
        spec = CONTROLLERS[config.controller]
        if spec.cloud is not None:
            own_edge = spec.make_edge()
            if edge_core.hidden_dim(own_edge):
                raise ConfigError(f"controller: {config.controller}'s cloud reads the hidden states its on-board "
                                  f"{own_edge.name} uploads, and the environment's policy has none "
                                  f"(use a cloud controller without them, e.g. pibt, odrm-astar, reserve-astar)")
        self.rewards_cfg = rewards or RewardConfig()
        self.n = int(config.agents)
        self.fov = int(config.fov)
        self.horizon = int(config.steps)
        self.seed = int(config.seed)
        self.cells = int(resolve_map(config.map, config.maps_dir).size)  # bounds the guide channel
        self.run: BatchRun | None = None
        self._seat = PolicySeat()
        self._zero_logits = np.zeros((self.n, N_ACTIONS), np.float32)
        self.obs = np.zeros((self.n, obs_size(self.fov)), np.float32)
        self.mask = np.zeros((self.n, N_ACTIONS), np.int8)
        self.last: StepRecord | None = None

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            if not isinstance(seed, (int, np.integer)) or seed < 0:
                raise ConfigError(f"seed: must be a non-negative integer, got {seed!r}")
            self.seed = int(seed)
        elif self.run is not None:
            self.seed += 1  # the next episode of the sequence
        cfg = dataclasses.replace(self.config, seed=self.seed)
        self.run = BatchRun(cfg, edge=self._seat)
        self.grid = self.run.grid
        self.last = None
        self._observe()

    @property
    def t(self) -> int:
        return self.run.env.t

    @property
    def done(self) -> bool:
        return self.run.env.done

    @property
    def tnct(self) -> int:
        return int(self.run.env.episode.completed)

    def step(self, actions: np.ndarray) -> np.ndarray:
        """Execute the moves (N,) of every robot; returns the rewards (N,) float32 and observes the
        next step (its DL included) unless the horizon is reached."""
        if self.run is None:
            raise RuntimeError("step before reset")
        if self.done:
            raise RuntimeError("step after the horizon: reset first")
        t0 = time.perf_counter()
        pos0 = self.run.env.pos
        rec = self.run.apply(self._step_obs, np.asarray(actions, np.int64), self._link, t0)
        connected = None if self._link is None else self._link.connected
        r = step_rewards(self.rewards_cfg, self._step_obs, rec.info, pos0, rec.positions, self.grid.width,
                         connected)
        self.last = rec
        if not self.done:
            self._observe()
        else:
            self.obs[:, obs_layout(self.fov)["dl"]] = 0.0  # the final observation: no step, no DL
        return r

    def summary(self) -> dict:
        """The batch runner's summary of the episode so far (TNCT, events, packets)."""
        return self.run.summary()

    # ------------------------------------------------------------------ observation
    def _observe(self) -> None:
        run = self.run
        o = run.env.observe()
        link = run.exchange(o, self._zero_logits)
        self._step_obs, self._link = o, link
        n, f = self.n, 3 * self.fov * self.fov
        out = self.obs
        out[:, :f] = o.fov.reshape(n, f)
        out[:, f:f + 2] = o.goal_vec
        out[:, f + 2:f + 4] = o.coords
        if link is None:
            out[:, f + 4:] = 0.0
        else:
            got = link.connected
            # With zero local logits the edge's combination rule leaves exactly the DL's logits on the
            # delivered rows (an override's one-hot logits, a residual's Δl).
            z = np.where(o.mask, link.final_logits, -np.inf)
            z -= z.max(axis=1, keepdims=True)
            p = np.exp(z)
            p /= p.sum(axis=1, keepdims=True)
            out[:, f + 4] = got
            out[:, f + 5:] = p * got[:, None]
        self.mask[:] = o.mask
