"""The centralized planners' benchmarks (``cdc bench pibt``, ``cdc bench odrm``).

``bench_pibt``: PIBT with every agent connected (an ideal channel at r_ch = 1, deterministic
moves) in three versions on the same instances: ours as ``--controller pibt`` runs it (a tuned
variant: aging-distance priorities, best of 4 randomized samples per step), our plain PIBT (the
paper's lifelong PIBT: elapsed-time priorities, one sample) and the reference Python PIBT of the
PyPI package ``pymapf`` 0.9.0 (:mod:`services.experiments.pymapf_ref`; missing, it is an error,
never a silent skip), and ``odrm-astar`` for TNCT: TNCT, per-step planning time (mean, p99) and
the whole run's planning time with the distance tables included.

``bench_odrm``: ``odrm-astar`` versus ``local-astar`` at r_ch = 1 with a perfect channel on the
benchmark maps (TNCT mean and 95 % confidence interval over seeds), and the per-step time of
``odrm-astar`` versus r_ch and map size (the paper's runtime-scaling figure,
:func:`services.experiments.figures.odrm_scaling`).

Every episode, the reference's included, runs through the product's batch runner
(``services.runner.batch.BatchRun``) and its cloud link with ``--channel ideal``: the planner under
test is the cloud controller behind the link.

Runner: these are timing benchmarks, not grids, and they run here, one episode at a time in this
process, not through the sweep store: every plan call is timed by wrapping the cloud's ``plan``
(:func:`time_plan_calls`), the per-step minimum over repeated identical episodes rejects
interference, and the planners under test include instances that are no registry controller
(the plain PIBT variant, pymapf's reference), which a stored run config cannot name.
"""
from __future__ import annotations

import json
import sys
import time

import numpy as np

from cloud_server.odrm_astar import DEFAULT_EXPANSIONS
from services.experiments.grids import BENCH_MAPS
from services.experiments.stats import mean_ci95


# ---------------------------------------------------------------------- episodes
def _maps_dir(maps_dir: str | None) -> str | None:
    if maps_dir:
        return maps_dir
    from services.mapf.maps import shared_maps_dir

    shared = shared_maps_dir()
    return str(shared) if shared else None


def episode(map_spec: str, agents: int, seed: int, controller: str, rch: float = 1.0, eps=(0.05, 0.05, 0.0),
            steps: int = 128, tau_ms: float = 20.0, maps_dir: str | None = None, cloud=None,
            own_cloud_tables: bool = False, all_connected: bool = False, odrm_budget: str = "expansions",
            odrm_expansions: int = DEFAULT_EXPANSIONS) -> dict:
    """One episode through the batch runner with an ideal channel (``--channel ideal``).

    ``cloud``: the cloud controller to put behind the link (default: the registry's for
    ``controller``); ``own_cloud_tables``: the cloud builds its own distance fields (they are its
    cost, as in service mode); ``all_connected``: fail unless every agent's UL-DL exchange succeeds
    at every step (what "every agent connected" claims)."""
    from services.runner.batch import BatchRun
    from services.runner.config import RunConfig

    cfg = RunConfig(map=map_spec, agents=agents, steps=steps, seed=seed, controller=controller, rch=rch,
                    channel="ideal", eps_stay=eps[0], eps_side=eps[1], eps_back=eps[2], tau_ms=tau_ms,
                    odrm_budget=odrm_budget, odrm_expansions=odrm_expansions, maps_dir=_maps_dir(maps_dir)).validate()
    run = BatchRun(cfg, cloud=cloud, own_cloud_tables=own_cloud_tables)
    cloud = getattr(run.link, "cloud", None)
    plan_s = time_plan_calls(cloud) if cloud is not None else []  # every plan call's wall time

    def check(rec):
        if not rec.link.connected.all():
            raise RuntimeError(f"step {rec.t}: {int((~rec.link.connected).sum())} agents not connected on the "
                               "ideal channel at r_ch = 1")

    s = run.run(check if all_connected else None)
    out = {"tnct": int(s["tnct"]), "plan_s": plan_s, "wall_s": s["wall_s"], "events": s["events"], "map": s["map"]}
    if cloud is not None and hasattr(cloud, "summary"):
        out["cloud"] = cloud.summary()
    return out


def time_plan_calls(cloud) -> list[float]:
    """Wrap ``cloud.plan`` so every call's wall time (s) is appended to the returned list."""
    times: list[float] = []
    orig = cloud.plan

    def timed(view):
        t0 = time.perf_counter()
        r = orig(view)
        times.append(time.perf_counter() - t0)
        return r

    cloud.plan = timed
    return times


def budget_label(odrm_budget: str, odrm_expansions: int, tau_ms: float) -> str:
    """odrm-astar's budget in words: "2000 expansions" or "20 ms wall"."""
    return f"{odrm_expansions} expansions" if odrm_budget == "expansions" else f"{tau_ms:g} ms wall"


