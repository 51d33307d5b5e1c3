"""The environment's speed against the batch runner's, measured in the same process (``cdc bench env``).

Per repeat, on the same config (map, N, horizon, seed, cloud controller, channel):

- ``batch``: a whole ``BatchRun`` episode (its edge controller, the link, the cloud, the world);
- ``pettingzoo``: the same episode through :class:`CdcParallelEnv`, the moves the batch episode
  executed replayed as the policy's (so both walk the same trajectory and the cloud plans the same
  states), dicts in and out included; no policy cost is counted, as a trainer's own;
- ``vector``: the same through :class:`RobotsVectorEnv` (arrays in and out).

Rates are agent-steps per second (N x steps / wall). Both sides alternate within a repeat so they see
the same machine load; the median over repeats is reported with the ratio env / batch. A warm-up
episode first loads the compiled kernels.
"""
from __future__ import annotations

import dataclasses
import statistics
import time

import numpy as np

from services.envs.pettingzoo_env import CdcParallelEnv
from services.envs.vector_env import RobotsVectorEnv
from services.runner.batch import BatchRun
from services.runner.config import RunConfig

TARGET_RATIO = 0.5  # the bar: the env steps >= 0.5 x the batch runner's agent-steps/s


def _batch(cfg: RunConfig) -> tuple[float, np.ndarray, int]:
    run = BatchRun(cfg)
    moves = []
    t0 = time.perf_counter()
    run.run(on_step=lambda rec: moves.append(rec.actions))
    return time.perf_counter() - t0, np.stack(moves), int(run.env.episode.completed)


def _pettingzoo(cfg: RunConfig, moves: np.ndarray) -> tuple[float, int]:
    env = CdcParallelEnv(cfg)
    agents = env.possible_agents
    t0 = time.perf_counter()
    env.reset(seed=cfg.seed)
    for m in moves:
        env.step(dict(zip(agents, m.tolist())))
    return time.perf_counter() - t0, env.core.tnct


def _vector(cfg: RunConfig, moves: np.ndarray) -> tuple[float, int]:
    env = RobotsVectorEnv(cfg)
    t0 = time.perf_counter()
    env.reset(seed=cfg.seed)
    info = {}
    for m in moves:
        _, _, _, _, info = env.step(m)
    wall = time.perf_counter() - t0  # includes the autoreset after the last step (a trainer pays it too)
    return wall, int(info["tnct"][0])


def bench_env(map_name: str = "random-32-32-20", agents: int = 64, steps: int = 128, seed: int = 0,
              controller: str = "pibt", rch: float = 0.5, repeats: int = 3, maps_dir: str | None = None) -> dict:
    cfg = RunConfig(map=map_name, maps_dir=maps_dir, agents=agents, steps=steps, seed=seed, controller=controller,
                    rch=rch).validate()
    warm = dataclasses.replace(cfg, steps=min(steps, 8))
    _, wmoves, _ = _batch(warm)
    _pettingzoo(warm, wmoves)
    _vector(warm, wmoves)
    walls = {"batch": [], "pettingzoo": [], "vector": []}
    tnct = {}
    for _ in range(repeats):
        w, moves, tnct["batch"] = _batch(cfg)
        walls["batch"].append(w)
        w, tnct["pettingzoo"] = _pettingzoo(cfg, moves)
        walls["pettingzoo"].append(w)
        w, tnct["vector"] = _vector(cfg, moves)
        walls["vector"].append(w)
    rate = {k: agents * steps / statistics.median(v) for k, v in walls.items()}
    return {"map": map_name, "agents": agents, "steps": steps, "seed": seed, "controller": controller, "rch": rch,
            "repeats": repeats, "tnct": tnct,
            "batch_agent_steps_per_s": round(rate["batch"], 1),
            "pettingzoo_agent_steps_per_s": round(rate["pettingzoo"], 1),
            "vector_agent_steps_per_s": round(rate["vector"], 1),
            "ratio_pettingzoo": round(rate["pettingzoo"] / rate["batch"], 3),
            "ratio_vector": round(rate["vector"] / rate["batch"], 3),
            "target_ratio": TARGET_RATIO,
            "holds": min(rate["pettingzoo"], rate["vector"]) >= TARGET_RATIO * rate["batch"]}


def format_row(r: dict) -> str:
    return (f"env bench  {r['map']}  N {r['agents']}  H {r['steps']}  {r['controller']}  r_ch {r['rch']}  "
            f"(median of {r['repeats']})\n"
            f"  batch runner   {r['batch_agent_steps_per_s']:>10.0f} agent-steps/s   TNCT {r['tnct']['batch']}\n"
            f"  PettingZoo     {r['pettingzoo_agent_steps_per_s']:>10.0f} agent-steps/s   TNCT {r['tnct']['pettingzoo']}"
            f"   x{r['ratio_pettingzoo']:.2f}\n"
            f"  vector env     {r['vector_agent_steps_per_s']:>10.0f} agent-steps/s   TNCT {r['tnct']['vector']}"
            f"   x{r['ratio_vector']:.2f}\n"
            f"  target         >= x{r['target_ratio']}  {'holds' if r['holds'] else 'MISSED'}")
