"""The measurements behind ``cdc bench local``: the learned local policy against the local baselines, and its inference cost.

TNCT (128 steps, stochastic kernel on) of ``local-gru``, ``local-astar``, ``astar-plain`` and
``local-gru-noil`` on the benchmark maps and N, every controller on the same seeds (0..S-1), each
run through the product's batch runner (``BatchRun``). For each cell: means with their 95 %
t-intervals, the ratio local-gru / local-astar, and the paired per-seed difference (mean, 95 %
interval, seeds won). ``--variants NAME=PATH,...`` adds other exported weights run as
``local-gru`` (the ablation table). Then the edge's NumPy forward pass, warm, one thread, at 4
and 256 agents per call, with torch's own time for the same network beside it.
"""
from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

from services.experiments.grids import BENCH_MAPS
from services.experiments.stats import mean_ci95, paired_diff

CONTROLLERS = ("local-gru", "local-astar", "astar-plain", "local-gru-noil")


def _tnct(map_name: str, agents: int, seed: int, controller: str, maps_dir, steps: int, weights: str | None) -> int:
    from services.runner.batch import BatchRun
    from services.runner.config import RunConfig

    if weights is not None:
        os.environ["CDC_LOCAL_GRU_WEIGHTS"] = weights
    try:
        return int(BatchRun(RunConfig(map=map_name, agents=agents, steps=steps, seed=seed, controller=controller,
                                      maps_dir=maps_dir)).run()["tnct"])
    finally:
        if weights is not None:
            os.environ.pop("CDC_LOCAL_GRU_WEIGHTS", None)


def tnct_table(maps, agents, seeds, controllers, variants: dict, maps_dir, steps, verbose=False) -> list[dict]:
    rows = []
    columns = [(c, c, None) for c in controllers] + [(name, "local-gru", path) for name, path in variants.items()]
    for m in maps:
        for n in agents:
            row = {"map": m, "agents": n, "seeds": list(seeds), "tnct": {}}
            for label, ctrl, path in columns:
                vals = [_tnct(m, n, s, ctrl, maps_dir, steps, path) for s in seeds]
                mean, h = mean_ci95(vals)
                row["tnct"][label] = {"per_seed": vals, "mean": mean, "ci95": h}
            t = row["tnct"]
            if "local-gru" in t and "local-astar" in t:
                row["ratio_vs_local_astar"] = t["local-gru"]["mean"] / max(t["local-astar"]["mean"], 1e-9)
                row["paired_vs_local_astar"] = paired_diff(t["local-gru"]["per_seed"], t["local-astar"]["per_seed"])
            if "local-gru" in t and "astar-plain" in t:
                row["ratio_vs_astar_plain"] = t["local-gru"]["mean"] / max(t["astar-plain"]["mean"], 1e-9)
            if "local-follow" in t and "local-gru" in t:
                row["ratio_follow_vs_gru"] = t["local-follow"]["mean"] / max(t["local-gru"]["mean"], 1e-9)
                row["paired_follow_vs_gru"] = paired_diff(t["local-follow"]["per_seed"], t["local-gru"]["per_seed"])
            if "local-gru" in t and "local-gru-noil" in t:
                row["paired_vs_noil"] = paired_diff(t["local-gru"]["per_seed"], t["local-gru-noil"]["per_seed"])
            rows.append(row)
            if verbose:
                print(json.dumps({"map": m, "agents": n, **{k: round(v["mean"], 1) for k, v in t.items()}}),
                      file=sys.stderr)
    return rows


def inference_times(weights: str, batches=(4, 256), repeats: int = 7, calls: int = 200) -> list[dict]:
    """Per agent-step time of the NumPy forward pass vs torch (one thread each, warm, median of repeats)."""
    from threadpoolctl import threadpool_limits

    import torch

    from edge_agent.gru_net import GruNet
    from services.learn.local_net import load_npz

    net = GruNet(weights)
    tnet = load_npz(weights).eval()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    out = []
    with threadpool_limits(1):
        for b in batches:
            fov = (rng.random((b, 3, net.fov, net.fov)) < 0.3).astype(np.float32)
            gv = rng.standard_normal((b, 2)).astype(np.float32)
            co = rng.random((b, 2)).astype(np.float32)
            h = rng.standard_normal((b, net.d_h)).astype(np.float32) * 0.3
            tf, tg, tc, th = (torch.from_numpy(x) for x in (fov, gv, co, h))
            res = {}
            for name, fn in (("numpy", lambda: net.step(fov, gv, co, h)),
                             ("torch", lambda: tnet.step(tf, tg, tc, th))):
                with torch.no_grad():
                    for _ in range(20):
                        fn()
                    reps = []
                    for _ in range(repeats):
                        t0 = time.perf_counter()
                        for _ in range(calls):
                            fn()
                        reps.append((time.perf_counter() - t0) / calls / b * 1e3)
                res[name] = float(np.median(reps))
            out.append({"agents_per_call": b, "numpy_ms_per_agent_step": res["numpy"],
                        "torch_ms_per_agent_step": res["torch"]})
    return out


