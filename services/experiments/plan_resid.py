"""``hybrid-plan-resid`` against its ablation ``hybrid-plan-noresid`` (the planner alone), paired per seed.

    python -m services.experiments.plan_resid --maps-dir ../shared/maps [--seeds 0-4] [--agents 64,128]
        [--maps random-32-32-20,maze-32-32-4] [--rch 0.5,1] [--out FILE.json]

Every run is a real batch episode (FBL channel, stochastic kernel, each controller's shipped
defaults: intent ULs, the binding DL budget), both controllers on the same seeds; per cell the
paired difference resid - noresid with its 95 % t-interval (:func:`services.experiments.stats.paired_diff`).
The residual's weights: ``cloud_server/weights/plan-resid.npz`` (or ``$CDC_PLAN_RESID_WEIGHTS``).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from services.experiments.stats import mean_ci95, paired_diff
from services.runner.batch import BatchRun
from services.runner.config import RunConfig

MAPS = ("random-32-32-20", "maze-32-32-4")
AGENTS = (64, 128)
RCH = (0.5, 1.0)
PAIR = ("hybrid-plan-resid", "hybrid-plan-noresid")


def episode(controller: str, m: str, n: int, rch: float, seed: int, steps: int, maps_dir: str | None) -> dict:
    run = BatchRun(RunConfig(map=m, agents=n, steps=steps, seed=seed, rch=rch, controller=controller,
                             maps_dir=maps_dir))
    s = run.run()
    counts = (s.get("cloud") or {}).get("hybrid_plan") or {}
    return {"tnct": int(s["tnct"]), "dl_meant": counts.get("dl_meant"), "changed": counts.get("residual_changed"),
            "plan_ms_p50": counts.get("plan_ms_p50")}


def compare(maps=MAPS, agents=AGENTS, rchs=RCH, seeds=range(5), steps: int = 128, maps_dir: str | None = None,
            log=print) -> list[dict]:
    rows = []
    for m in maps:
        for n in agents:
            for r in rchs:
                got = {c: [episode(c, m, n, r, s, steps, maps_dir) for s in seeds] for c in PAIR}
                a, b = ([e["tnct"] for e in got[c]] for c in PAIR)
                row = {"map": m, "agents": n, "rch": r, "seeds": list(seeds), "resid": a, "noresid": b,
                       "resid_mean": mean_ci95(a), "noresid_mean": mean_ci95(b), "diff": paired_diff(a, b),
                       "changed": [e["changed"] for e in got[PAIR[0]]],
                       "dl_meant": {c: [e["dl_meant"] for e in got[c]] for c in PAIR},
                       "plan_ms_p50": {c: [e["plan_ms_p50"] for e in got[c]] for c in PAIR}}
                rows.append(row)
                d = row["diff"]
                log(f"{m} N={n} r_ch={r}: resid {row['resid_mean'][0]:.1f} noresid {row['noresid_mean'][0]:.1f} "
                    f"diff {d['mean']:+.1f} ± {d['ci95']:.1f} ({d['won']}/{d['tied']}/{d['lost']})")
    return rows


def table(rows: list[dict]) -> str:
    out = ["| map | N | r_ch | resid TNCT | noresid TNCT | resid − noresid (95 %) | won/tied/lost | plan actions changed "
           "| DLs sent resid / noresid | cloud ms p50 resid / noresid |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        d = r["diff"]
        out.append(f"| {r['map']} | {r['agents']} | {r['rch']} | {r['resid_mean'][0]:.1f} | {r['noresid_mean'][0]:.1f} "
                   f"| {d['mean']:+.1f} ± {d['ci95']:.1f} | {d['won']}/{d['tied']}/{d['lost']} "
                   f"| {sum(r['changed'])} | {sum(r['dl_meant'][PAIR[0]])} / {sum(r['dl_meant'][PAIR[1]])} "
                   f"| {np.median(r['plan_ms_p50'][PAIR[0]]):.2f} / {np.median(r['plan_ms_p50'][PAIR[1]]):.2f} |")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--maps-dir")
    p.add_argument("--seeds", default="0-4")
    p.add_argument("--steps", type=int, default=128)
    p.add_argument("--agents", default=",".join(map(str, AGENTS)))
    p.add_argument("--maps", default=",".join(MAPS))
    p.add_argument("--rch", default=",".join(map(str, RCH)))
    p.add_argument("--out")
    a = p.parse_args(argv)

    def parsed(flag: str, read):
        try:
            return read(getattr(a, flag))
        except ValueError as e:
            p.error(f"--{flag}: {e}")

    def seed_range(v: str) -> range:
        lo, _, hi = v.partition("-")
        return range(int(lo), int(hi or lo) + 1)

    seeds = parsed("seeds", seed_range)
    agents = parsed("agents", lambda v: tuple(int(x) for x in v.split(",")))
    rchs = parsed("rch", lambda v: tuple(float(x) for x in v.split(",")))
    maps = tuple(x for x in a.maps.split(",") if x)
    t0 = time.perf_counter()
    rows = compare(maps=maps, agents=agents, rchs=rchs, seeds=seeds, steps=a.steps, maps_dir=a.maps_dir)
    print(table(rows))
    print(f"wall {time.perf_counter() - t0:.0f} s")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
