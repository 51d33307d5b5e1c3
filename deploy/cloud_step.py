"""The thread CPU of a cloud controller's step, per part, in batch mode (docs/scale.md quotes it).

    python -m deploy.cloud_step [--controller hybrid] [--agents 256] [--steps 60] [--seed 0]
                                [--rch 1] [--map gen:random:64x64:0.2:seed=1] [--skip 5]

Defaults: the 1,000-step soak's world (`cdc bench service`). Each part is wrapped in
``time.thread_time`` (CPU of this thread, so other processes on the host change it less than
wall time; cache and frequency effects remain). Prints p50 / p90 / p99 / max per part over the
steps after ``--skip`` warm-up steps. ``cloud step`` = belief update + the cloud's whole DL batch
(plan + DL encode). Parts a controller does not have read 0.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict

import numpy as np

# (module, owner attribute or None, function name, label); owners looked up at wrap time
PARTS = (
    ("cloud_server.core", "Belief", "update", "belief update"),
    ("services.runner.link", None, "dl_batch", "cloud DL batch"),
    ("cloud_server.hybrid", "Hybrid", "plan", "plan"),
    ("cloud_server.context", "ContextBuilder", "build", "plan: context"),
    ("cloud_server.context", "ContextBuilder", "rollout", "plan: mirror rollout"),
    ("cloud_server.mirror", "Mirror", "step", "plan: mirror GRU steps"),
    ("cloud_server.hybrid", "Hybrid", "p_dl", "plan: p_DL"),
)


def _wrap(times: dict, module: str, owner: str | None, name: str, label: str):
    """Time ``module.owner.name`` into ``times[label]``; returns a function that undoes it."""
    import importlib

    obj = importlib.import_module(module)
    if owner is not None:
        obj = getattr(obj, owner)
    f = getattr(obj, name)

    def timed(*a, **k):
        c0 = time.thread_time()
        try:
            return f(*a, **k)
        finally:
            times[label] += time.thread_time() - c0
    setattr(obj, name, timed)
    return lambda: setattr(obj, name, f)


def measure(controller: str, agents: int, steps: int, seed: int, rch: float, map_: str, skip: int) -> dict:
    """{part: {p50, p90, p99, max}} in ms over steps ``skip..``."""
    from services.runner.batch import BatchRun
    from services.runner.config import RunConfig

    cur: dict[str, float] = defaultdict(float)
    rows = []

    def on_step(rec) -> None:
        d = dict(cur)
        d["cloud step"] = d.get("belief update", 0.0) + d.get("cloud DL batch", 0.0)
        rows.append(d)
        cur.clear()

    undo = [_wrap(cur, *part) for part in PARTS]
    try:
        BatchRun(RunConfig(controller=controller, map=map_, agents=agents, steps=steps, seed=seed, rch=rch)).run(on_step)
    finally:
        for u in reversed(undo):
            u()
    out = {}
    for label in ["cloud step"] + [p[3] for p in PARTS]:
        v = 1e3 * np.array([r.get(label, 0.0) for r in rows[skip:]] or [0.0])
        out[label] = {"p50": round(float(np.median(v)), 2), "p90": round(float(np.percentile(v, 90)), 2),
                      "p99": round(float(np.percentile(v, 99)), 2), "max": round(float(v.max()), 2)}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.cloud_step", description=__doc__.splitlines()[0])
    p.add_argument("--controller", default="hybrid")
    p.add_argument("--agents", type=int, default=256)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rch", type=float, default=1.0)
    p.add_argument("--map", default="gen:random:64x64:0.2:seed=1")
    p.add_argument("--skip", type=int, default=5)
    a = p.parse_args(argv)
    if a.steps <= a.skip:
        print(f"--steps: must exceed --skip ({a.skip}), got {a.steps}", file=sys.stderr)
        return 2
    try:
        res = measure(a.controller, a.agents, a.steps, a.seed, a.rch, a.map, a.skip)
    except Exception as e:  # a bad controller or map name: the config's own one-line error
        print(f"cloud_step: {e}", file=sys.stderr)
        return 2
    print(f"{a.controller}, N={a.agents}, r_ch {a.rch}, {a.map}, seed {a.seed}: thread CPU ms over steps "
          f"{a.skip}..{a.steps - 1}")
    for label, s in res.items():
        print(f"  {label:24s} p50 {s['p50']:7.2f}  p90 {s['p90']:7.2f}  p99 {s['p99']:7.2f}  max {s['max']:7.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
