"""The scale model of docs/scale.md as code: per-role CPU per step, the step's critical path on
this host, the pre-start overload warning and the ``auto`` time dilation.

Per role, CPU per step is linear in the agents N and the edge processes P,
``cpu_ms = a + b*N + c*P`` (fitted on 64x8, 512x8 and 64x16, controller ``pibt`` at r_ch 0.5,
``local-astar`` on board; docs/scale.md "The model"). On C usable cores the edges' local act,
the router and the world share the cores; the channel and the cloud are serial after them:

    fan-out = P * edge / C_edges + (router + world) / C_eff   (must fit the UL window, ul x T_pkt)
    step    = fan-out + channel + cloud                  (must fit the intent deadline)

``C_eff`` is what the run gets of the host's cores beside ``background`` other runnable
processes (fair share: ``C * C / (C + background)``, at most C); ``C_edges`` the same with the
background weighted by the edges' lower CPU priority (nice +5: 1 / EDGE_WEIGHT ~ 3x).
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import time

import numpy as np

# role -> (a ms, b ms per agent, c ms per edge process): docs/scale.md's fitted table
COEFFS = {
    "router": (1.46, 0.0029, 0.112),
    "world": (3.16, 0.0043, 0.103),
    "channel": (4.09, 0.0042, 0.065),
    "cloud": (1.44, 0.0229, 0.019),
    "launcher": (1.46, 0.0063, 0.033),
    "edge": (1.96, 0.0037, -0.015),
}

# The share of each window the model's prediction may use: the fit's scatter (up to 15 %) and the
# wake-ups and queueing a CPU-time model does not see get the other half.
MARGIN = 0.5
# With d2d the edges' fan-out must fit the d2d window, and a d2d payload is one more leg (edge ->
# router -> edge) that the fan-out model does not count: measured at MARGIN (auto's K = 12 for
# hybrid-plan, 14.5 for hybrid at 256 agents / 64 edges), 1,000-step soaks kept 92.0 % / 99.4 %
# (hybrid-plan, two runs) and 99.0 % (hybrid) of steps on time, their misses late ULs after a d2d
# wait (docs/scale.md). So the fan-out gets this smaller share of the d2d window.
D2D_MARGIN = 0.35
# K is picked in steps of this much (a K of 2.37 buys nothing over 2.5 but reads worse).
K_STEP = 0.5


def role_cpu_ms(agents: int, edge_processes: int) -> dict[str, float]:
    return {role: max(0.0, a + b * agents + c * edge_processes) for role, (a, b, c) in COEFFS.items()}


def host_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def runnable_now() -> int | None:
    """Runnable processes on the host right now (/proc/loadavg's 4th field, minus the reader)."""
    try:
        with open("/proc/loadavg") as f:
            return max(0, int(f.read().split()[3].split("/")[0]) - 1)
    except (OSError, IndexError, ValueError):
        return None


def cpu_jiffies() -> tuple[int, int] | None:
    """(steal, total) CPU time of the host since boot, in jiffies over all CPUs (/proc/stat's
    first line); None where unreadable. Steal is the time the hypervisor gave this virtual
    machine's vCPUs to something else while they had work: the run lost it, on no process's
    CPU clock (a thread's CPU time excludes it) but on every wall clock."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:9]]
    except (OSError, ValueError):
        return None
    return (v[7], sum(v)) if len(v) == 8 else None


def steal_share(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    """The share of the host's CPU time the hypervisor took between two :func:`cpu_jiffies`."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return max(0.0, min(1.0, (after[0] - before[0]) / (after[1] - before[1])))


# ``auto`` measures the steal with every core busy for this long (steal shows only under load:
# measured on this 2-core host, 0-1 % idle, 11-12.5 % with both cores busy)
STEAL_PROBE_S = 1.5
STEAL_CAP = 0.9  # the most steal the model counts: the run keeps at least a tenth of each core


def host_steal(seconds: float = STEAL_PROBE_S, cores: int | None = None) -> float:
    """The share of CPU time the hypervisor takes from this host while every core is busy: one
    spinning child process per core for ``seconds`` (stopped by PID), /proc/stat's steal
    against its total over that time. 0.0 where /proc/stat has no steal (bare metal)."""
    cores = host_cores() if cores is None else cores
    spin = f"import time\ne = time.perf_counter() + {seconds + 0.5}\nwhile time.perf_counter() < e: pass"
    kids = [subprocess.Popen([sys.executable, "-c", spin]) for _ in range(cores)]
    try:
        time.sleep(0.2)  # the children are spinning
        before = cpu_jiffies()
        time.sleep(seconds)
        share = steal_share(before, cpu_jiffies())
    finally:
        for k in kids:
            k.kill()
            k.wait()
    return min(STEAL_CAP, share or 0.0)


def background_load(samples: int = 5, interval_s: float = 0.02) -> float:
    """Other runnable processes on the host before the run starts: the median of a few samples
    of /proc/loadavg's running count (the load average itself lags by a minute)."""
    vals = []
    for i in range(samples):
        v = runnable_now()
        if v is not None:
            vals.append(v)
        if i + 1 < samples:
            time.sleep(interval_s)
    if not vals:
        return 0.0
    vals.sort()
    return float(vals[len(vals) // 2])


# Edge processes run at nice +5 (services/runner/service.py EDGE_NICE): each gets ~1/3 of the CPU
# share of a background process at the run's own nice (CFS weight 1.25 per nice level: 1.25**5).
EDGE_WEIGHT = 1.25 ** -5

# Bus transport is charged as wall latency / K, and on a loaded host a hop's wall latency is mostly
# the wake-up's wait for a core: behind up to B / C background processes per core, one scheduler
# slice (~3 ms) each. The UL path has six such wake-ups in series at most (observations world ->
# router -> edge; state and grants world -> router -> channel -> router -> edge; the UL batch edge ->
# router -> channel: three legs of two hops). A heuristic, set from one measurement (UL legs of
# 35-105 ms of wall time beside 14 runnable processes on 2 cores), not a fitted model.
UL_PATH_WAKEUPS = 6
SLICE_MS = 3.0


def effective_cores(cores: int, background: float) -> float:
    return min(float(cores), cores * cores / (cores + max(0.0, background)))


# The d2d exchange an edge runs before its UL when its cloud side hears FOV peers' payloads
# (``edge_agent.core.d2d_width`` > 0), per edge-process step, by UL content. Not in the fit (its
# edges were local-astar: no d2d). Set from two 1,000-step soaks at 256 agents / 64 edge processes
# (docs/scale.md): edge CPU 2.58 ms (hybrid-plan, intents) and 3.27 ms (hybrid, paper) per step
# against pibt's local-astar edges' 1.12 ms, less the controllers' own act cost (0.16 / 0.12 ms).
D2D_EDGE_MS = {"intents": 1.3, "paper": 2.0}


def d2d_exchanged(cfg) -> bool:
    """The run's edges exchange d2d payloads before their ULs (a cloud side and a non-empty
    ``edge_agent.core.d2d_width``): their fan-out must then fit the d2d window, not the UL's."""
    from edge_agent import core as edge_core
    from services.runner.controllers import CONTROLLERS

    if CONTROLLERS[cfg.controller].cloud is None:
        return False
    content = cfg.ul_content or "paper"
    return edge_core.d2d_width(content, edge_core.hidden_dim(CONTROLLERS[cfg.edge_controller].make_edge())) > 0


def edge_extra_ms(cfg, steps: int = 12) -> float:
    """The run's edge CPU per edge-process step beyond the fit's (``local-astar`` edges, no d2d):
    the on-board controller's own act cost beyond ``local-astar``'s, measured on this host (both
    act ``steps`` times on the run's map for one edge process's share of the agents; median of
    the steps after two warm-up steps, process CPU time), plus :data:`D2D_EDGE_MS` where the
    edges exchange d2d payloads. 0 for ``local-astar`` edges without d2d."""
    import statistics

    from edge_agent import core as edge_core

    from edge_agent.local_astar import LocalAStar
    from services.mapf.env import EnvConfig, LifelongEnv
    from services.mapf.maps import resolve_map
    from services.runner.controllers import CONTROLLERS

    spec = CONTROLLERS[cfg.edge_controller]
    d2d = D2D_EDGE_MS.get(cfg.ul_content or "paper", 0.0) if d2d_exchanged(cfg) else 0.0
    if spec.edge is LocalAStar:
        return d2d
    grid = resolve_map(cfg.map, cfg.maps_dir)
    k = max(1, -(-int(cfg.agents) // int(cfg.edge_processes)))

    def median_ms(ctl) -> float:
        env = LifelongEnv(grid, EnvConfig(agents=k, steps=steps + 2, seed=int(cfg.seed), fov=cfg.fov, eps=cfg.eps))
        ctl.reset(grid, np.arange(k), env.cache, int(cfg.seed))
        out = []
        for _ in range(steps + 2):
            obs = env.observe()
            t0 = time.process_time()
            logits = ctl.act(obs)
            out.append(time.process_time() - t0)
            env.step(np.argmax(np.where(obs.mask, logits, -np.inf), axis=1))
        return 1e3 * statistics.median(out[2:])

    return d2d + max(0.0, median_ms(spec.make_edge()) - median_ms(LocalAStar()))


def predict(agents: int, edge_processes: int, tpkt: float, cores: int, background: float = 0.0,
            k: float = 1.0, ul: float = 0.30, intent: float = 0.95, edge_extra: float = 0.0,
            margin: float = MARGIN, steal: float = 0.0) -> dict:
    """The model's step on this host, against the windows at dilation K (wall ms). ``edge_extra``:
    the on-board controller's CPU per edge step beyond local-astar's (:func:`edge_extra_ms`);
    ``margin``: the share of the edges' window the fan-out may take (:func:`window_margin`);
    ``steal``: the share of each core the hypervisor takes under load (:func:`host_steal`)."""
    cpu = role_cpu_ms(agents, edge_processes)
    cpu["edge"] += max(0.0, float(edge_extra))
    left = 1.0 - min(STEAL_CAP, max(0.0, float(steal)))  # of each core, what the run gets
    c_eff = effective_cores(cores, background) * left
    c_edges = effective_cores(cores, background / EDGE_WEIGHT) * left  # the edges' share beside the background
    fanout = edge_processes * cpu["edge"] / c_edges + (cpu["router"] + cpu["world"]) / c_eff
    step = fanout + cpu["channel"] + cpu["cloud"]
    ul_ms, intent_ms = ul * tpkt * k * 1e3, intent * tpkt * k * 1e3
    wake_ms = UL_PATH_WAKEUPS * SLICE_MS * max(0.0, background) / cores
    return {"cores": cores, "background": round(background, 2), "effective_cores": round(c_eff, 3),
            "fanout_ms": round(fanout, 2), "step_ms": round(step, 2), "ul_wakeups_ms": round(wake_ms, 2),
            "ul_window_ms": round(ul_ms, 2),
            "intent_window_ms": round(intent_ms, 2), "k": k, "edge_extra_ms": round(float(edge_extra), 3),
            "margin": margin, "steal": round(float(steal), 4),
            "overload": fanout > margin * ul_ms or wake_ms > MARGIN * ul_ms or step > MARGIN * intent_ms}


def auto_dilation(agents: int, edge_processes: int, tpkt: float, cores: int, background: float,
                  ul: float = 0.30, intent: float = 0.95, edge_extra: float = 0.0, margin: float = MARGIN,
                  steal: float = 0.0) -> float:
    """The smallest K (a multiple of :data:`K_STEP`, at least 1) at which the model's fan-out fits
    ``margin`` of the edges' window, the UL path's wake-ups :data:`MARGIN` of it and its step
    :data:`MARGIN` of the intent window."""
    p = predict(agents, edge_processes, tpkt, cores, background, 1.0, ul, intent, edge_extra, margin, steal)
    need = max(1.0, p["fanout_ms"] / (margin * p["ul_window_ms"]), p["ul_wakeups_ms"] / (MARGIN * p["ul_window_ms"]),
               p["step_ms"] / (MARGIN * p["intent_window_ms"]))
    return math.ceil(need / K_STEP - 1e-9) * K_STEP


def edge_window(cfg) -> tuple[float, float, str]:
    """What the edges' fan-out must fit, shared by ``auto`` and the overload check: (the window's
    end as a fraction of T_pkt, the edge's CPU beyond the fit's (:func:`edge_extra_ms`), its name).
    With d2d the edges' act and d2d publish must be done by the d2d deadline (0.2 T_pkt), else
    their ULs leave with unheard peers; without, by the UL window's end (0.3 T_pkt)."""
    from services.bus.timing import StepTiming

    extra = edge_extra_ms(cfg)
    return (StepTiming.d2d, extra, "d2d") if d2d_exchanged(cfg) else (StepTiming.ul, extra, "UL")


def window_margin(window: str) -> float:
    """The share of the edges' window (:func:`edge_window`'s name) the model's fan-out may take."""
    return D2D_MARGIN if window == "d2d" else MARGIN


def overload_warnings(cfg, cores: int | None = None, background: float | None = None) -> list[str]:
    """One line per predicted overload of a service run with ``cfg`` on this host (empty: none
    predicted, or batch mode / lockstep, where no deadline binds). The same model, edge cost and
    window as ``--time-dilation auto`` (:func:`edge_window`)."""
    if cfg.mode != "service" or cfg.lockstep:
        return []
    if cfg.time_dilation == "auto":
        return []  # K is picked to fit
    ul, extra, window = edge_window(cfg)  # before sampling the background: the probe itself is not background
    cores = host_cores() if cores is None else cores
    background = background_load() if background is None else background
    k = float(cfg.time_dilation) if cfg.time_dilation is not None else 1.0
    margin = window_margin(window)
    p = predict(cfg.agents, cfg.edge_processes, cfg.tpkt, cores, background, k, ul=ul, edge_extra=extra, margin=margin)
    if not p["overload"]:
        return []
    k_auto = auto_dilation(cfg.agents, cfg.edge_processes, cfg.tpkt, cores, background, ul=ul, edge_extra=extra,
                           margin=margin)
    return [f"overload predicted: the scale model puts the fan-out at {p['fanout_ms']} ms and the step at "
            f"{p['step_ms']} ms of wall time on {cores} cores beside {p['background']:g} runnable processes, against a "
            f"{window} window of {p['ul_window_ms']} ms and an intent window of {p['intent_window_ms']} ms at K={k:g}; "
            f"deadline results will measure this host's contention (try --time-dilation auto: K={k_auto:g})"]


def resolve_time_dilation(cfg):
    """``cfg`` with ``time_dilation`` a number (``"auto"``: :func:`auto_dilation` on this host's
    cores and its background load, measured now) and how K was decided (None: no dilation)."""
    import dataclasses

    if cfg.time_dilation is None or cfg.mode != "service":
        return cfg, None
    if cfg.time_dilation != "auto":
        return cfg, {"requested": float(cfg.time_dilation), "k": float(cfg.time_dilation),
                     "adaptive": cfg.adapts_dilation}
    ul, extra, window = edge_window(cfg)  # before sampling the background: the probe itself is not background
    margin = window_margin(window)
    cores, background = host_cores(), background_load()
    steal = host_steal(cores=cores)  # after the background: its spinning children are not background
    k = auto_dilation(cfg.agents, cfg.edge_processes, cfg.tpkt, cores, background, ul=ul, edge_extra=extra,
                      margin=margin, steal=steal)
    return dataclasses.replace(cfg, time_dilation=k, adaptive_dilation=cfg.adapts_dilation), {
        "requested": "auto", "k": k, "adaptive": cfg.adapts_dilation, "rule": f"smallest multiple of {K_STEP} (>= 1) putting the model's fan-out "
                                             f"within {MARGIN:g} of the UL window ({D2D_MARGIN:g} of the d2d window "
                                             f"where the edges exchange d2d: the fan-out must fit that window), the "
                                             f"UL path's wake-ups within {MARGIN:g} of the UL window and its step "
                                             f"within {MARGIN:g} of the intent window; the edge's cost includes the "
                                             f"on-board controller's measured CPU beyond local-astar's, and the cores "
                                             f"what the hypervisor leaves of them under load (the steal measured with "
                                             f"every core busy for {STEAL_PROBE_S:g} s)",
        "model": predict(cfg.agents, cfg.edge_processes, cfg.tpkt, cores, background, k, ul=ul, edge_extra=extra,
                         margin=margin, steal=steal)}
