"""The paper's grid, defined once, and every experiment's job list built from it.

* :func:`part_sweeps` / :func:`training_plan`: ``cdc reproduce``'s parts as sweeps
  (``{"name", "grid", "base"}``, the sweep store's own spec);
* :func:`hybrid_jobs`: ``cdc bench hybrid``'s episodes (a list of run-config cells, not a
  cartesian product; :func:`services.experiments.sweeps.as_sweeps` packs them into sweeps).

Settings, reported beside each other: ``default`` = our defaults (``submodular-ul``, the joint
greedy; blocklength over one slot); ``literal`` = the paper to the letter (``submodular-ul-paper``,
``--radio blocklength=tpkt``).
"""
from __future__ import annotations

import json

from cloud_server.odrm_astar import DEFAULT_EXPANSIONS

# The paper's TNCT grid: maps, N and r_ch. The benches run on the four maps after the empty one.
PAPER_MAPS = ("empty-48-48", "random-32-32-20", "random-64-64-20", "maze-32-32-4", "den312d")
BENCH_MAPS = PAPER_MAPS[1:]
PAPER_AGENTS = (32, 64, 128, 256)
PAPER_RCH = (0.0, 0.25, 0.5, 0.75, 1.0)
PAPER_SEEDS = 5
PAPER_STEPS = 128
SETTINGS = {"default": {"scheduler": "submodular-ul"},
            "literal": {"scheduler": "submodular-ul-paper", "radio": {"blocklength": "tpkt"}}}
QUICK_MAPS = ("gen:random:20x20:0.15:seed=1", "gen:maze:24x24:2:seed=2")
PARTS = ("tnct", "runtime", "ablation", "training", "allocator", "service")
TRAIN_RUNS = {"hybrid": True, "hybrid-noeem": False}  # run name -> CloudConfig.eem
FREE_CONTROLLERS = ("astar-plain", "local-astar", "local-gru")  # no communication: once per map, N, seed
COMM_CONTROLLERS = ("odrm-astar", "pibt", "hybrid")
ALLOCATORS = ("submodular-ul", "submodular-ul-paper", "topk-snr", "round-robin", "random-k")


def part_sweeps(part: str, quick: bool = False, seeds: int | None = None, steps: int | None = None) -> list[dict]:
    """The sweeps of one ``cdc reproduce`` part: ``[{"name", "grid", "base"}]``."""
    S = list(range(seeds if seeds is not None else (2 if quick else PAPER_SEEDS)))
    T = steps if steps is not None else (16 if quick else PAPER_STEPS)
    maps = list(QUICK_MAPS if quick else PAPER_MAPS)
    agents = [8, 16] if quick else list(PAPER_AGENTS)
    rch = [0.0, 0.5, 1.0] if quick else list(PAPER_RCH)
    out: list[dict] = []

    def add(name, grid, base):
        out.append({"name": f"reproduce/{part}/{name}", "grid": grid, "base": {"steps": T, **base}})

    if part == "tnct":
        add("free", {"map": maps, "agents": agents, "controller": list(FREE_CONTROLLERS), "seed": S}, {"rch": 0.0})
        for setting, over in SETTINGS.items():
            add(setting, {"map": maps, "agents": agents, "rch": rch, "controller": list(COMM_CONTROLLERS),
                          "seed": S}, dict(over))
    elif part == "runtime":
        rmaps = [maps[0], maps[1]] if quick else ["random-32-32-20", "random-64-64-20"]
        for setting, over in SETTINGS.items():
            add(setting, {"map": rmaps, "agents": agents[-3:] if not quick else agents, "rch": rch,
                          "controller": ["hybrid", "odrm-astar"], "seed": S[:3]},
                {"steps": min(T, 32), **over})
    elif part == "ablation":
        amap = maps[0] if quick else "random-64-64-20"
        for setting, over in SETTINGS.items():
            add(setting, {"rch": [r for r in rch if r > 0], "controller": ["hybrid", "hybrid-noeem"], "seed": S},
                {"map": amap, "agents": agents[-1], **over})
        add("free", {"controller": ["local-gru", "local-gru-noil"], "seed": S},
            {"map": amap, "agents": agents[-1], "rch": 0.0})
    elif part == "service":
        # the same cells in batch mode and in service mode (real processes over the bus, T_pkt =
        # 100 ms deadlines): what network timing costs in TNCT, paired seed by seed
        smaps = list(QUICK_MAPS[:1]) if quick else ["random-32-32-20", "maze-32-32-4"]
        ctrls = ["local-astar", "hybrid"] if quick else ["local-astar", "local-gru", "pibt", "odrm-astar", "hybrid"]
        add("default", {"map": smaps, "controller": ctrls, "mode": ["batch", "service"], "seed": S[:3]},
            {"agents": agents[0] if quick else 64, "rch": 0.5, "tpkt": 0.1, "edge_processes": 2 if quick else 4,
             **SETTINGS["default"]})
    elif part == "training":
        plan = training_plan(quick, seeds, steps)
        out.append(plan["baselines"])
    elif part == "allocator":
        amap = maps[0] if quick else "random-64-64-20"
        # quick: one r_ch (each cell is a worker process; the paper's two would double the smoke run)
        arch = [0.5] if quick else [0.25, 0.5]
        for setting, over in SETTINGS.items():  # the scheduler is the axis; the setting's radio stays
            add(setting, {"rch": arch, "scheduler": list(ALLOCATORS), "seed": S},
                {"map": amap, "agents": agents[1] if quick else 128, "controller": "hybrid",
                 **{k: v for k, v in over.items() if k != "scheduler"}})
    else:
        raise ValueError(f"part: unknown {part!r} ({', '.join(PARTS)})")
    return out


