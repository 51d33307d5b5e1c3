"""``cdc bench pibt`` and ``cdc bench odrm``: the centralized planners' benchmarks.

``bench pibt``: PIBT with every agent connected (an ideal channel at r_ch = 1, deterministic
moves) in three versions on the same instances: ours as ``--controller pibt`` runs it (a tuned
variant: aging-distance priorities, best of 4 randomized samples per step), our plain PIBT (the
paper's lifelong PIBT: elapsed-time priorities, one sample) and the reference Python PIBT of the
PyPI package ``pymapf`` 0.9.0 (``pymapf.algorithms.pibt.pibt_step``, installed by ``make setup``;
missing, it is an error, never a silent skip), and ``odrm-astar`` for TNCT: TNCT, per-step
planning time (mean, p99) and the whole run's planning time with the distance tables included.

``bench odrm``: ``odrm-astar`` versus ``local-astar`` at r_ch = 1 with a perfect channel on the
benchmark maps (TNCT mean and 95 % confidence interval over seeds), and the per-step time of
``odrm-astar`` versus r_ch and map size (the paper's runtime-scaling figure, written as a PNG).

Every episode, the reference's included, runs through the product's batch runner
(``services.runner.batch.BatchRun``) and its cloud link (``services.runner.link.CloudLink``) with
``--channel ideal``: the planner under test is the cloud controller behind the link.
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
    from services.mapf.maps import shared_maps_dir

    shared = shared_maps_dir()
    return str(shared) if shared else None


def episode(map_spec: str, agents: int, seed: int, controller: str, rch: float = 1.0, eps=(0.05, 0.05, 0.0),
            steps: int = 128, tau_ms: float = 20.0, maps_dir: str | None = None, cloud=None,
            own_cloud_tables: bool = False, all_connected: bool = False) -> dict:
    """One episode through the batch runner with an ideal channel (``--channel ideal``).

    ``cloud``: the cloud controller to put behind the link (default: the registry's for
    ``controller``); ``own_cloud_tables``: the cloud builds its own distance fields (they are its
    cost, as in service mode); ``all_connected``: fail unless every agent's UL-DL exchange succeeds
    at every step (what "every agent connected" claims)."""
    from services.runner.batch import BatchRun
    from services.runner.config import RunConfig

    cfg = RunConfig(map=map_spec, agents=agents, steps=steps, seed=seed, controller=controller, rch=rch,
                    channel="ideal", eps_stay=eps[0], eps_side=eps[1], eps_back=eps[2], tau_ms=tau_ms,
                    maps_dir=_maps_dir(maps_dir))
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


# ---------------------------------------------------------------------- statistics
def mean_ci95(x) -> tuple[float, float]:
    """Mean and half-width of the 95 % Student-t confidence interval."""
    x = np.asarray(x, np.float64)
    if len(x) < 2:
        return float(x.mean()) if len(x) else float("nan"), float("nan")
    from scipy import stats

    h = stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x))
    return float(x.mean()), float(h)


def paired_diff(a, b) -> dict:
    """Per-seed difference a - b: mean with its 95 % t-interval and the seeds won, tied, lost."""
    d = np.asarray(a, float) - np.asarray(b, float)
    m, h = mean_ci95(d)
    return {"mean": m, "ci95": h, "won": int((d > 0).sum()), "tied": int((d == 0).sum()),
            "lost": int((d < 0).sum()), "seeds": len(d)}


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
               progress: bool = False, repeats: int = 3) -> dict:
    from cloud_server.pibt_controller import PibtController

    make_ref = None
    if reference:
        from services.bench.pymapf_ref import PymapfPibt, load_pymapf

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
            od = episode(map_spec, agents, s, "odrm-astar", 1.0, (0.0, 0.0, 0.0), steps, tau_ms, maps_dir)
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


def _print_pibt(res: dict) -> None:
    a = res["summary"]
    print(f"bench pibt  map {a['map']}  N {a['agents']}  steps {a['steps']}  seeds {a['seeds']}  "
          f"(all connected, ideal channel, deterministic moves; per-step minimum over {a['repeats']} repeats)")
    print(f"  every planner runs through {res['runner']}")
    hdr = f"  {'':10s} {'TNCT':>8s} {'plan ms mean':>13s} {'plan ms p99':>12s} {'run s (tables incl.)':>21s}"
    print(hdr)
    print(f"  {'ours':10s} {a['tnct']:8.1f} {a['plan_ms_mean']:13.3f} {a['plan_ms_p99']:12.3f} {a['run_plan_s']:21.3f}"
          f"   (tuned variant, as --controller pibt: aging-distance priority, best of 4 samples)")
    print(f"  {'ours plain':10s} {a['plain_tnct']:8.1f} {a['plain_plan_ms_mean']:13.3f} {a['plain_plan_ms_p99']:12.3f} "
          f"{a['plain_run_plan_s']:21.3f}   (elapsed priority, 1 sample: the paper's lifelong PIBT)")
    if "ref_tnct" in a:
        print(f"  {'pymapf':10s} {a['ref_tnct']:8.1f} {a['ref_plan_ms_mean']:13.3f} {a['ref_plan_ms_p99']:12.3f} "
              f"{a['ref_run_s']:21.3f}   (pymapf 0.9.0 pibt_step; tables {a['ref_tables_s']:.3f} s)")
    else:
        print(f"  pymapf     {res['reference']}")
    if "odrm_tnct" in a:
        print(f"  {'odrm-astar':10s} {a['odrm_tnct']:8.1f}")
    print("  checks: " + "  ".join(f"{k} {'ok' if v else 'FAIL'}" for k, v in res["checks"].items()))


def cmd_bench_pibt(args: argparse.Namespace) -> int:
    from services.bench.pymapf_ref import ReferenceMissing

    try:
        res = bench_pibt(args.map, args.agents, args.seeds, args.steps, args.maps_dir, not args.no_reference,
                         not args.no_odrm, args.tau_ms, progress=args.verbose, repeats=args.repeats)
    except ReferenceMissing as e:
        print(f"cdc: error: {e}", file=sys.stderr)
        return 2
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
           "link": "services.runner.link (ideal channel)"}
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
    p.add_argument("--no-reference", action="store_true",
                   help="do not run pymapf (without this flag a missing pymapf is an error)")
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
