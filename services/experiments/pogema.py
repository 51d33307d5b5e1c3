"""Our controllers as algorithms inside POGEMA 1.4.0's own lifelong environment (``cdc bench pogema``).

POGEMA runs the episode: its map, its start and goal generator (``on_target='restart'``), its
collision rule (``collision_system='soft'``), its step and its ``avg_throughput`` metric
(goal arrivals ÷ ``max_episode_steps``, summed over agents, ``LifeLongAverageThroughputMetric``).
Each step the adapter reads POGEMA's state (agents' and targets' cells), puts it into one of our
environments as its state (:meth:`services.mapf.env.LifelongEnv.set_state`), builds our
observation from it and lets the controller choose; the actions go back to ``env.step`` in
POGEMA's action encoding (identical to ours: stay, up, down, left, right). Nothing of our
execution model (kernel, arbitration, radio) is involved, so the numbers sit beside the ones
published for POGEMA's benchmark, under its rules:

* ``local-astar``, ``local-gru``, ``astar-follow``, ``local-follow``: the on-board controller of every robot (observations from our
  7×7 FOV, not POGEMA's 11×11 ``obs_radius``);
* ``pibt``: our PIBT cloud controller with every agent connected and every plan delivered (the
  override applied to all agents), over ``local-astar`` edges.

Map sets are made by ``pogema-toolbox`` 0.1.1's own generators (installed by ``make setup``):
``random`` = its ``validation-random`` set (seeds 0–127; 17–21 cells wide, density 0.1–0.3, the
generator's defaults, which match the published set's description), ``mazes`` = its maze
generator at 17–21 cells with the generator's other defaults, ``warehouse`` = the published
``wfi_warehouse`` layout (33×46) as read off the published scenarios (:func:`wfi_warehouse`),
one map with seeds 0–127 as the benchmark runs it. The published maze files are not in the
package, so the maze set is built by the same generator but not proven identical to the
published one; the warehouse layout is inferred from the published start and target cells, not
from the map file.

Reported per (set, N, controller): the mean ``avg_throughput`` over the maps (seeds) with a
95 % bootstrap interval from 1,000 resamples, as pogema-benchmark's tables do.

Runner: a POGEMA episode is not one of our run configs (POGEMA steps the world, not our batch
runner), so the control plane's worker cannot run it and this bench does not go through the sweep
store (:mod:`services.experiments.sweeps`): its episodes run on a process pool here
(:func:`run_pogema`), and a rerun runs them all again. Moving it onto the store needs a second
job kind in the control plane (the store's config model, its validator and the worker dispatching
on the kind), which is the executor package's to add, not this library's.
"""
from __future__ import annotations

import time

import numpy as np

from services.experiments.pogema_ref import load_pogema
from services.experiments.stats import bootstrap_ci

SETS = {
    "random": {"agents": (8, 16, 24, 32, 48, 64), "steps": 256},
    "mazes": {"agents": (8, 16, 24, 32, 48, 64), "steps": 128},
    "warehouse": {"agents": (32, 64, 96, 128, 160, 192), "steps": 256},
}
CONTROLLERS = ("local-astar", "local-gru", "astar-follow", "local-follow", "pibt")
# Published means of avg_throughput (pogema-benchmark raw_data_LMAPF, 128 maps or seeds per cell;
# ../shared/notes/learned_mapf.md): (set, N) -> (RHCR, Follower).
PUBLISHED = {("random", 8): (0.63, 0.59), ("random", 32): (2.29, 1.80), ("random", 64): (3.82, 2.42),
             ("mazes", 64): (2.59, 1.65), ("warehouse", 128): (3.49, 3.15), ("warehouse", 192): (1.57, 3.94)}


class PogemaBenchError(ValueError):
    pass


def set_map(name: str, index: int) -> str:
    """Map ``index`` of set ``name`` in POGEMA's string format (``pogema-toolbox``'s generators)."""
    try:
        if name == "random":
            from pogema_toolbox.generators.random_generator import MapRangeSettings, generate_map

            return generate_map(MapRangeSettings().sample(index))
        if name == "mazes":
            from pogema_toolbox.generators.maze_generator import MazeGenerator, MazeRangeSettings

            st = MazeRangeSettings(width_min=17, width_max=21, height_min=17, height_max=21).sample(index)
            return MazeGenerator.generate_maze(**st)
        if name == "warehouse":
            return wfi_warehouse()
    except ImportError as e:
        raise PogemaBenchError(f"pogema-toolbox is not installed (make setup installs it): {e}") from None
    raise PogemaBenchError(f"--sets: unknown set {name!r} ({', '.join(SETS)})")


def wfi_warehouse() -> str:
    """The benchmark's ``wfi_warehouse`` layout, 33 × 46: eight shelf rows (rows 2, 6, …, 30), each
    three shelves of 10 × 1 cells (columns 7–16, 18–27, 29–38), seven free columns on either side.

    The published map file is not in any package here; this layout is read off the published
    scenarios (pogema-benchmark ``03-warehouse-lmapf.yaml``, ``Scenario-005``: its 192 start cells
    and its targets use the shelf rows only at columns 0–6, 17, 28 and 39–45, and every other row
    fully), so it is inferred, not copied. No ``@``/``$`` marks: the published starts lie anywhere
    free, so POGEMA may place agents on any free cell (1,278 of them)."""
    rows = []
    for r in range(33):
        shelf = r % 4 == 2
        rows.append("".join("#" if shelf and 7 <= c <= 38 and c not in (17, 28) else "." for c in range(46)))
    return "\n".join(rows)


