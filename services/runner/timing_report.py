"""Whether a service run's timing was faithful, with the numbers (``summary["timing"]``, the REST
result, the dashboard's badge and the recording's ``timing`` metadata).

A service run measures real compute and bus latency. On a host where its processes share cores,
part of what it measures is its own contention, which a real fleet (a CPU per robot) does not
have. Each run therefore measures that contention and states it:

- **per role, CPU against wall time of its step's work** (``cpu_ms`` / ``wall_ms`` per step;
  ``stretch`` = wall / CPU: above :data:`STRETCH_MAX` the work waited for a core);
- **runnable processes against cores**, sampled once per step from /proc/loadavg during the run;
- **the hypervisor's steal**: the share of the host's CPU time that it gave to something else
  while the run had work (/proc/stat, sampled once per step: run-wide, per step's p90 and max,
  and the steps above :data:`STEAL_STEP_HIGH`). No process's CPU clock sees it, every wall clock
  does: without dilation a run with more than :data:`STEAL_MAX` of it is not faithful; with
  dilation it is stated beside the misses (a wall transit charged / K includes it);
- **clock slips** (the world restarted its step clock after an overrun);
- with time dilation, **dilation misses**: messages that came after their wall-clock window but
  were on time on the emulated clock (K was too small for this host); and ``ul_in_grace``, UL
  batches that came after the UL's wall deadline but inside the grace the channel then gives
  them (channel_emulator/process.py): judged on the emulated clock, so no result moved, but a
  sign that the host came close to K's limit;
- with adaptive dilation, **K over the run** (``adaptive``: the K it started from, its median,
  max and last, how often it rose and fell, and the per-step wall loads' p50 / p90 / max that
  steered it; services/bus/timing.py DilationGovernor).

Without dilation the deadlines are decided on wall time, so any of the first three makes the run
unfaithful. With dilation the compute is charged as CPU time and the contention no longer decides
a deadline; only clock slips and dilation misses do. In lockstep no deadline binds: faithful.
"""
from __future__ import annotations

import os

STRETCH_MAX = 1.5
# without dilation, more steal than this over the run makes it unfaithful (the deadlines measured it)
STEAL_MAX = 0.05
STEAL_STEP_HIGH = 0.25
# below this much CPU per step a role's stretch is timer noise, not contention
MIN_CPU_MS = 0.05


def _role(cpu_s: float, wall_s: float, steps: int) -> dict:
    steps = max(1, int(steps))
    cpu, wall = 1e3 * cpu_s / steps, 1e3 * wall_s / steps
    return {"cpu_ms": round(cpu, 3), "wall_ms": round(wall, 3), "stretch": round(wall / cpu, 3) if cpu > 0 else None}


def roles(finals: dict, world: dict, steps: int) -> dict:
    """Per role, CPU and wall ms per step of its step's work (edges: the mean edge process)."""
    out = {}
    if "work_cpu_s" in world:
        out["world"] = _role(world["work_cpu_s"], world["work_wall_s"], steps)
    for name in ("channel", "cloud"):
        st = finals.get(name, {}).get("stats", {})
        if "work_cpu_s" in st and st.get("steps"):
            out[name] = _role(st["work_cpu_s"], st["work_wall_s"], st["steps"])
    edges = [f.get("stats", {}) for k, f in finals.items() if k.startswith("edge/") and isinstance(f, dict)]
    edges = [st for st in edges if st.get("steps") and "handler_wall_s" in st]
    if edges:
        n = len(edges)
        out["edge"] = _role(sum(st["handler_cpu_s"] / st["steps"] for st in edges) / n,
                            sum(st["handler_wall_s"] / st["steps"] for st in edges) / n, 1)
    return out


