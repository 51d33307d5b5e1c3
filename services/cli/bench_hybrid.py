"""``cdc bench hybrid``: the paper's method against its baselines under the same FBL channel.

Every run is a real batch episode (``BatchRun``: 128 steps, stochastic kernel, FBL channel), every
controller on the same seeds 0..S-1, so each claim is tested on per-seed (paired) differences
beside the marginal means with 95 % t-intervals. Parts (each a list of cells):

- ``grid``: ``hybrid``, ``odrm-astar``, ``pibt`` at every r_ch in ``--rch`` (r_ch = 0 only for
  ``hybrid``: there it is ``local-gru`` with a silent link), and ``local-gru`` (no link, once per
  map and N) on every map and N.
- ``ablation``: ``hybrid-noeem`` at r_ch = 0.5 on every map and N (``--ablation-dl-share``: both
  controllers under a binding DL budget ``C_DL = max(1, round(share · K_o))`` instead of the
  default ``C_DL = K_o``; then the ablation's ``hybrid`` episodes are its own, not the grid's).
- ``allocator``: ``hybrid`` (the event-aware score) vs ``hybrid-snr`` (SNR rank) at r_ch ∈
  {0.25, 0.5}, N in ``--allocator-agents`` (default 64, 128), with a DL budget that binds: ``C_DL = max(1, round(dl_share · K_o))`` RBs
  (``--dl-share``, default 0.25; with the default budget C_DL = K_o every UL-delivered agent gets
  its DL, since a hidden-state UL loses ~half its packets, and no allocator could differ).
- ``timing``: the cloud's compute per step (the wall time of ``plan``, context build included),
  at N = 256, r_ch = 1, on random-32-32-20 and random-64-64-20: ``hybrid`` over every seed's full
  episode (the grid's episodes when the grid runs them), ``odrm-astar`` over 3 seeds of
  ``--timing-steps`` (default 32) steps
  with its budget ``--timing-tau-ms`` (default 1000 ms: the 20 ms default caps ODrM*'s time by
  construction and would hide how it grows with the map).

``--channel ideal`` runs every episode on the lossless channel (no FBL loss on UL or DL, the same
grants): with ``--only hybrid`` it bounds what any smaller UL could give the hybrid (a smaller UL
can at best lose nothing). The report's header names the channel.

Finished cells are cached in ``--cache`` (JSON lines keyed by controller, cell, seed and the
cloud checkpoint's SHA-256), so a rerun (or an interrupted run) skips them. ``--workers`` runs
episodes in that many processes (torch and BLAS one thread each).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from services.cli.bench_planners import paired_diff

BENCH_MAPS = ("random-32-32-20", "random-64-64-20", "maze-32-32-4", "den312d")
GATE_RCH = (0.25, 0.5, 0.75, 1.0)


def _sha(path: str) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def checkpoints(needed=("hybrid", "hybrid-noeem")) -> dict:
    """The cloud checkpoints the runs use (the shipped ones, or the ``CDC_HYBRID*_WEIGHTS`` files)."""
    from cloud_server.hybrid import WEIGHTS_DIR

    out = {}
    for name, env in (("hybrid", "CDC_HYBRID_WEIGHTS"), ("hybrid-noeem", "CDC_HYBRID_NOEEM_WEIGHTS")):
        p = os.environ.get(env) or str(WEIGHTS_DIR / f"{name}.npz")
        if not os.path.isfile(p):
            if name in needed or (name == "hybrid" and "hybrid-snr" in needed):
                raise FileNotFoundError(f"{name}: cloud checkpoint {p} not found (cdc train cloud makes one)")
            continue
        out[name] = p
    if "hybrid" in out:
        out["hybrid-snr"] = out["hybrid"]
    return out


def episode(job: dict) -> dict:
    """One batch episode; the cloud's plan calls are timed."""
    import torch  # noqa: F401  (loaded first, so one_thread limits its pool too)

    from services.runner.threads import one_thread

    one_thread()
    from services.runner.batch import BatchRun
    from services.runner.config import RunConfig

    radio = {"c_dl": job["c_dl"]} if job.get("c_dl") else {}
    cfg = RunConfig(map=job["map"], agents=job["agents"], steps=job["steps"], seed=job["seed"],
                    controller=job["controller"], rch=job["rch"], maps_dir=job["maps_dir"], radio=radio,
                    tau_ms=job.get("tau_ms", 20.0), channel=job.get("channel", "fbl"))
    run = BatchRun(cfg)
    from services.cli.bench_planners import time_plan_calls

    times = time_plan_calls(run.link.cloud) if run.link is not None else []
    t0 = time.perf_counter()
    s = run.run()
    res = {"tnct": int(s["tnct"]), "wall_s": round(time.perf_counter() - t0, 3)}
    if times:
        ms = np.asarray(times) * 1e3
        res["cloud_ms_p50"] = round(float(np.median(ms)), 3)
        res["cloud_ms_mean"] = round(float(ms.mean()), 3)
        res["cloud_ms_p99"] = round(float(np.percentile(ms, 99)), 3)
    pk = s.get("packets", {})
    for link in ("ul", "dl"):
        if link in pk:
            res[f"{link}_bits_per_packet"] = pk[link]["bits_per_packet"]
            res[f"{link}_fbl_loss"] = pk[link]["fbl_loss"]
            res[f"{link}_delivered"] = pk[link]["delivered"]
    return res