def act_times(controller: str, map_spec: str, maps_dir, batches=(4, 256), steps: int = 120, warmup: int = 20) -> list[dict]:
    """The edge's whole ``act`` (planner and network together) per agent-step, one thread, thread
    CPU time: a lifelong episode of each batch size on ``map_spec`` with the controller driving,
    the median over the steps after ``warmup`` (new goals' fields included: they are the edge's
    work too)."""
    from threadpoolctl import threadpool_limits

    from services.mapf.controller import select_actions
    from services.mapf.env import EnvConfig, LifelongEnv
    from services.mapf.fields import FieldCache
    from services.mapf.heuristics import DistanceCache
    from services.mapf.maps import resolve_map
    from services.runner.controllers import CONTROLLERS as REG

    grid = resolve_map(map_spec, maps_dir)
    out = []
    with threadpool_limits(1):
        for b in batches:
            env = LifelongEnv(grid, EnvConfig(agents=b, steps=steps, seed=0), None, DistanceCache(grid))
            ctl = REG[controller].make_edge()
            ctl.reset(grid, np.arange(b, dtype=np.int64), FieldCache(grid), 0)
            rng = np.random.default_rng(0)
            per_step = []
            while not env.done:
                obs = env.observe()
                t0 = time.thread_time()
                logits = ctl.act(obs)
                per_step.append((time.thread_time() - t0) / b * 1e3)
                env.step(select_actions(logits, obs.mask, bool(getattr(ctl, "sample", False)), rng.random(b)))
            out.append({"controller": controller, "map": grid.name, "agents_per_call": b,
                        "act_ms_per_agent_step": float(np.median(per_step[warmup:])),
                        "act_ms_per_agent_step_p90": float(np.percentile(per_step[warmup:], 90))})
    return out


def parse_inputs(maps: str | None, agents: str, seeds: int, controllers: str, variants: str | None,
                 maps_dir) -> tuple[tuple, tuple, tuple, dict]:
    """(maps, agents, controllers, variants) from the flags' strings; a bad one is a one-line ValueError."""
    from services.mapf.maps import resolve_map
    from services.runner.controllers import CONTROLLERS as REG

    map_names = tuple(s for s in maps.split(",") if s) if maps else BENCH_MAPS
    try:
        ns = tuple(int(s) for s in agents.split(",") if s)
    except ValueError:
        raise ValueError(f"--agents: expected comma-separated integers, got {agents!r}") from None
    if not ns or min(ns) < 1:
        raise ValueError(f"--agents: expected positive integers, got {agents!r}")
    if seeds < 2:
        raise ValueError(f"--seeds: need at least 2 seeds for an interval, got {seeds}")
    ctrls = tuple(s for s in controllers.split(",") if s)
    for c in ctrls:
        if c not in REG:
            raise ValueError(f"--controllers: unknown controller {c!r}")
    weights = {}
    for item in (variants.split(",") if variants else []):
        if "=" not in item:
            raise ValueError(f"--variants: expected NAME=PATH, got {item!r}")
        name, path = item.split("=", 1)
        if not os.path.isfile(path):
            raise ValueError(f"--variants: {name}: checkpoint {path} not found")
        from edge_agent.gru_net import GruNet

        GruNet(path)  # a bad checkpoint fails here, with its one-line error
        weights[name] = path
    for m in map_names:
        resolve_map(m, maps_dir)  # unknown maps fail before any run
    return map_names, ns, ctrls, weights


def _fmt(t: dict) -> str:
    return f"{t['mean']:.1f} ± {t['ci95']:.1f}"


def format_report(out: dict) -> str:
    """The TNCT table and the inference table, as Markdown."""
    lines = []
    if "tnct" in out:
        labels = list(out["tnct"][0]["tnct"]) if out["tnct"] else []
        lines.append(f"TNCT over {out['steps']} steps, {out['seeds']} seeds (mean ± 95 % t-interval), "
                     "stochastic kernel on")
        lines.append("| map | N | " + " | ".join(labels)
                     + " | gru / local-astar | paired gru − local-astar (won) | gru / astar-plain |")
        lines.append("|---" * (len(labels) + 5) + "|")
        follow: list[str] = []
        for r in out["tnct"]:
            p = r.get("paired_vs_local_astar")
            f = r.get("paired_follow_vs_gru")
            if f:
                follow.append(f"| {r['map']} | {r['agents']} | {r['ratio_follow_vs_gru']:.2f} | "
                              f"{f['mean']:+.1f} ± {f['ci95']:.1f} ({f['won']}/{f['seeds']}) |")
            lines.append(f"| {r['map']} | {r['agents']} | " + " | ".join(_fmt(r["tnct"][k]) for k in labels) + " | "
                         + (f"{r['ratio_vs_local_astar']:.2f}" if "ratio_vs_local_astar" in r else "–") + " | "
                         + (f"{p['mean']:+.1f} ± {p['ci95']:.1f} ({p['won']}/{p['seeds']})" if p else "–") + " | "
                         + (f"{r['ratio_vs_astar_plain']:.2f}" if "ratio_vs_astar_plain" in r else "–") + " |")
        if follow:
            lines += ["\nlocal-follow against local-gru (paired per seed)", "| map | N | follow / gru | paired follow − gru (won) |",
                      "|---|---|---|---|", *follow]
    if "act" in out:
        lines.append("\nEdge act (planner and network together; one thread, thread CPU, median over steps 20-119): "
                     "ms per agent-step")
        lines.append("| controller | map | agents per call | median | p90 |")
        lines.append("|---|---|---|---|---|")
        for r in out["act"]:
            lines.append(f"| {r['controller']} | {r['map']} | {r['agents_per_call']} | {r['act_ms_per_agent_step']:.4f} "
                         f"| {r['act_ms_per_agent_step_p90']:.4f} |")
    if "inference" in out:
        lines.append("\nEdge inference (warm, one thread, median of 7 x 200 calls): ms per agent-step")
        lines.append("| agents per call | NumPy (edge) | torch |")
        lines.append("|---|---|---|")
        for r in out["inference"]:
            lines.append(f"| {r['agents_per_call']} | {r['numpy_ms_per_agent_step']:.4f} "
                         f"| {r['torch_ms_per_agent_step']:.4f} |")
    return "\n".join(lines)