def runnable_stats(samples: list[int | None]) -> dict:
    vals = sorted(v for v in samples if v is not None)
    if not vals:
        return {"mean": None, "p50": None, "max": None, "samples": 0}
    return {"mean": round(sum(vals) / len(vals), 2), "p50": vals[len(vals) // 2], "max": vals[-1],
            "samples": len(vals)}


def steal_stats(jiffies: list) -> dict:
    """The hypervisor's steal over the run from per-step samples ``(t, cpu_jiffies())`` (the
    first at the start, t = -1; a sample may be None): its share of all CPU time, and per step
    between samples (``high_steps``: the first 50 steps above :data:`STEAL_STEP_HIGH`)."""
    from services.runner.scale_model import steal_share

    pts = [(t, j) for t, j in jiffies if j is not None]
    per = [(t, steal_share(a, b)) for (_, a), (t, b) in zip(pts, pts[1:])]
    per = [(t, s) for t, s in per if s is not None]
    share = steal_share(pts[0][1], pts[-1][1]) if len(pts) > 1 else None
    if share is None or not per:
        return {"share": None, "p90": None, "max": None, "steps_high": 0, "high_steps": [], "samples": len(pts)}
    vals = sorted(s for _, s in per)
    high = [t for t, s in per if s > STEAL_STEP_HIGH]
    return {"share": round(share, 4), "p90": round(vals[int(0.9 * (len(vals) - 1))], 4), "max": round(vals[-1], 4),
            "steps_high": len(high), "high_steps": high[:50], "samples": len(pts)}


def adaptive_stats(dilation: dict | None) -> dict | None:
    """K over an adaptive-dilation run (the world's ``dilation`` record), None for a fixed K."""
    if not dilation or not dilation.get("k_steps"):
        return None
    steps = dilation["k_steps"]
    # step 0 ran at the governor's cold-start K: its own figure, outside the median and maximum
    ks, loads = sorted(steps[1:] or steps), sorted(dilation.get("loads") or [0.0])
    start = dilation.get("floor", steps[0])
    return {"k_start": start, "k_cold": steps[0], "k_median": ks[len(ks) // 2], "k_max": ks[-1], "k_final": steps[-1],
            "floor": dilation.get("floor"), "cap": dilation.get("cap"), "raised": int(dilation.get("raised", 0)),
            "lowered": int(dilation.get("lowered", 0)),
            "steps_above_start": sum(1 for k in steps[1:] if k > start),
            "mean_k": round(sum(steps) / len(steps), 3),
            "wall_load": {"p50": loads[len(loads) // 2], "p90": loads[int(0.9 * (len(loads) - 1))], "max": loads[-1]}}


def timing_report(finals: dict, world: dict, steps: int, timing: dict, cores: int, runnable: list,
                  dilation: dict | None = None, warnings: list[str] | None = None,
                  jiffies: list | None = None) -> dict:
    """``timing``: the run's StepTiming as a dict (its fields stay at the top level); ``jiffies``:
    per-step ``(t, scale_model.cpu_jiffies())`` samples (the hypervisor's steal, :func:`steal_stats`)."""
    per_role = roles(finals, world, steps)
    run = runnable_stats(runnable)
    steal = steal_stats(jiffies or [])
    slips = len(world.get("clock_slips", []))
    misses = int(world.get("dilation_misses", 0)) + sum(
        int(f.get("stats", {}).get("dilation_misses", 0)) for k, f in finals.items()
        if k != "world" and not k.startswith("_") and isinstance(f, dict))
    adaptive = adaptive_stats(world.get("dilation"))
    reasons: list[str] = []
    if timing.get("lockstep"):
        pass  # no deadlines: contention changes no result
    elif timing.get("dilation") is not None:
        if misses:
            ks = f"K={timing['dilation']:g} is" if adaptive is None else \
                f"K (adaptive, {adaptive['k_start']:g} to {adaptive['k_max']:g}) was at times"
            reasons.append(f"{misses} messages came after their wall-clock window though on time on the emulated "
                           f"clock: {ks} too small for this host")
        if slips:
            reasons.append(f"{slips} clock slips (the world's step overran K x T_pkt of wall time)")
    else:
        if slips:
            reasons.append(f"{slips} clock slips (a step overran its T_pkt)")
        if steal["share"] is not None and steal["share"] > STEAL_MAX:
            reasons.append(f"the hypervisor took {100 * steal['share']:.1f} % of the host's CPU time during the run "
                           f"(steal; {steal['steps_high']} steps above {100 * STEAL_STEP_HIGH:g} %): the deadlines "
                           f"measured it")
        if run["mean"] is not None and run["mean"] > cores:
            reasons.append(f"{run['mean']:g} runnable processes on average on {cores} cores: processes waited for "
                           f"a core, and the deadlines measured that wait")
        for name, r in per_role.items():
            if r["stretch"] is not None and r["cpu_ms"] >= MIN_CPU_MS and r["stretch"] > STRETCH_MAX:
                reasons.append(f"{name}: its step's work took {r['wall_ms']:g} ms of wall time for {r['cpu_ms']:g} ms "
                               f"of CPU ({r['stretch']:g}x: it waited for a core)")
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = None
    return {**timing, "faithful": not reasons, "reasons": reasons, "roles": per_role, "cores": cores,
            "runnable": run, "steal": steal,
            "runnable_per_core": round(run["mean"] / cores, 3) if run["mean"] is not None else None,
            "clock_slips": slips, "dilation_misses": misses,
            "ul_in_grace": int(finals.get("channel", {}).get("stats", {}).get("ul_in_grace", 0)), "load_avg": load,
            "time_dilation": dilation, "adaptive": adaptive, "warnings": list(warnings or [])}


def badge(timing: dict | None) -> str | None:
    """One line for a summary table: whether the run's timing was faithful, and why not."""
    if not timing or "faithful" not in timing:
        return None
    k = timing.get("dilation")
    a = timing.get("adaptive")
    ks = f"K={k:g}" if not a or a["k_max"] == a["k_start"] else f"K={a['k_start']:g}-{a['k_max']:g} adaptive"
    head = f"faithful ({ks})" if timing["faithful"] and k is not None else "faithful" if timing["faithful"] \
        else "NOT FAITHFUL (overloaded): " + "; ".join(timing["reasons"])
    return head