def _key(job: dict, ckpt: dict) -> str:
    k = {x: job.get(x) for x in ("controller", "map", "agents", "rch", "seed", "steps", "c_dl", "tau_ms")}
    k["weights"] = _sha(ckpt[job["controller"]]) if job["controller"] in ckpt else None
    if job.get("channel", "fbl") != "fbl":  # FBL keys stay as they were, so existing caches still hit
        k["channel"] = job["channel"]
    return json.dumps(k, sort_keys=True)


def binding_c_dl(share: float, agents: int, rch: float) -> int:
    """A DL budget that binds: ``C_DL = max(1, round(share · K_o))`` RBs (the allocator and ablation parts)."""
    from services.radio.config import RadioConfig

    return max(1, int(round(share * RadioConfig().budgets(agents, rch)[0])))


def jobs_for(parts, maps, agents, rch, seeds, steps, maps_dir, dl_share, timing_tau_ms, timing_steps=32,
             allocator_agents=(64, 128), channel="fbl", ablation_dl_share=None) -> list[dict]:
    base = dict(steps=steps, maps_dir=maps_dir)
    if channel != "fbl":
        base["channel"] = channel
    out = []
    for m in maps:
        for n in agents:
            for s in seeds:
                cell = dict(base, map=m, agents=n, seed=s)
                if "grid" in parts:
                    out.append(dict(cell, part="grid", controller="local-gru", rch=0.0))
                    for r in rch:
                        out.append(dict(cell, part="grid", controller="hybrid", rch=r))
                        if r > 0:
                            out.append(dict(cell, part="grid", controller="odrm-astar", rch=r))
                            out.append(dict(cell, part="grid", controller="pibt", rch=r))
                if "ablation" in parts:
                    abl = {}
                    if ablation_dl_share is not None:
                        abl["c_dl"] = binding_c_dl(ablation_dl_share, n, 0.5)
                    out.append(dict(cell, part="grid", controller="hybrid-noeem", rch=0.5, **abl))
                    out.append(dict(cell, part="grid", controller="hybrid", rch=0.5, **abl))
                if "allocator" in parts and n in allocator_agents:
                    for r in (0.25, 0.5):
                        c_dl = binding_c_dl(dl_share, n, r)
                        for c in ("hybrid", "hybrid-snr"):
                            out.append(dict(cell, part="allocator", controller=c, rch=r, c_dl=c_dl))
    if "timing" in parts:
        for m in ("random-32-32-20", "random-64-64-20"):
            for s in seeds:  # hybrid: every seed, full episodes (the grid's, when it runs them too)
                out.append(dict(base, map=m, agents=256, seed=s, rch=1.0, part="timing", controller="hybrid"))
            for s in seeds[:3]:
                out.append(dict(base, map=m, agents=256, seed=s, rch=1.0, part="timing", steps=timing_steps,
                                controller="odrm-astar", tau_ms=float(timing_tau_ms)))
    seen, uniq = set(), []
    for j in out:  # the ablation's hybrid cells are the grid's
        k = json.dumps({x: j.get(x) for x in ("controller", "map", "agents", "rch", "seed", "c_dl", "tau_ms",
                                              "steps")}, sort_keys=True)
        if k not in seen:
            seen.add(k)
            uniq.append(j)
    return uniq