def _grid_of(env):
    from services.mapf.grid import Grid

    return Grid(np.asarray(env.get_obstacles(ignore_borders=True), bool))


def run_episode(map_str: str, agents: int, controller: str, seed: int, steps: int) -> dict:
    """One POGEMA episode with our ``controller``; POGEMA's metrics and our wall time."""
    pogema, why = load_pogema()
    if pogema is None:
        raise PogemaBenchError(why)
    from edge_agent.core import select
    from services.mapf.controller import CloudView, combine
    from services.mapf.env import EnvConfig, LifelongEnv
    from services.mapf.fields import FieldCache
    from services.mapf.heuristics import DistanceCache
    from services.runner.controllers import CONTROLLERS as REGISTRY

    cfg = pogema.GridConfig(map=map_str, num_agents=int(agents), seed=int(seed), max_episode_steps=int(steps),
                            on_target="restart", collision_system="soft", observation_type="POMAPF", obs_radius=5)
    env = pogema.pogema_v0(grid_config=cfg)
    try:
        env.reset(seed=int(seed))
    except OverflowError as e:  # POGEMA: "Not enough possible positions for N agents"
        raise PogemaBenchError(f"--agents: {agents} agents do not fit this map ({e})") from None
    grid = _grid_of(env)
    w = grid.width

    def cells(xy) -> np.ndarray:
        a = np.asarray(xy, np.int64).reshape(-1, 2)
        return a[:, 0] * w + a[:, 1]

    ours = LifelongEnv(grid, EnvConfig(agents=int(agents), seed=int(seed)), cache=DistanceCache(grid))
    spec = REGISTRY[controller]
    edge = spec.make_edge()
    ids = np.arange(agents)
    edge.reset(grid, ids, FieldCache(grid), int(seed))
    cloud = spec.make_cloud()
    if cloud is not None:
        cloud.reset(grid, int(agents), ours.cache, int(seed))
    metrics: dict = {}
    t0 = time.perf_counter()
    for t in range(int(steps)):
        ours.set_state(cells(env.get_agents_xy(ignore_borders=True)), cells(env.get_targets_xy(ignore_borders=True)), t)
        obs = ours.observe()
        logits = edge.act(obs)
        if cloud is not None:  # every agent connected, every plan delivered
            everyone = np.ones(agents, bool)
            view = CloudView(t, obs.positions.copy(), np.full(agents, t), obs.goals.copy(), everyone, everyone)
            logits = combine(logits, cloud.plan(view), everyone, cloud.mode)
        actions = select(int(seed), obs, logits, edge.sample)  # the edges' own rule and stream
        _, _, term, trunc, infos = env.step(actions.tolist())
        if all(trunc) or all(term):
            metrics = dict(infos[0].get("metrics", {}))
            break
    wall = time.perf_counter() - t0
    if "avg_throughput" not in metrics:
        raise PogemaBenchError("POGEMA returned no avg_throughput at the episode's end")
    return {"avg_throughput": float(metrics["avg_throughput"]), "wall_s": wall, "steps": int(steps),
            "ms_per_agent_step": 1e3 * wall / (int(steps) * int(agents))}


def pogema_cells(sets, controllers, agents=None) -> list[tuple[str, int, str]]:
    """(set, N, controller) in report order; ``agents`` overrides every set's own N."""
    return [(s, n, c) for s in sets for n in (agents or SETS[s]["agents"]) for c in controllers]


def episode_job(job: tuple) -> dict:
    """One POGEMA episode ``(set, map index, N, controller, steps)`` in a pool process (one thread)."""
    from services.runner.threads import one_thread

    one_thread()
    name, index, agents, controller, steps = job
    r = run_episode(set_map(name, index), agents, controller, seed=index, steps=steps)
    return {"set": name, "map": index, "agents": agents, "controller": controller, **r}


def run_pogema(sets, controllers, maps: int, agents=None, workers: int = 2) -> list[dict]:
    """Every cell's ``maps`` episodes (maps or seeds 0..maps-1), on ``workers`` processes."""
    from concurrent.futures import ProcessPoolExecutor

    jobs = [(s, i, n, c, SETS[s]["steps"]) for s, n, c in pogema_cells(sets, controllers, agents)
            for i in range(maps)]
    if workers == 1:
        return [episode_job(j) for j in jobs]
    with ProcessPoolExecutor(workers) as ex:
        return list(ex.map(episode_job, jobs, chunksize=4))


def pogema_table(rows: list[dict], sets, controllers, agents=None) -> list[dict]:
    """Per (set, N, controller): mean avg_throughput, its 95 % bootstrap interval, ms per agent-step
    and the published means beside it."""
    table = []
    for s, n, c in pogema_cells(sets, controllers, agents):
        mine = [r for r in rows if (r["set"], r["agents"], r["controller"]) == (s, n, c)]
        v = [r["avg_throughput"] for r in mine]
        ms = [r["ms_per_agent_step"] for r in mine]
        mean, lo, hi = bootstrap_ci(v)
        pub = PUBLISHED.get((s, n))
        table.append({"set": s, "agents": n, "controller": c, "maps": len(v), "avg_throughput": round(mean, 3),
                      "ci95": [round(lo, 3), round(hi, 3)], "ms_per_agent_step": round(float(sum(ms) / len(ms)), 4),
                      "published_rhcr": pub[0] if pub else None, "published_follower": pub[1] if pub else None})
    return table