# ---------------------------------------------------------------------- bench pibt
def _warm_numba(controller: str) -> None:
    """Compile (or load from the numba cache) the kernels once, outside every timing."""
    episode("gen:empty:8x8", 4, 0, controller, eps=(0.0, 0.0, 0.0), steps=2)


def _pibt_timed(map_spec, agents, seed, steps, tau_ms, maps_dir, make_cloud, repeats) -> dict:
    """``repeats`` identical episodes of one planner (all connected, deterministic moves) through the
    batch runner; per-step planning time as the per-step minimum over repeats (timeit's rule: it
    rejects interference from other processes on a shared machine)."""
    plan, whole, tables, tnct = [], [], [], []
    for _ in range(repeats):
        cloud = make_cloud()
        ep = episode(map_spec, agents, seed, "pibt", 1.0, (0.0, 0.0, 0.0), steps, tau_ms, maps_dir, cloud=cloud,
                     own_cloud_tables=True, all_connected=True)
        tnct.append(ep["tnct"])
        p = np.asarray(cloud.plan_s) * 1e3
        if hasattr(cloud, "tables_step_s"):  # ours: plan() includes the distance tables of new goals
            plan.append(p - np.asarray(cloud.tables_step_s) * 1e3)
            whole.append(p)
            tables.append(float(cloud.core.tables_s))
        else:  # the reference times pibt_step alone and its tables apart
            plan.append(p)
            whole.append(p)
            tables.append(float(cloud.tables_s))
    if len(set(tnct)) != 1:
        raise RuntimeError(f"{make_cloud}: PIBT episodes must be deterministic for a seed, got TNCT {tnct}")
    ps = np.min(plan, axis=0)
    ws = np.min(whole, axis=0)
    tab = min(tables)
    run_s = float(ws.sum() / 1e3) + (0.0 if hasattr(cloud, "tables_step_s") else tab)
    return {"tnct": tnct[0], "plan_ms_mean": float(ps.mean()), "plan_ms_p99": float(np.percentile(ps, 99)),
            "run_plan_s": run_s, "tables_s": tab, "events": ep["events"], "cloud": cloud}


def bench_pibt(map_spec: str = "random-64-64-20", agents: int = 256, seeds: int = 5, steps: int = 128,
               maps_dir: str | None = None, reference: bool = True, odrm: bool = True, tau_ms: float = 20.0,
               progress: bool = False, repeats: int = 3, odrm_budget: str = "expansions",
               odrm_expansions: int = DEFAULT_EXPANSIONS) -> dict:
    from cloud_server.pibt_controller import PibtController

    make_ref = None
    if reference:
        from services.experiments.pymapf_ref import PymapfPibt, load_pymapf

        load_pymapf()  # ReferenceMissing before any timing
        make_ref = PymapfPibt
    _warm_numba("pibt")
    rows = []
    for s in range(seeds):
        ours = _pibt_timed(map_spec, agents, s, steps, tau_ms, maps_dir, PibtController, repeats)
        row = {"seed": s, "tnct": ours["tnct"], "plan_ms_mean": ours["plan_ms_mean"],
               "plan_ms_p99": ours["plan_ms_p99"], "run_plan_s": ours["run_plan_s"], "tables_s": ours["tables_s"],
               "conflicts": int(ours["events"]["vertex"] + ours["events"]["edge"])}
        # the paper's lifelong PIBT: elapsed-time priorities, one sample
        plain = _pibt_timed(map_spec, agents, s, steps, tau_ms, maps_dir,
                            lambda: PibtController(priority="elapsed", samples=1), repeats)
        row.update(plain_tnct=plain["tnct"], plain_plan_ms_mean=plain["plan_ms_mean"],
                   plain_plan_ms_p99=plain["plan_ms_p99"], plain_run_plan_s=plain["run_plan_s"])
        if make_ref is not None:
            ref = _pibt_timed(map_spec, agents, s, steps, tau_ms, maps_dir, make_ref, repeats)
            row.update(ref_tnct=ref["tnct"], ref_plan_ms_mean=ref["plan_ms_mean"], ref_plan_ms_p99=ref["plan_ms_p99"],
                       ref_tables_s=ref["tables_s"], ref_run_s=ref["run_plan_s"], ref_failures=ref["cloud"].failures)
        if odrm:
            od = episode(map_spec, agents, s, "odrm-astar", 1.0, (0.0, 0.0, 0.0), steps, tau_ms, maps_dir,
                         odrm_budget=odrm_budget, odrm_expansions=odrm_expansions)
            row["odrm_tnct"] = od["tnct"]
        rows.append(row)
        if progress:
            print(json.dumps(row), file=sys.stderr)

    def mean(k):
        return float(np.mean([r[k] for r in rows]))

    def worst(k):
        return float(np.max([r[k] for r in rows]))

    agg = {"map": map_spec, "agents": agents, "seeds": seeds, "steps": steps, "repeats": repeats,
           "tnct": mean("tnct"), "plan_ms_mean": mean("plan_ms_mean"), "plan_ms_p99": worst("plan_ms_p99"),
           "run_plan_s": worst("run_plan_s"), "plain_tnct": mean("plain_tnct"),
           "plain_plan_ms_mean": mean("plain_plan_ms_mean"), "plain_plan_ms_p99": worst("plain_plan_ms_p99"),
           "plain_run_plan_s": worst("plain_run_plan_s")}
    checks = {"plan_ms_mean<=1.0": agg["plan_ms_mean"] <= 1.0, "plan_ms_p99<=2.5": agg["plan_ms_p99"] <= 2.5,
              "run<=0.5s": agg["run_plan_s"] <= 0.5}
    if make_ref is not None:
        agg.update(ref_tnct=mean("ref_tnct"), ref_plan_ms_mean=mean("ref_plan_ms_mean"),
                   ref_plan_ms_p99=worst("ref_plan_ms_p99"), ref_run_s=mean("ref_run_s"),
                   ref_tables_s=mean("ref_tables_s"))
        checks["tnct_within_5pct_of_ref"] = abs(agg["tnct"] - agg["ref_tnct"]) <= 0.05 * agg["ref_tnct"]
        checks["plain_tnct_within_5pct_of_ref"] = abs(agg["plain_tnct"] - agg["ref_tnct"]) <= 0.05 * agg["ref_tnct"]
    if odrm:
        agg["odrm_tnct"] = mean("odrm_tnct")
        checks["tnct>=odrm"] = agg["tnct"] >= agg["odrm_tnct"]
    return {"rows": rows, "summary": agg, "checks": checks,
            "reference": "pymapf.algorithms.pibt.pibt_step" if make_ref is not None else "not run (--no-reference)",
            "runner": "services.runner.batch.BatchRun + services.runner.link.CloudLink, --channel ideal, r_ch 1"}


