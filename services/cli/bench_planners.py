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
    if cloud is not None:  # its own distance fields, as in service mode: its tables are its cost
        from services.mapf.heuristics import DistanceCache

        cloud.reset(grid, agents, DistanceCache(grid), seed)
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


# ---------------------------------------------------------------------- bench pibt
def _warm_numba(controller: str) -> None:
    """Compile (or load from the numba cache) the kernels once, outside every timing."""
    ideal_episode("gen:empty:8x8", 4, 0, controller, eps=(0.0, 0.0, 0.0), steps=2)


def pymapf_episode(map_spec: str, agents: int, seed: int, steps: int = 128, maps_dir: str | None = None) -> dict:
    """The same lifelong instance driven by pymapf's reference PIBT (``pibt_step``), deterministic moves.

    Priorities as in pymapf's own PIBT solver (steps away from the goal plus a fixed per-agent
    offset; reset when the goal is reached); distance tables with pymapf's ``distance_table`` (one
    per new goal, timed apart from planning).
    """
    import random

    from pymapf.algorithms.pibt import pibt_step
    from pymapf.algorithms.search import distance_table
    from pymapf.core.grid import GridMap

    from services.mapf.env import EnvConfig, LifelongEnv
    from services.mapf.maps import resolve_map

    grid = resolve_map(map_spec, _maps_dir(maps_dir))
    env = LifelongEnv(grid, EnvConfig(agents=agents, steps=steps, seed=seed, eps=(0.0, 0.0, 0.0)))
    gm = GridMap(grid.obstacles.astype(int).tolist())
    w = grid.width
    names = [f"a{i}" for i in range(agents)]
    base = {nm: i / (agents + 1) for i, nm in enumerate(names)}
    prio = dict(base)
    tables: dict = {}
    goals_rc: dict = {}
    rng = random.Random(seed)
    tables_s = 0.0
    plan_s = []
    failures = 0

    def distance(name, cell):
        return tables[name].get(cell, float("inf"))

    while not env.done:
        pos = env.pos
        t0 = time.perf_counter()
        for i, nm in enumerate(names):
            g = (int(env.goals[i]) // w, int(env.goals[i]) % w)
            if goals_rc.get(nm) != g:
                goals_rc[nm] = g
                tables[nm] = distance_table(gm, g)
                prio[nm] = base[nm]
        tables_s += time.perf_counter() - t0
        positions = {nm: (int(pos[i]) // w, int(pos[i]) % w) for i, nm in enumerate(names)}
        t0 = time.perf_counter()
        nxt = pibt_step(gm, names, positions, goals_rc, prio, distance, rng=rng)
        plan_s.append(time.perf_counter() - t0)
        actions = np.zeros(agents, np.int64)
        if nxt is None:
            failures += 1
        else:
            cells = np.array([nxt[nm][0] * w + nxt[nm][1] for nm in names], np.int64)
            hit = grid.neighbors[pos] == cells[:, None]
            actions = np.argmax(hit, axis=1).astype(np.int64)
        env.step(actions)
        for nm in names:
            prio[nm] += 1  # goals reached are reset above, when the new goal is seen
    return {"tnct": int(env.episode.completed), "plan_s": plan_s, "tables_s": tables_s, "failures": failures,
            "events": dict(env.episode.event_counts)}


def bench_pibt(map_spec: str = "random-64-64-20", agents: int = 256, seeds: int = 5, steps: int = 128,
               maps_dir: str | None = None, reference: bool = True, odrm: bool = True, tau_ms: float = 20.0,
               progress: bool = False, repeats: int = 3) -> dict:
    from services.mapf.pibt import Pibt  # noqa: F401  (import errors surface before any timing)

    _warm_numba("pibt")
    have_ref = False
    ref_reason = "reference not run (--no-reference)"
    if reference:
        try:
            import pymapf.algorithms.pibt  # noqa: F401

            have_ref = True
        except ModuleNotFoundError:
            ref_reason = ("reference skipped: the PyPI package pymapf is not installed "
                          "(pip install --no-deps pymapf; it is not a dependency of the product)")
    rows = []
    for s in range(seeds):
        from cloud_server.pibt_controller import PibtController

        # Deterministic: every repeat makes the same decisions; the per-step minimum over repeats
        # rejects interference from other processes on a shared machine (timeit's rule).
        whole, plan, tnct_r = [], [], []
        for _ in range(repeats):
            cloud = PibtController()
            ours = ideal_episode(map_spec, agents, s, "pibt", 1.0, (0.0, 0.0, 0.0), steps, tau_ms, maps_dir,
                                 cloud=cloud)
            w = np.asarray(cloud.plan_s) * 1e3
            whole.append(w)
            plan.append(w - np.asarray(cloud.tables_step_s) * 1e3)  # planning alone, as pibt_step is timed
            tnct_r.append(ours["tnct"])
        assert len(set(tnct_r)) == 1, "PIBT episodes must be deterministic for a seed"
        whole = np.min(whole, axis=0)
        ps = np.min(plan, axis=0)
        row = {"seed": s, "tnct": ours["tnct"], "plan_ms_mean": float(ps.mean()),
               "plan_ms_p99": float(np.percentile(ps, 99)), "run_plan_s": float(whole.sum() / 1e3),
               "tables_s": float(cloud.core.tables_s),
               "conflicts": int(ours["events"]["vertex"] + ours["events"]["edge"])}
        plain = PibtController(priority="elapsed", samples=1)  # the paper's lifelong PIBT, for comparison
        pe = ideal_episode(map_spec, agents, s, "pibt", 1.0, (0.0, 0.0, 0.0), steps, tau_ms, maps_dir, cloud=plain)
        row["plain_tnct"] = pe["tnct"]
        if have_ref:
            rps, rtab = [], []
            for _ in range(repeats):
                ref = pymapf_episode(map_spec, agents, s, steps, maps_dir)
                rps.append(np.asarray(ref["plan_s"]) * 1e3)
                rtab.append(ref["tables_s"])
            rp = np.min(rps, axis=0)
            row.update(ref_tnct=ref["tnct"], ref_plan_ms_mean=float(rp.mean()),
                       ref_plan_ms_p99=float(np.percentile(rp, 99)), ref_tables_s=float(min(rtab)),
                       ref_run_s=float(rp.sum() / 1e3 + min(rtab)), ref_failures=ref["failures"])
        if odrm:
            od = episode(map_spec, agents, s, "odrm-astar", 1.0, (0.0, 0.0, 0.0), steps, tau_ms, maps_dir)
            row["odrm_tnct"] = od["tnct"]
        rows.append(row)
        if progress:
            print(json.dumps(row), file=sys.stderr)
    agg = {"map": map_spec, "agents": agents, "seeds": seeds, "steps": steps, "repeats": repeats,
           "tnct": float(np.mean([r["tnct"] for r in rows])),
           "plan_ms_mean": float(np.mean([r["plan_ms_mean"] for r in rows])),
           "plan_ms_p99": float(np.max([r["plan_ms_p99"] for r in rows])),
           "run_plan_s": float(np.max([r["run_plan_s"] for r in rows])),
           "plain_tnct": float(np.mean([r["plain_tnct"] for r in rows]))}
    checks = {"plan_ms_mean<=1.0": agg["plan_ms_mean"] <= 1.0, "plan_ms_p99<=2.5": agg["plan_ms_p99"] <= 2.5,
              "run<=0.5s": agg["run_plan_s"] <= 0.5}
    if have_ref:
        agg["ref_tnct"] = float(np.mean([r["ref_tnct"] for r in rows]))
        agg["ref_plan_ms_mean"] = float(np.mean([r["ref_plan_ms_mean"] for r in rows]))
        agg["ref_plan_ms_p99"] = float(np.max([r["ref_plan_ms_p99"] for r in rows]))
        agg["ref_run_s"] = float(np.mean([r["ref_run_s"] for r in rows]))
        agg["ref_tables_s"] = float(np.mean([r["ref_tables_s"] for r in rows]))
        checks["tnct_within_5pct_of_ref"] = abs(agg["tnct"] - agg["ref_tnct"]) <= 0.05 * agg["ref_tnct"]
    if odrm:
        agg["odrm_tnct"] = float(np.mean([r["odrm_tnct"] for r in rows]))
        checks["tnct>=odrm"] = agg["tnct"] >= agg["odrm_tnct"]
    return {"rows": rows, "summary": agg, "checks": checks, "reference": "pymapf.algorithms.pibt.pibt_step"
            if have_ref else ref_reason}


def _print_pibt(res: dict) -> None:
    a = res["summary"]
    print(f"bench pibt  map {a['map']}  N {a['agents']}  steps {a['steps']}  seeds {a['seeds']}  "
          f"(all connected, ideal channel, deterministic moves; per-step minimum over {a['repeats']} repeats)")
    hdr = f"  {'':10s} {'TNCT':>8s} {'plan ms mean':>13s} {'plan ms p99':>12s} {'run s (tables incl.)':>21s}"
    print(hdr)
    print(f"  {'ours':10s} {a['tnct']:8.1f} {a['plan_ms_mean']:13.3f} {a['plan_ms_p99']:12.3f} {a['run_plan_s']:21.3f}"
          f"   (aging-distance priority, best of 4 samples)")
    print(f"  {'ours plain':10s} {a['plain_tnct']:8.1f}   (elapsed priority, 1 sample: the paper's lifelong PIBT)")
    if "ref_tnct" in a:
        print(f"  {'pymapf':10s} {a['ref_tnct']:8.1f} {a['ref_plan_ms_mean']:13.3f} {a['ref_plan_ms_p99']:12.3f} "
              f"{a['ref_run_s']:21.3f}   (tables {a['ref_tables_s']:.3f} s)")
    else:
        print(f"  {res['reference']}")
    if "odrm_tnct" in a:
        print(f"  {'odrm-astar':10s} {a['odrm_tnct']:8.1f}")
    print("  checks: " + "  ".join(f"{k} {'ok' if v else 'FAIL'}" for k, v in res["checks"].items()))


def cmd_bench_pibt(args: argparse.Namespace) -> int:
    res = bench_pibt(args.map, args.agents, args.seeds, args.steps, args.maps_dir, not args.no_reference,
                     not args.no_odrm, args.tau_ms, progress=args.verbose, repeats=args.repeats)
    if args.json:
        print(json.dumps(res))
    else:
        _print_pibt(res)
    return 0


# ---------------------------------------------------------------------- bench odrm
def bench_odrm(maps=BENCH_MAPS, agents=(64, 128), seeds: int = 10, steps: int = 128, tau_ms: float = 20.0,
               rchs=(0.25, 0.5, 0.75, 1.0), scaling_agents: int = 128, scaling_seeds: int = 2,
               maps_dir: str | None = None, plot: str | None = "odrm_scaling.png", progress: bool = False,
               tnct: bool = True, scaling: bool = True, scaling_taus: tuple = ()) -> dict:
    out = {"tnct": [], "scaling": [], "tau_ms": tau_ms, "steps": steps,
           "link": "services.runner.link (ideal channel)" if _link_available() else "emulated ideal channel"}
    if tnct:
        for mp in maps:
            for n in agents:
                loc, od, ran, to = [], [], [], []
                for s in range(seeds):
                    loc.append(episode(mp, n, s, "local-astar", 1.0, steps=steps, tau_ms=tau_ms,
                                       maps_dir=maps_dir)["tnct"])
                    r = episode(mp, n, s, "odrm-astar", 1.0, steps=steps, tau_ms=tau_ms, maps_dir=maps_dir)
                    od.append(r["tnct"])
                    c = r.get("cloud", {}).get("odrm", {})
                    ran.append(c.get("ran_frac", float("nan")))
                    to.append(c.get("timeouts", 0) / max(c.get("steps", 1), 1))
                lm, lh = mean_ci95(loc)
                om, oh = mean_ci95(od)
                row = {"map": mp, "agents": n, "seeds": seeds, "local_mean": lm, "local_ci95": lh, "odrm_mean": om,
                       "odrm_ci95": oh, "odrm_ran_frac": float(np.nanmean(ran)), "odrm_timeout_frac": float(np.mean(to)),
                       "odrm_better": om > lm, "local": loc, "odrm": od}
                out["tnct"].append(row)
                if progress:
                    print(json.dumps({k: v for k, v in row.items() if k not in ("local", "odrm")}), file=sys.stderr)
    if scaling:
        from services.mapf.maps import resolve_map

        for tau in scaling_taus or (tau_ms,):
            for mp in maps:
                g = resolve_map(mp, _maps_dir(maps_dir))
                for rch in rchs:
                    ms = []
                    planned = []
                    for s in range(scaling_seeds):
                        r = episode(mp, scaling_agents, s, "odrm-astar", rch, steps=steps, tau_ms=tau,
                                    maps_dir=maps_dir)
                        ms.extend(np.asarray(r["plan_s"]) * 1e3)
                        planned.append(r.get("cloud", {}).get("odrm", {}).get("planned_mean", float("nan")))
                    ms = np.asarray(ms) if ms else np.zeros(1)
                    row = {"map": mp, "cells": int(g.num_free), "size": f"{g.height}x{g.width}", "rch": rch,
                           "agents": scaling_agents, "tau_ms": tau, "step_ms_mean": float(ms.mean()),
                           "step_ms_p10": float(np.percentile(ms, 10)), "step_ms_p50": float(np.percentile(ms, 50)),
                           "step_ms_p90": float(np.percentile(ms, 90)), "step_ms_p99": float(np.percentile(ms, 99)),
                           "planned_mean": float(np.nanmean(planned))}
                    out["scaling"].append(row)
                    if progress:
                        print(json.dumps(row), file=sys.stderr)
        if plot:
            out["plot"] = _plot_scaling(out["scaling"], plot)
    return out


def _plot_scaling(rows: list[dict], path: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    taus = list(dict.fromkeys(r["tau_ms"] for r in rows))
    fig, axes = plt.subplots(1, len(taus), figsize=(5.5 * len(taus), 3.9), dpi=130, squeeze=False)
    for ax, tau in zip(axes[0], taus):
        sub = [r for r in rows if r["tau_ms"] == tau]
        for mp in dict.fromkeys(r["map"] for r in sub):
            rr = [r for r in sub if r["map"] == mp]
            x = [r["rch"] for r in rr]
            ax.plot(x, [r["step_ms_p50"] for r in rr], marker="o",
                    label=f"{mp} ({rr[0]['size']}, {rr[0]['cells']} free)")
            ax.fill_between(x, [r["step_ms_p10"] for r in rr], [r["step_ms_p90"] for r in rr], alpha=0.15)
        ax.axhline(tau, color="k", ls="--", lw=0.8, label=f"budget tau = {tau:g} ms")
        ax.set_xlabel("channel ratio r_ch")
        ax.set_ylabel("odrm-astar cloud time per step (ms)")
        n = sub[0]["agents"] if sub else 0
        ax.set_title(f"ODrM*+A* per-step time, N = {n}, tau = {tau:g} ms (median, p10-p90)", fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return str(path)


def _print_odrm(res: dict) -> None:
    print(f"bench odrm  steps {res['steps']}  tau {res['tau_ms']:g} ms  r_ch = 1, {res['link']}")
    if res["tnct"]:
        print(f"  {'map':18s} {'N':>4s} {'local-astar TNCT':>20s} {'odrm-astar TNCT':>20s} {'ran':>5s} {'t/o':>5s}  better")
        for r in res["tnct"]:
            print(f"  {r['map']:18s} {r['agents']:4d} {r['local_mean']:11.1f} ± {r['local_ci95']:5.1f}   "
                  f"{r['odrm_mean']:11.1f} ± {r['odrm_ci95']:5.1f}   {r['odrm_ran_frac']:5.2f} "
                  f"{r['odrm_timeout_frac']:5.2f}  {'yes' if r['odrm_better'] else 'NO'}")
        print("  (mean ± half-width of the 95 % t-interval over seeds; ran / t/o: fraction of steps ODrM* ran /"
              " hit the budget)")
    if res["scaling"]:
        print(f"  per-step time of odrm-astar, N = {res['scaling'][0]['agents']} (|V|: agents ODrM* planned, mean):")
        print(f"  {'map':18s} {'free':>6s} {'tau':>5s} {'r_ch':>5s} {'mean ms':>8s} {'p50':>7s} {'p90':>7s} {'p99':>7s} "
              f"{'|V|':>6s}")
        for r in res["scaling"]:
            print(f"  {r['map']:18s} {r['cells']:6d} {r['tau_ms']:5g} {r['rch']:5.2f} {r['step_ms_mean']:8.2f} "
                  f"{r['step_ms_p50']:7.2f} {r['step_ms_p90']:7.2f} {r['step_ms_p99']:7.2f} {r['planned_mean']:6.1f}")
    if res.get("plot"):
        print(f"  plot {res['plot']}")


def cmd_bench_odrm(args: argparse.Namespace) -> int:
    maps = tuple(args.maps.split(",")) if args.maps else BENCH_MAPS
    agents = tuple(int(x) for x in args.agents.split(","))
    rchs = tuple(float(x) for x in args.rch.split(","))
    if any(not 0.0 <= r <= 1.0 for r in rchs):
        raise ValueError("--rch: every value must be in [0, 1]")
    taus = tuple(float(x) for x in args.scaling_tau_ms.split(",")) if args.scaling_tau_ms else (args.tau_ms,)
    if any(t <= 0 for t in taus):
        raise ValueError("--scaling-tau-ms: every budget must be positive")
    res = bench_odrm(maps, agents, args.seeds, args.steps, args.tau_ms, rchs, args.scaling_agents,
                     args.scaling_seeds, args.maps_dir, None if args.no_plot else args.plot, args.verbose,
                     tnct=not args.no_tnct, scaling=not args.no_scaling, scaling_taus=taus)
    if args.json:
        print(json.dumps(res))
    else:
        _print_odrm(res)
    return 0


def add_bench_planners(bsub) -> None:
    p = bsub.add_parser("pibt", help="compiled PIBT vs pymapf's reference PIBT and odrm-astar (N=256)")
    p.add_argument("--map", default="random-64-64-20")
    p.add_argument("--maps-dir", default=None)
    p.add_argument("--agents", type=int, default=256)
    p.add_argument("--seeds", type=int, default=5, help="instances: seeds 0..S-1")
    p.add_argument("--steps", type=int, default=128)
    p.add_argument("--tau-ms", type=float, default=20.0, help="odrm-astar budget for the TNCT comparison")
    p.add_argument("--repeats", type=int, default=3,
                   help="timed repeats per instance; per-step minimum (rejects interference)")
    p.add_argument("--no-reference", action="store_true", help="skip pymapf")
    p.add_argument("--no-odrm", action="store_true", help="skip the odrm-astar TNCT comparison")
    p.add_argument("--json", action="store_true")
    p.add_argument("--verbose", action="store_true", help="print each seed's row to stderr")
    p.set_defaults(func=cmd_bench_pibt)

    q = bsub.add_parser("odrm", help="odrm-astar vs local-astar TNCT (r_ch=1) and per-step time vs r_ch, map")
    q.add_argument("--maps", default=None, help="comma-separated (default: " + ",".join(BENCH_MAPS) + ")")
    q.add_argument("--maps-dir", default=None)
    q.add_argument("--agents", default="64,128", help="comma-separated N for the TNCT table")
    q.add_argument("--seeds", type=int, default=10)
    q.add_argument("--steps", type=int, default=128)
    q.add_argument("--tau-ms", type=float, default=20.0)
    q.add_argument("--rch", default="0.25,0.5,0.75,1.0", help="comma-separated r_ch for the scaling figure")
    q.add_argument("--scaling-agents", type=int, default=128)
    q.add_argument("--scaling-seeds", type=int, default=2)
    q.add_argument("--scaling-tau-ms", default=None,
                   help="comma-separated budgets for the scaling figure, one panel each (default: --tau-ms)")
    q.add_argument("--plot", default="runs/bench/odrm_scaling.png", help="PNG of the runtime-scaling figure")
    q.add_argument("--no-plot", action="store_true")
    q.add_argument("--no-tnct", action="store_true", help="only the scaling figure")
    q.add_argument("--no-scaling", action="store_true", help="only the TNCT table")
    q.add_argument("--json", action="store_true")
    q.add_argument("--verbose", action="store_true", help="print rows to stderr as they finish")
    q.set_defaults(func=cmd_bench_odrm)
