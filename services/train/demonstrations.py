"""Expert demonstrations for behaviour cloning (``cdc expert --controller odrm|pibt ... --out data.npz``).

The expert is a cloud controller that sees every agent (a perfect channel at r_ch = 1: every
agent's true position, every goal): ``odrm`` is ``odrm-astar`` (ODrM* in the conflict windows,
A* elsewhere), ``pibt`` is ``pibt``. The episodes run through the batch runner
(``services.runner.batch.BatchRun``: the expert is the cloud controller behind the link, on an
ideal channel at r_ch = 1, so every agent's exchange succeeds). Each step every agent's egocentric
observation is recorded with its legality mask and the action the step executed (the expert's,
chosen by the rule execution uses: masked selection under that mask), so a recorded action is
always legal and is exactly the action the environment executes. Episode ``e`` uses seed ``seed + e``.

The ``.npz`` holds one row per (episode, step, agent):

- ``fov`` (M, 3, F, F) float32, ``goal_vec`` (M, 2) float32, ``coords`` (M, 2) float32: the
  observation (``services.mapf.controller.Observation``);
- ``mask`` (M, 5) bool: the legality mask; ``action`` (M,) int64: the expert action (ACTIONS order);
- ``agent`` (M,) int64, ``step`` (M,) int64, ``episode`` (M,) int64;
- ``tnct`` (E,) int64 per episode, and ``meta``: a JSON string (map, controller, agents, steps,
  seeds, fov, eps, tau_ms, actions).
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

EXPERTS = {"odrm": "odrm-astar", "pibt": "pibt"}


def record(controller: str, map_spec: str, agents: int, episodes: int, steps: int = 128, seed: int = 0,
           fov: int = 7, eps: tuple = (0.05, 0.05, 0.0), tau_ms: float = 20.0, maps_dir: str | None = None,
           scen: str | None = None, progress: bool = True) -> dict:
    """Run the expert and return the demonstration arrays (see the module docstring)."""
    from services.runner.batch import BatchRun
    from services.runner.config import RunConfig
    from services.runner.controllers import CONTROLLERS

    if controller not in EXPERTS:
        raise ValueError(f"--controller: must be one of {', '.join(EXPERTS)}, got {controller!r}")
    name = EXPERTS[controller]
    if name not in CONTROLLERS:
        raise ValueError(f"--controller: {name} is not available")
    if episodes < 1:
        raise ValueError(f"--episodes: must be >= 1, got {episodes}")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes * steps, desc=f"expert {controller}", unit="step", file=sys.stderr)
    cols: dict[str, list] = {k: [] for k in ("fov", "goal_vec", "coords", "mask", "action", "agent", "step", "episode")}
    tnct = []

    def on_step(rec, e):
        # The expert must have decided every action: every agent's exchange succeeded (ideal channel, r_ch 1).
        if not rec.link.connected.all():
            raise RuntimeError(f"expert: step {rec.t}: {int((~rec.link.connected).sum())} agents without the "
                               "expert's action")
        obs = rec.obs
        cols["fov"].append(obs.fov)
        cols["goal_vec"].append(obs.goal_vec)
        cols["coords"].append(obs.coords)
        cols["mask"].append(obs.mask)
        cols["action"].append(rec.actions)
        cols["agent"].append(obs.agent_ids)
        cols["step"].append(np.full(agents, obs.t, np.int64))
        cols["episode"].append(np.full(agents, e, np.int64))
        if bar is not None:
            bar.update(1)

    grid = None
    try:
        for e in range(episodes):
            # The product's own episode loop: the expert is the cloud controller behind the batch
            # runner's link on an ideal channel at r_ch = 1, so it hears and answers every agent.
            cfg = RunConfig(map=map_spec, maps_dir=maps_dir, scen=scen, agents=agents, steps=steps, seed=seed + e,
                            fov=fov, eps_stay=eps[0], eps_side=eps[1], eps_back=eps[2], controller=name, rch=1.0,
                            channel="ideal", tau_ms=tau_ms)
            run = BatchRun(cfg, own_cloud_tables=True)
            grid = run.grid
            run.run(lambda rec, e=e: on_step(rec, e))
            tnct.append(run.env.episode.completed)
    finally:
        if bar is not None:
            bar.close()
    out = {k: np.concatenate(v) for k, v in cols.items()}
    out["action"] = out["action"].astype(np.int64)
    out["tnct"] = np.asarray(tnct, np.int64)
    from services.mapf.grid import ACTIONS

    out["meta"] = np.array(json.dumps({
        "map": grid.name, "controller": name, "expert": controller, "agents": agents, "steps": steps,
        "episodes": episodes, "seeds": [seed + e for e in range(episodes)], "fov": fov, "eps": list(eps),
        "tau_ms": tau_ms, "actions": list(ACTIONS), "scen": scen,
    }))
    return out


def save(path: str, data: dict) -> None:
    p = Path(path)
    if p.suffix != ".npz":
        raise ValueError(f"--out: expected a .npz path, got {path!r}")
    if not p.parent.exists():
        raise ValueError(f"--out: directory {str(p.parent)!r} does not exist")
    tmp = p.with_name(p.name + ".part.npz")
    np.savez_compressed(tmp, **data)
    os.replace(tmp, p)