# ---------------------------------------------------------------------- bench odrm
def bench_odrm(maps=BENCH_MAPS, agents=(64, 128), seeds: int = 10, steps: int = 128, tau_ms: float = 20.0,
               rchs=(0.25, 0.5, 0.75, 1.0), scaling_agents: int = 128, scaling_seeds: int = 2,
               maps_dir: str | None = None, plot: str | None = "odrm_scaling.png", progress: bool = False,
               tnct: bool = True, scaling: bool = True, scaling_taus: tuple = (), odrm_budget: str = "expansions",
               odrm_expansions: int = DEFAULT_EXPANSIONS) -> dict:
    """``odrm_budget`` / ``odrm_expansions`` / ``tau_ms``: odrm-astar's budget (RunConfig's fields);
    ``scaling_taus``: wall-clock budgets for the scaling figure, one panel each (default: one panel
    under the TNCT table's budget)."""
    budget = dict(odrm_budget=odrm_budget, odrm_expansions=odrm_expansions, tau_ms=tau_ms)
    out = {"tnct": [], "scaling": [], "tau_ms": tau_ms, "budget": budget_label(**budget), "steps": steps,
           "link": "services.runner.link (ideal channel)"}
    if tnct:
        for mp in maps:
            for n in agents:
                loc, od, ran, to = [], [], [], []
                for s in range(seeds):
                    loc.append(episode(mp, n, s, "local-astar", 1.0, steps=steps, tau_ms=tau_ms,
                                       maps_dir=maps_dir)["tnct"])
                    r = episode(mp, n, s, "odrm-astar", 1.0, steps=steps, maps_dir=maps_dir, **budget)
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

        panels = [dict(budget, odrm_budget="wall", tau_ms=float(t)) for t in scaling_taus] or [budget]
        for panel in panels:
            for mp in maps:
                g = resolve_map(mp, _maps_dir(maps_dir))
                for rch in rchs:
                    ms = []
                    planned = []
                    for s in range(scaling_seeds):
                        r = episode(mp, scaling_agents, s, "odrm-astar", rch, steps=steps, maps_dir=maps_dir,
                                    **panel)
                        ms.extend(np.asarray(r["plan_s"]) * 1e3)
                        planned.append(r.get("cloud", {}).get("odrm", {}).get("planned_mean", float("nan")))
                    ms = np.asarray(ms) if ms else np.zeros(1)
                    row = {"map": mp, "cells": int(g.num_free), "size": f"{g.height}x{g.width}", "rch": rch,
                           "agents": scaling_agents, "budget": budget_label(**panel),
                           "tau_ms": panel["tau_ms"] if panel["odrm_budget"] == "wall" else None,
                           "step_ms_mean": float(ms.mean()),
                           "step_ms_p10": float(np.percentile(ms, 10)), "step_ms_p50": float(np.percentile(ms, 50)),
                           "step_ms_p90": float(np.percentile(ms, 90)), "step_ms_p99": float(np.percentile(ms, 99)),
                           "planned_mean": float(np.nanmean(planned))}
                    out["scaling"].append(row)
                    if progress:
                        print(json.dumps(row), file=sys.stderr)
        if plot:
            from services.experiments.figures import odrm_scaling

            out["plot"] = odrm_scaling(out["scaling"], plot)
    return out
