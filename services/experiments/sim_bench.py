"""The simulator's own speed behind ``cdc bench sim``, against POGEMA 1.4.0 in the same process.

Rows (``--json`` prints them as a list):

- ``what = "env"``: the environment alone, seeded random actions, ``env.step(a)`` followed by
  ``env.observe()`` (the FOV tensors, masks and peer lists every controller reads) per step;
  ``episode_s`` is the time of a 128-step horizon at that rate. When POGEMA is installed it runs
  on the same map, N, FOV and seed (lifelong, random actions; its ``step`` computes the
  observations) and the row adds ``pogema_agent_steps_per_s`` and ``ratio_vs_pogema``.
- ``what = "local-astar"``: a whole batch episode (``BatchRun`` on the named map: environment,
  every distance field it needs from an empty cache, the policy, masked selection), 128 steps.
- ``what = "memory"``: peak RSS of ``cdc run`` (batch, local-astar) with N=256 on den312d,
  measured in a child process (``peak_rss_mb``).

Every number is the median over ``--repeats`` repeats; ours and POGEMA alternate within a
repeat, so both see the same machine load.
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np

from services.mapf import rng as streams

DEFAULT_CONFIGS = [("random-32-32-20", 32), ("random-32-32-20", 64), ("random-32-32-20", 128),
                   ("random-32-32-20", 256), ("random-64-64-20", 256)]
HORIZON = 128
MEMORY_MAP, MEMORY_AGENTS = "den312d", 256
# Targets of the foundation issue (printed next to the measurements).
TARGET_RATIO, TARGET_EPISODE_S, TARGET_RSS_MB = 20.0, 0.3, 300.0
TARGET_CONFIG = ("random-64-64-20", 256)


def default_maps_dir() -> str | None:
    """``$CDC_MAPS_DIR`` when set, else ``shared/maps`` beside the repository when it exists."""
    if os.environ.get("CDC_MAPS_DIR"):
        return None  # resolve_map reads it
    from services.mapf.maps import shared_maps_dir

    shared = shared_maps_dir()
    return str(shared) if shared else None


def select_configs(map_name: str | None, agents: int | None) -> list[tuple[str, int]]:
    if map_name is None and agents is None:
        return list(DEFAULT_CONFIGS)
    picked = [(m, n) for m, n in DEFAULT_CONFIGS
              if (map_name is None or m == map_name) and (agents is None or n == agents)]
    if picked:
        return picked[-1:] if (map_name is not None and agents is not None) else picked
    return [(map_name or TARGET_CONFIG[0], agents if agents is not None else TARGET_CONFIG[1])]


# ---------------------------------------------------------------------------------- measurements
def time_env(grid, agents: int, steps: int, seed: int, fov: int) -> float:
    """Seconds for ``steps`` x (env.step(random actions) + env.observe())."""
    from services.mapf.env import EnvConfig, LifelongEnv

    env = LifelongEnv(grid, EnvConfig(agents=agents, steps=steps + 10, seed=seed, fov=fov))
    rng = np.random.default_rng([seed, streams.BENCH_SIM_ACTIONS])
    acts = rng.integers(0, 5, (steps + 5, agents))
    for k in range(5):  # warm-up (compiled kernels are loaded from the numba cache on first call)
        env.step(acts[k])
        env.observe()
    t0 = time.perf_counter()
    for k in range(5, steps + 5):
        env.step(acts[k])
        env.observe()
    return time.perf_counter() - t0


def time_episode(map_name: str, maps_dir: str | None, agents: int, seed: int, fov: int) -> tuple[float, int]:
    """(seconds, TNCT) of a whole 128-step local-astar batch episode, distance cache starting empty."""
    from services.runner.batch import BatchRun
    from services.runner.config import RunConfig

    t0 = time.perf_counter()
    run = BatchRun(RunConfig(map=map_name, maps_dir=maps_dir, agents=agents, steps=HORIZON, seed=seed, fov=fov,
                             controller="local-astar"))
    summary = run.run()
    return time.perf_counter() - t0, int(summary["tnct"])


def measure_memory(maps_dir: str | None, seed: int) -> dict:
    """Peak RSS of a child ``cdc run`` (batch, local-astar, N=256 on den312d).

    The same run first fills numba's on-disk cache, so the measured child loads compiled kernels
    instead of running LLVM (compilation alone peaks ~100 MB higher; it happens once per
    checkout, not per run)."""
    argv = ["run", "--map", MEMORY_MAP, "--agents", str(MEMORY_AGENTS), "--steps", str(HORIZON), "--seed", str(seed),
            "--controller", "local-astar", "--json"]
    if maps_dir:
        argv += ["--maps-dir", maps_dir]
    code = ("import contextlib, io, json, resource, sys\n"
            "from services.cli import main\n"
            "buf = io.StringIO()\n"
            "with contextlib.redirect_stdout(buf):\n"
            f"    rc = main({argv!r})\n"
            "s = json.loads(buf.getvalue()) if rc == 0 else None\n"
            # VmHWM, not ru_maxrss: Linux carries ru_maxrss over exec from the forked parent, so a
            # child of a big process (a long pytest run) would report the parent's peak.
            "hwm = [int(l.split()[1]) for l in open('/proc/self/status') if l.startswith('VmHWM:')]\n"
            "print(json.dumps({'rc': rc, 'maxrss_kb': hwm[0] if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,\n"
            "                  'tnct': s and s['tnct'], 'wall_s': s and s['wall_s']}))\n")
    # The same run once before: every kernel the measured run reaches is then compiled and in numba's
    # on-disk cache, so the measurement is the run's memory, not the one-time compilation's.
    subprocess.run([sys.executable, "-m", "services.cli", *argv], capture_output=True, text=True, timeout=600)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    if p.returncode != 0 or not p.stdout.strip():
        err = (p.stderr.strip().splitlines() or ["no output"])[-1]
        raise RuntimeError(f"memory: the den312d batch run failed: {err}")
    out = json.loads(p.stdout.strip().splitlines()[-1])
    if out["rc"] != 0:
        raise RuntimeError(f"memory: the den312d batch run exited with {out['rc']}: {p.stderr.strip()[:200]}")
    return {"map": MEMORY_MAP, "agents": MEMORY_AGENTS, "what": "memory", "agent_steps_per_s": None,
            "episode_s": out["wall_s"], "peak_rss_mb": round(out["maxrss_kb"] / 1024.0, 1), "tnct": out["tnct"]}


def run_bench(configs: list[tuple[str, int]], maps_dir: str | None, repeats: int, steps: int, seed: int, fov: int,
              pogema: bool, memory: bool, log=None) -> tuple[list[dict], str | None]:
    from services.mapf.maps import resolve_map

    pg, why = (None, "skipped (--no-pogema)")
    if pogema:
        from services.experiments.pogema_ref import load_pogema

        pg, why = load_pogema()
        if pg is not None:
            why = None
    rows: list[dict] = []
    for map_name, n in configs:
        grid = resolve_map(map_name, maps_dir)
        from services.mapf.env import EnvConfig

        EnvConfig(agents=n, steps=steps, seed=seed, fov=fov).validate(grid)
        penv = None
        if pg is not None:
            from services.experiments.pogema_ref import make_env

            try:
                penv = make_env(pg, grid, n, fov, seed, max_steps=steps + 10)
            except Exception as e:  # noqa: BLE001 - the reference failing must not end our benchmark
                why = f"failed on {grid.name} N={n}: {type(e).__name__}: {e}"
        ours, theirs, episodes, tncts = [], [], [], []
        for _ in range(repeats):
            ours.append(time_env(grid, n, steps, seed, fov))
            if penv is not None:
                from services.experiments.pogema_ref import time_random_steps

                try:
                    theirs.append(time_random_steps(penv, n, steps, seed))
                except Exception as e:  # noqa: BLE001
                    why = f"failed on {grid.name} N={n}: {type(e).__name__}: {e}"
                    penv, theirs = None, []
            e_s, tnct = time_episode(map_name, maps_dir, n, seed, fov)
            episodes.append(e_s)
            tncts.append(tnct)
        t_env = statistics.median(ours)
        env_row = {"map": grid.name, "agents": n, "what": "env", "agent_steps_per_s": round(n * steps / t_env, 1),
                   "episode_s": round(t_env / steps * HORIZON, 6), "steps_per_s": round(steps / t_env, 1),
                   "pogema_agent_steps_per_s": None, "ratio_vs_pogema": None}
        if theirs:
            t_pg = statistics.median(theirs)
            env_row["pogema_agent_steps_per_s"] = round(n * steps / t_pg, 1)
            env_row["ratio_vs_pogema"] = round(t_pg / t_env, 2)
        e_s = statistics.median(episodes)
        ep_row = {"map": grid.name, "agents": n, "what": "local-astar",
                  "agent_steps_per_s": round(n * HORIZON / e_s, 1), "episode_s": round(e_s, 6),
                  "steps_per_s": round(HORIZON / e_s, 1), "tnct": tncts[0]}
        rows += [env_row, ep_row]
        if log:
            log(f"  {grid.name} N={n}: done")
    if memory:
        rows.append(measure_memory(maps_dir, seed))
    return rows, why if (pg is None or why) else None


# ---------------------------------------------------------------------------------- output
def format_table(rows: list[dict], pogema_note: str | None, repeats: int, steps: int) -> str:
    lines = [f"cdc bench sim: median of {repeats} repeats; env = {steps} x (step(random actions) + observe()); "
             f"local-astar = whole {HORIZON}-step batch episode",
             f"{'map':<18}{'N':>5}  {'what':<12}{'steps/s':>10}{'agent-steps/s':>15}{'episode_s':>11}"
             f"{'POGEMA a-s/s':>14}{'ours/POGEMA':>13}"]
    for r in rows:
        if r["what"] == "memory":
            continue
        pg = r.get("pogema_agent_steps_per_s")
        ratio = r.get("ratio_vs_pogema")
        lines.append(f"{r['map']:<18}{r['agents']:>5}  {r['what']:<12}{r['steps_per_s']:>10.0f}"
                     f"{r['agent_steps_per_s']:>15.3g}{r['episode_s']:>11.4f}"
                     f"{(f'{pg:.3g}' if pg else '-'):>14}{(f'{ratio:.1f}x' if ratio else '-'):>13}")
    for r in rows:
        if r["what"] == "memory":
            lines.append(f"memory: peak RSS of `cdc run` (batch, local-astar, {r['agents']} agents, {HORIZON} steps) "
                         f"on {r['map']}: {r['peak_rss_mb']:.0f} MB (target < {TARGET_RSS_MB:.0f} MB)")
    if pogema_note:
        lines.append(f"POGEMA: {pogema_note}")
    checks = []
    for r in rows:
        if (r["map"], r["agents"]) == TARGET_CONFIG and r["what"] == "env" and r.get("ratio_vs_pogema"):
            ok = r["ratio_vs_pogema"] >= TARGET_RATIO
            checks.append(f"env vs POGEMA {r['ratio_vs_pogema']:.1f}x (>= {TARGET_RATIO:.0f}x: {'ok' if ok else 'MISSED'})")
        if (r["map"], r["agents"]) == TARGET_CONFIG and r["what"] == "local-astar":
            ok = r["episode_s"] <= TARGET_EPISODE_S
            checks.append(f"local-astar episode {r['episode_s']:.3f} s (<= {TARGET_EPISODE_S} s: "
                          f"{'ok' if ok else 'MISSED'})")
        if r["what"] == "memory":
            ok = r["peak_rss_mb"] < TARGET_RSS_MB
            checks.append(f"memory {r['peak_rss_mb']:.0f} MB (< {TARGET_RSS_MB:.0f} MB: {'ok' if ok else 'MISSED'})")
    if checks:
        lines.append("targets: " + "; ".join(checks))
    return "\n".join(lines)
