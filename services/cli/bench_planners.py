"""``cdc bench pibt`` and ``cdc bench odrm``: the centralized planners' benchmarks.

``bench pibt``: our compiled PIBT (all agents connected, deterministic moves, ideal channel) against
the reference Python PIBT of the PyPI package ``pymapf`` (``pymapf.algorithms.pibt.pibt_step``,
installed only for the benchmark; skipped with a message when absent) and against ``odrm-astar``
on the same instances: TNCT, per-step planning time (mean, p99) and the whole run's planning
time with the distance tables included.

``bench odrm``: ``odrm-astar`` versus ``local-astar`` at r_ch = 1 with a perfect channel on the
benchmark maps (TNCT mean and 95 % confidence interval over seeds), and the per-step time of
``odrm-astar`` versus r_ch and map size (the paper's runtime-scaling figure, written as a PNG).

Episodes run through the project's batch runner (``services.runner.batch.BatchRun``) when the
cloud link (``services.runner.link``) is available; without it they run through
:func:`ideal_episode`, which emulates an ideal channel: each step ``round(r_ch N)`` agents,
uniformly drawn (seeded), have a successful UL-DL exchange, the cloud's belief is their true
position, and their cloud action overrides the local one.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

BENCH_MAPS = ("random-32-32-20", "random-64-64-20", "maze-32-32-4", "den312d")


# ---------------------------------------------------------------------- episodes
def _maps_dir(maps_dir: str | None) -> str | None:
    if maps_dir:
        return maps_dir
    for cand in (Path.cwd() / "shared" / "maps", Path(__file__).resolve().parents[3] / "shared" / "maps",
                 Path(__file__).resolve().parents[2] / "shared" / "maps"):
        if cand.is_dir():
            return str(cand)
    return None


def _link_available() -> bool:
    try:
        import services.runner.link  # noqa: F401
    except ModuleNotFoundError:
        return False
    return True


def make_cloud(controller: str, tau_ms: float = 20.0, **kw):
    from services.runner.controllers import CONTROLLERS

    spec = CONTROLLERS[controller]
    return spec.make_cloud(tau_ms=tau_ms, **kw)


def ideal_episode(map_spec: str, agents: int, seed: int, controller: str, rch: float = 1.0,
                  eps: tuple = (0.05, 0.05, 0.0), steps: int = 128, tau_ms: float = 20.0,
                  maps_dir: str | None = None, cloud=None, on_step=None) -> dict:
    """One episode with an emulated ideal channel; returns TNCT and the cloud's per-step plan times."""
    from services.mapf.controller import CloudView, combine, select_actions
    from services.mapf.env import EnvConfig, LifelongEnv
    from services.mapf.maps import resolve_map
    from services.runner.controllers import CONTROLLERS

    grid = resolve_map(map_spec, _maps_dir(maps_dir))
    env = LifelongEnv(grid, EnvConfig(agents=agents, steps=steps, seed=seed, eps=eps))
    spec = CONTROLLERS[controller]
    edge = spec.make_edge()
    edge.reset(grid, np.arange(agents), env.cache, seed)
    if cloud is None and spec.cloud is not None:
        cloud = spec.make_cloud(tau_ms=tau_ms)
    if cloud is not None:
        cloud.reset(grid, agents, env.cache, seed)
    rng = np.random.default_rng([seed, 77])
    k = int(round(rch * agents))
    plan_s = []
    t_run = time.perf_counter()
    while not env.done:
        obs = env.observe()
        logits = edge.act(obs)
        if cloud is not None and k > 0:
            conn = np.zeros(agents, bool)
            conn[rng.choice(agents, size=k, replace=False) if k < agents else np.arange(agents)] = True
            view = CloudView(env.t, obs.positions.copy(), np.full(agents, env.t), obs.goals.copy(), conn.copy(),
                             conn.copy())
            t0 = time.perf_counter()
            cl = cloud.plan(view)
            plan_s.append(time.perf_counter() - t0)
            logits = combine(logits, cl, conn, cloud.mode)
        actions = select_actions(logits, obs.mask, False)
        info = env.step(actions)
        if on_step is not None:
            on_step(env, obs, actions, info)
    out = {"tnct": int(env.episode.completed), "plan_s": plan_s, "wall_s": time.perf_counter() - t_run,
           "events": dict(env.episode.event_counts), "map": grid.name}
    if cloud is not None and hasattr(cloud, "summary"):
        out["cloud"] = cloud.summary()
    return out


def episode(map_spec: str, agents: int, seed: int, controller: str, rch: float = 1.0, eps=(0.05, 0.05, 0.0),
            steps: int = 128, tau_ms: float = 20.0, maps_dir: str | None = None) -> dict:
    """An episode through the batch runner with an ideal channel when the link exists, else emulated."""
    if not _link_available() or controller == "local-astar":
        return ideal_episode(map_spec, agents, seed, controller, rch, eps, steps, tau_ms, maps_dir)
    from services.runner.batch import BatchRun
    from services.runner.config import RunConfig

    cfg = RunConfig(map=map_spec, agents=agents, steps=steps, seed=seed, controller=controller, rch=rch,
                    channel="ideal", eps_stay=eps[0], eps_side=eps[1], eps_back=eps[2], tau_ms=tau_ms,
                    maps_dir=_maps_dir(maps_dir))
    run = BatchRun(cfg)
    cloud = getattr(run.link, "cloud", None)
    plan_s = []
    if cloud is not None:  # time every plan call
        orig = cloud.plan

        def timed(view):
            t0 = time.perf_counter()
            r = orig(view)
            plan_s.append(time.perf_counter() - t0)
            return r

        cloud.plan = timed
    s = run.run()
    out = {"tnct": int(s["tnct"]), "plan_s": plan_s, "wall_s": s["wall_s"], "events": s["events"], "map": s["map"]}
    if cloud is not None and hasattr(cloud, "summary"):
        out["cloud"] = cloud.summary()
    return out


# ---------------------------------------------------------------------- statistics
def mean_ci95(x) -> tuple[float, float]:
    """Mean and half-width of the 95 % Student-t confidence interval."""
    x = np.asarray(x, np.float64)
    if len(x) < 2:
        return float(x.mean()) if len(x) else float("nan"), float("nan")
    from scipy import stats

    h = stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x))
    return float(x.mean()), float(h)