def run_jobs(jobs: list[dict], cache: Path, workers: int, ckpt: dict, verbose: bool) -> dict[str, dict]:
    done: dict[str, dict] = {}
    if cache.exists():
        for line in cache.read_text().splitlines():
            try:
                row = json.loads(line)
                done[row["key"]] = row["result"]
            except (json.JSONDecodeError, KeyError):
                continue  # a line cut by a crash: that cell runs again
    todo = [j for j in jobs if _key(j, ckpt) not in done]
    if verbose:
        print(f"{len(jobs)} episodes, {len(jobs) - len(todo)} cached, {len(todo)} to run", file=sys.stderr)
    cache.parent.mkdir(parents=True, exist_ok=True)
    os.environ.update({env: ckpt[name] for name, env in (("hybrid", "CDC_HYBRID_WEIGHTS"),
                                                         ("hybrid-noeem", "CDC_HYBRID_NOEEM_WEIGHTS")) if name in ckpt})
    with open(cache, "a") as f:
        if workers <= 1:
            results = map(episode, todo)
            pool = None
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"))
            results = pool.map(episode, todo)
        t0 = time.perf_counter()
        try:
            for k, (job, res) in enumerate(zip(todo, results)):
                key = _key(job, ckpt)
                done[key] = res
                f.write(json.dumps({"key": key, "result": res}) + "\n")
                f.flush()
                if verbose and (k + 1) % 20 == 0:
                    print(f"  {k + 1}/{len(todo)} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        finally:
            if pool is not None:
                pool.shutdown(cancel_futures=True)
    return {_key(j, ckpt): done[_key(j, ckpt)] for j in jobs}


def _stats(vals) -> dict:
    from services.cli.bench_planners import mean_ci95

    m, h = mean_ci95(vals)
    return {"mean": m, "ci95": h, "per_seed": [int(v) for v in vals]}


def _holds(p: dict, strict: bool = False) -> bool:
    """A paired claim "a ≥ b" holds when the mean difference is ≥ 0, or its interval reaches 0
    (not distinguishable from equal); "a > b" (``strict``) needs the whole interval above 0."""
    if strict:
        return p["mean"] - p["ci95"] > 0
    return p["mean"] >= 0 or p["mean"] + p["ci95"] >= 0


def report(jobs: list[dict], results: dict, ckpt: dict, seeds) -> dict:
    by: dict[tuple, dict[int, dict]] = {}
    for j in jobs:
        k = (j["part"], j["controller"], j["map"], j["agents"], j["rch"], j.get("c_dl"), j.get("tau_ms"))
        by.setdefault(k, {})[j["seed"]] = results[_key(j, ckpt)]
    cells = sorted({(j["map"], j["agents"]) for j in jobs if j["part"] != "timing"},
                   key=lambda c: (BENCH_MAPS.index(c[0]) if c[0] in BENCH_MAPS else 99, c[1]))

    def tn(part, c, m, n, r, c_dl=None, tau=None):
        d = by.get((part, c, m, n, r, c_dl, tau))
        return None if d is None else [d[s]["tnct"] for s in seeds if s in d]

    out = {"steps": jobs[0]["steps"] if jobs else None, "channel": jobs[0].get("channel", "fbl") if jobs else "fbl",
           "seeds": list(seeds), "weights": {k: {"path": v, "sha256_16": _sha(v)} for k, v in ckpt.items()},
           "grid": [], "ablation": [], "allocator": [], "timing": {}, "verdicts": {}}
    rchs = sorted({j["rch"] for j in jobs if j["part"] == "grid" and j["controller"] == "hybrid"})
    for m, n in cells:
        local = tn("grid", "local-gru", m, n, 0.0)
        for r in rchs:
            h = tn("grid", "hybrid", m, n, r)
            if h is None:
                continue
            row = {"map": m, "agents": n, "rch": r, "hybrid": _stats(h)}
            if local:
                row["local-gru"] = _stats(local)
                row["vs_local"] = paired_diff(h, local)
            for c in ("odrm-astar", "pibt"):
                v = tn("grid", c, m, n, r)
                if v:
                    row[c] = _stats(v)
                    row[f"vs_{c}"] = paired_diff(h, v)
            out["grid"].append(row)
        abl_c_dl = next((j.get("c_dl") for j in jobs if j["controller"] == "hybrid-noeem" and j["map"] == m
                         and j["agents"] == n), None)
        ne = tn("grid", "hybrid-noeem", m, n, 0.5, abl_c_dl)
        h5 = tn("grid", "hybrid", m, n, 0.5, abl_c_dl)
        if ne and h5:
            out["ablation"].append({"map": m, "agents": n, "rch": 0.5, "c_dl": abl_c_dl, "hybrid": _stats(h5),
                                    "hybrid-noeem": _stats(ne), "vs_noeem": paired_diff(h5, ne)})
        for j in {(x["rch"], x.get("c_dl")) for x in jobs if x["part"] == "allocator" and x["map"] == m
                  and x["agents"] == n}:
            a = tn("allocator", "hybrid", m, n, j[0], j[1])
            b = tn("allocator", "hybrid-snr", m, n, j[0], j[1])
            if a and b:
                out["allocator"].append({"map": m, "agents": n, "rch": j[0], "c_dl": j[1], "score": _stats(a),
                                         "snr": _stats(b), "vs_snr": paired_diff(a, b)})
    out["allocator"].sort(key=lambda r: (r["map"], r["agents"], r["rch"]))
    for c in ("hybrid", "odrm-astar"):
        for m in ("random-32-32-20", "random-64-64-20"):
            tau = None if c == "hybrid" else max((j.get("tau_ms") or 0.0 for j in jobs if j["part"] == "timing"),
                                                   default=None)
            d = [v for k, vv in by.items() if k[1:] == (c, m, 256, 1.0, None, tau) for v in vv.values()
                 if "cloud_ms_p50" in v]
            if d:
                out["timing"][f"{c}/{m}"] = {"cloud_ms_p50": float(np.median([x["cloud_ms_p50"] for x in d])),
                                             "cloud_ms_mean": float(np.mean([x["cloud_ms_mean"] for x in d])),
                                             "cloud_ms_p99": float(np.median([x["cloud_ms_p99"] for x in d])),
                                             "episodes": len(d)}
    g = out["grid"]
    v = out["verdicts"]
    if g:
        gate = [r for r in g if r["rch"] in GATE_RCH and "vs_odrm-astar" in r]
        v["hybrid >= odrm-astar (every map, N, r_ch > 0)"] = \
            f"{sum(_holds(r['vs_odrm-astar']) for r in gate)}/{len(gate)} cells"
        loc = [r for r in g if "vs_local" in r]
        v["hybrid >= local-gru (every r_ch incl. 0)"] = f"{sum(_holds(r['vs_local']) for r in loc)}/{len(loc)} cells"
    if out["ablation"]:
        a = out["ablation"]
        v["hybrid > hybrid-noeem at r_ch 0.5 (interval above 0)"] = \
            f"{sum(_holds(r['vs_noeem'], True) for r in a)}/{len(a)} cells; mean difference above 0 in " \
            f"{sum(r['vs_noeem']['mean'] > 0 for r in a)}/{len(a)}"
    if out["allocator"]:
        a = out["allocator"]
        v["score > snr DL allocation at r_ch 0.25, 0.5 (interval above 0)"] = \
            f"{sum(_holds(r['vs_snr'], True) for r in a)}/{len(a)} cells; mean difference above 0 in " \
            f"{sum(r['vs_snr']['mean'] > 0 for r in a)}/{len(a)}"
    t = out["timing"]
    if "hybrid/random-64-64-20" in t:
        h64 = t["hybrid/random-64-64-20"]["cloud_ms_p50"]
        v["hybrid cloud compute N=256 <= 20 ms (p50, random-64-64-20)"] = f"{h64:.1f} ms"
        if "hybrid/random-32-32-20" in t:
            v["hybrid 64x64 / 32x32 per-step time <= 1.2"] = f"{h64 / t['hybrid/random-32-32-20']['cloud_ms_p50']:.2f}"
        if "odrm-astar/random-64-64-20" in t:
            o = t["odrm-astar/random-64-64-20"]["cloud_ms_p50"]
            v["hybrid <= 1/10 of odrm-astar per step (random-64-64-20, N=256)"] = f"ratio {h64 / max(o, 1e-9):.2f}"
    return out


def _fmt(s: dict | None) -> str:
    return "–" if not s else f"{s['mean']:.1f} ± {s['ci95']:.1f}"


def _fmt_p(p: dict | None) -> str:
    return "–" if not p else f"{p['mean']:+.1f} ± {p['ci95']:.1f} ({p['won']}/{p['seeds']})"


def print_tables(out: dict) -> None:
    chan = "FBL channel" if out.get("channel", "fbl") == "fbl" else f"{out['channel']} channel (no packet loss)"
    print(f"TNCT, {out.get('steps', 128)} steps, {chan}, stochastic kernel; mean ± 95 % t-interval; paired = hybrid − other "
          "(mean ± 95 %, seeds hybrid won)")
    print("| map | N | r_ch | hybrid | local-gru | odrm-astar | pibt | hybrid − local-gru | hybrid − odrm-astar | hybrid − pibt |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in out["grid"]:
        print(f"| {r['map']} | {r['agents']} | {r['rch']:g} | {_fmt(r['hybrid'])} | {_fmt(r.get('local-gru'))} | "
              f"{_fmt(r.get('odrm-astar'))} | {_fmt(r.get('pibt'))} | {_fmt_p(r.get('vs_local'))} | "
              f"{_fmt_p(r.get('vs_odrm-astar'))} | {_fmt_p(r.get('vs_pibt'))} |")
    if out["ablation"]:
        print("\nAblation at r_ch = 0.5 (C_DL: K_o unless given)")
        print("| map | N | C_DL | hybrid | hybrid-noeem | hybrid − noeem |")
        print("|---|---|---|---|---|---|")
        for r in out["ablation"]:
            print(f"| {r['map']} | {r['agents']} | {r.get('c_dl') or 'K_o'} | {_fmt(r['hybrid'])} | "
                  f"{_fmt(r['hybrid-noeem'])} | {_fmt_p(r['vs_noeem'])} |")
    if out["allocator"]:
        print("\nDL allocation (C_DL = dl_share · K_o RBs)")
        print("| map | N | r_ch | C_DL | score (hybrid) | SNR rank (hybrid-snr) | score − SNR |")
        print("|---|---|---|---|---|---|---|")
        for r in out["allocator"]:
            print(f"| {r['map']} | {r['agents']} | {r['rch']:g} | {r['c_dl']} | {_fmt(r['score'])} | "
                  f"{_fmt(r['snr'])} | {_fmt_p(r['vs_snr'])} |")
    if out["timing"]:
        print("\nCloud compute per step (plan wall time incl. context), N = 256, r_ch = 1; p50 and mean: medians "
              "over episodes of each episode's own, p99: median of the episodes' p99")
        print("| controller / map | p50 ms | mean ms | p99 ms | episodes |")
        print("|---|---|---|---|---|")
        for k, r in out["timing"].items():
            print(f"| {k} | {r['cloud_ms_p50']:.2f} | {r['cloud_ms_mean']:.2f} | {r['cloud_ms_p99']:.2f} | "
                  f"{r['episodes']} |")
    print("\nVerdicts")
    for k, val in out["verdicts"].items():
        print(f"- {k}: {val}")


def parse_agents_rch(agents_text: str, rch_text: str) -> tuple[tuple[int, ...], tuple[float, ...]]:
    """``--agents`` and ``--rch`` of a grid bench: positive integers and values in [0, 1]."""
    from services.cli import UsageError

    try:
        agents = tuple(int(s) for s in agents_text.split(",") if s)
        rch = tuple(float(s) for s in rch_text.split(",") if s)
    except ValueError:
        raise UsageError("--agents / --rch: comma-separated numbers") from None
    if not agents or min(agents) < 1:
        raise UsageError(f"--agents: positive integers, got {agents_text!r}")
    if not rch or min(rch) < 0 or max(rch) > 1:
        raise UsageError(f"--rch: values in [0, 1], got {rch_text!r}")
    return agents, rch


def cmd_bench_hybrid(args: argparse.Namespace) -> int:
    from services.cli import UsageError
    from services.mapf.maps import resolve_map

    maps = tuple(s for s in args.maps.split(",") if s) if args.maps else BENCH_MAPS
    agents, rch = parse_agents_rch(args.agents, args.rch)
    if args.seeds < 2:
        raise UsageError(f"--seeds: need at least 2 seeds for an interval, got {args.seeds}")
    if not 0 < args.dl_share <= 1:
        raise UsageError(f"--dl-share: in (0, 1], got {args.dl_share}")
    from services.runner.config import CHANNELS

    if args.channel not in CHANNELS:
        raise UsageError(f"--channel: one of {', '.join(CHANNELS)}, got {args.channel!r}")
    if args.ablation_dl_share is not None and not 0 < args.ablation_dl_share <= 1:
        raise UsageError(f"--ablation-dl-share: in (0, 1], got {args.ablation_dl_share}")
    parts = tuple(s for s in args.parts.split(",") if s)
    bad = set(parts) - {"grid", "ablation", "allocator", "timing"}
    if bad or not parts:
        raise UsageError(f"--parts: grid, ablation, allocator, timing; got {args.parts!r}")
    if args.workers < 1:
        raise UsageError(f"--workers: >= 1, got {args.workers}")
    for m in maps:
        resolve_map(m, args.maps_dir)
    if args.first_seed < 0:
        raise UsageError(f"--first-seed: >= 0, got {args.first_seed}")
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    try:
        alloc_n = tuple(int(s) for s in args.allocator_agents.split(",") if s)
    except ValueError:
        raise UsageError(f"--allocator-agents: comma-separated integers, got {args.allocator_agents!r}") from None
    if args.timing_steps < 2:
        raise UsageError(f"--timing-steps: >= 2, got {args.timing_steps}")
    jobs = jobs_for(parts, maps, agents, rch, seeds, args.steps, args.maps_dir, args.dl_share, args.timing_tau_ms,
                    args.timing_steps, alloc_n, args.channel, args.ablation_dl_share)
    if args.only:
        keep = set(s for s in args.only.split(",") if s)
        jobs = [j for j in jobs if j["controller"] in keep]
    try:
        ckpt = checkpoints({j["controller"] for j in jobs})
    except FileNotFoundError as e:
        raise UsageError(str(e)) from None
    results = run_jobs(jobs, Path(args.cache), args.workers, ckpt, args.verbose)
    out = report(jobs, results, ckpt, seeds)
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))
    if args.json:
        print(json.dumps(out))
    else:
        print_tables(out)
    return 0