def training_plan(quick: bool = False, seeds: int | None = None, steps: int | None = None,
                  iterations: int | None = None) -> dict:
    """The training part (the paper's "TNCT during cloud training on a 64×64 random map"): the
    cloud residual trained from Δl = 0 twice, with and without EEM + belief (``cdc train cloud``,
    fixed iterations and no wall budget, so a rerun is bit-identical), each evaluated every
    ``eval_every`` iterations on the same seeds; and ``local-gru`` / ``local-gru-noil`` on those
    seeds as the local-only and no-imitation lines (a sweep). Returns ``{"runs": {name:
    CloudConfig fields}, "baselines": sweep}``."""
    n_seeds = seeds if seeds is not None else (2 if quick else PAPER_SEEDS)
    eval_seeds = tuple(range(100, 100 + n_seeds))
    if quick:
        m, n = QUICK_MAPS[0], 8
        common = dict(maps=(m,), agents=(8,), rch=(0.5, 1.0), steps=steps or 32, rollout=16, iterations=4,
                      eval_every=2, eem_rollouts=4, eem_horizon=3, minibatch=128)
    else:
        m, n = "random-64-64-20", 256
        common = dict(maps=(m,), agents=(64, 128), steps=steps or PAPER_STEPS, iterations=600, eval_every=60)
    if iterations is not None:
        common["iterations"] = iterations
    common.update(eval_cells=(f"{m}/{n}",), eval_rch=0.5, eval_seeds=eval_seeds, seed=0, wall_budget_s=1e9)
    runs = {name: dict(common, eem=eem) for name, eem in TRAIN_RUNS.items()}
    baselines = {"name": "reproduce/training/baselines",
                 "grid": {"controller": ["local-gru", "local-gru-noil"], "seed": list(eval_seeds)},
                 "base": {"map": m, "agents": n, "steps": common["steps"], "rch": 0.0}}
    return {"runs": runs, "baselines": baselines}


# ---------------------------------------------------------------------- cdc bench hybrid
HYBRID_PARTS = ("grid", "ablation", "allocator", "timing")
HYBRID_AGENTS = PAPER_AGENTS[1:]
GATE_RCH = tuple(r for r in PAPER_RCH if r > 0)
TIMING_MAPS = ("random-32-32-20", "random-64-64-20")
# what a cell's result depends on (odrm-astar's: also its budget)
CELL_FIELDS = ("controller", "map", "agents", "rch", "seed", "steps", "c_dl", "tau_ms", "odrm_budget", "odrm_expansions")
# odrm-astar's TNCT cells: the expansion budget, given explicitly so a stored cell says which it ran under
ODRM_GRID_BUDGET = {"odrm_budget": "expansions", "odrm_expansions": DEFAULT_EXPANSIONS}


def binding_c_dl(share: float, agents: int, rch: float) -> int:
    """A DL budget that binds: ``C_DL = max(1, round(share · K_o))`` RBs (the allocator and ablation parts)."""
    from services.radio.config import RadioConfig

    return max(1, int(round(share * RadioConfig().budgets(agents, rch)[0])))


def _cell_jobs(parts, cell: dict, rch, dl_share, allocator_agents, ablation_dl_share) -> list[dict]:
    n = cell["agents"]
    out = []
    if "grid" in parts:
        out.append(dict(cell, part="grid", controller="local-gru", rch=0.0))
        for r in rch:
            out.append(dict(cell, part="grid", controller="hybrid", rch=r))
            if r > 0:
                out.append(dict(cell, part="grid", controller="odrm-astar", rch=r, **ODRM_GRID_BUDGET))
                out.append(dict(cell, part="grid", controller="pibt", rch=r))
    if "ablation" in parts:
        abl = {} if ablation_dl_share is None else {"c_dl": binding_c_dl(ablation_dl_share, n, 0.5)}
        out.append(dict(cell, part="grid", controller="hybrid-noeem", rch=0.5, **abl))
        out.append(dict(cell, part="grid", controller="hybrid", rch=0.5, **abl))
    if "allocator" in parts and n in allocator_agents:
        for r in (0.25, 0.5):
            c_dl = binding_c_dl(dl_share, n, r)
            out += [dict(cell, part="allocator", controller=c, rch=r, c_dl=c_dl) for c in ("hybrid", "hybrid-snr")]
    return out


def hybrid_jobs(parts, maps, agents, rch, seeds, steps, maps_dir, dl_share, timing_tau_ms, timing_steps=32,
                allocator_agents=(64, 128), channel="fbl", ablation_dl_share=None) -> list[dict]:
    """``cdc bench hybrid``'s episodes, one dict per (part, controller, cell, seed), duplicates
    dropped (the ablation's hybrid cells are the grid's)."""
    base = dict(steps=steps, maps_dir=maps_dir)
    if channel != "fbl":
        base["channel"] = channel
    out = []
    for m in maps:
        for n in agents:
            for s in seeds:
                out += _cell_jobs(parts, dict(base, map=m, agents=n, seed=s), rch, dl_share, allocator_agents,
                                  ablation_dl_share)
    if "timing" in parts:
        for m in TIMING_MAPS:
            for s in seeds:  # hybrid: every seed, full episodes (the grid's, when it runs them too)
                out.append(dict(base, map=m, agents=256, seed=s, rch=1.0, part="timing", controller="hybrid"))
            for s in seeds[:3]:
                out.append(dict(base, map=m, agents=256, seed=s, rch=1.0, part="timing", steps=timing_steps,
                                controller="odrm-astar", odrm_budget="wall", tau_ms=float(timing_tau_ms)))
    seen, uniq = set(), []
    for j in out:
        k = json.dumps({x: j.get(x) for x in CELL_FIELDS}, sort_keys=True)
        if k not in seen:
            seen.add(k)
            uniq.append(j)
    return uniq