def add_bench_hybrid(bsub) -> None:
    p = bsub.add_parser("hybrid", help="hybrid vs odrm-astar / local-gru / pibt, its ablation, DL allocators, cloud time")
    p.add_argument("--maps", default=None, help="comma-separated (default: " + ",".join(BENCH_MAPS) + ")")
    p.add_argument("--maps-dir", default=None)
    p.add_argument("--agents", default="64,128,256")
    p.add_argument("--rch", default="0,0.25,0.5,0.75,1")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--first-seed", type=int, default=0, help="seeds first .. first+S-1 (model selection: 100)")
    p.add_argument("--steps", type=int, default=128)
    p.add_argument("--parts", default="grid,ablation,allocator,timing")
    p.add_argument("--dl-share", type=float, default=0.25, help="allocator part: C_DL = round(share * K_o) RBs")
    p.add_argument("--ablation-dl-share", type=float, default=None,
                   help="ablation part: a binding DL budget C_DL = round(share * K_o) RBs (default: C_DL = K_o)")
    p.add_argument("--channel", default="fbl",
                   help="every episode's channel (ideal: no packet loss; an upper bound for a smaller UL)")
    p.add_argument("--timing-tau-ms", type=float, default=1000.0, help="timing part: odrm-astar's plan budget")
    p.add_argument("--timing-steps", type=int, default=32, help="timing part: steps per episode (3 seeds)")
    p.add_argument("--allocator-agents", default="64,128", help="allocator part: the N it runs at")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--only", default=None, help="run only these controllers' episodes (e.g. to fill the cache)")
    p.add_argument("--cache", default="runs/bench-hybrid/cells.jsonl")
    p.add_argument("--out", default=None, help="also write the report JSON here")
    p.add_argument("--json", action="store_true")
    p.add_argument("--verbose", action="store_true")
    p.set_defaults(func=cmd_bench_hybrid)
