"""The run summary (``cdc run --json``, ``GET /experiments/{id}/metrics``) and its time series.

One builder serves batch and service mode so both print the same fields.
"""
from __future__ import annotations

import numpy as np

from services.mapf.grid import Grid

PACKET_KEYS = ("attempted", "delivered", "lost_fbl", "lost_deadline")


def empty_packets() -> dict:
    return {k: 0 for k in PACKET_KEYS}


class Metrics:
    """Composes per-step records into the summary and a per-step series."""

    def __init__(self, cfg, grid: Grid):
        self.cfg = cfg
        self.grid = grid
        self.series: list[dict] = []

    def add(self, rec) -> None:
        row = {"t": rec.t, "completed": int(rec.info.completed.sum()), "tnct": int(rec.completed_total),
               "moved": int(rec.info.moved.sum())}
        if rec.link is not None:
            row.update(rec.link.counts())
        self.series.append(row)

    def summary(self, env, wall_s: float, extra: dict | None = None) -> dict:
        cfg = self.cfg
        ep = env.episode
        events = dict(ep.event_counts)
        events["waits"] = dict(ep.wait_counts)
        out = {
            "tnct": int(ep.completed),
            "throughput": ep.completed / max(env.t, 1),
            "steps": int(env.t),
            "agents": int(env.n),
            "map": self.grid.name,
            "seed": int(cfg.seed),
            "controller": cfg.controller,
            "mode": cfg.mode,
            "events": events,
            "packets": empty_packets(),
            "wall_s": round(float(wall_s), 6),
        }
        if extra:
            out.update(extra)
        out["config"] = cfg.to_dict()
        return out


def format_summary(s: dict) -> str:
    """The human-readable table ``cdc run`` prints."""
    ev = s["events"]
    lines = [
        f"map {s['map']}  agents {s['agents']}  steps {s['steps']}  seed {s['seed']}  "
        f"controller {s['controller']}  mode {s['mode']}",
        f"  TNCT              {s['tnct']}",
        f"  throughput        {s['throughput']:.3f} tasks/step",
        "  events            " + "  ".join(f"{k} {ev[k]}" for k in ("wall", "vertex", "edge", "blocked", "slip")),
        "  waits             " + "  ".join(f"{k} {v}" for k, v in ev["waits"].items()),
    ]
    p = s.get("packets") or {}
    if p.get("attempted"):
        lines.append("  packets (UL-DL)   " + "  ".join(f"{k} {p[k]}" for k in PACKET_KEYS if k in p))
    if p.get("n_per_rb"):
        links = "  ".join(f"{k.upper()} {p[k]['bits_per_packet']:g} bits/packet, FBL loss {p[k]['fbl_loss']:.3f}"
                          for k in ("ul", "dl") if isinstance(p.get(k), dict) and p[k].get("attempted"))
        lines.append(f"  radio             n {p['n_per_rb']} channel uses/RB (blocklength {p.get('blocklength')})"
                     + (f"  {links}" if links else ""))
    lat = s.get("latency")
    if lat:
        for k, v in lat.items():
            lines.append(f"  latency {k:<9} p50 {v['p50']:.2f}  p90 {v['p90']:.2f}  p99 {v['p99']:.2f}  "
                         f"max {v['max']:.2f} ms")
    if "deadline_misses" in s:
        lines.append(f"  deadline misses   {s['deadline_misses']} steps")
    tm = s.get("timing")
    if isinstance(tm, dict) and "faithful" in tm:  # never a result computed under overload shown as if not
        from services.runner.timing_report import badge

        lines.append(f"  timing            {badge(tm)}")
        r = tm.get("runnable") or {}
        roles = "  ".join(f"{k} {v['cpu_ms']:g}/{v['wall_ms']:g}" for k, v in (tm.get("roles") or {}).items())
        st = tm.get("steal") or {}
        steal = f"  steal {100 * st['share']:.1f} % (max {100 * st['max']:.0f} % in a step)" \
            if st.get("share") is not None else ""
        lines.append(f"  contention        runnable {r.get('mean')} on {tm.get('cores')} cores{steal}  "
                     f"cpu/wall ms per step: {roles}")
        ad = tm.get("adaptive")
        if ad:
            lines.append(f"  dilation          K {ad['k_start']:g} -> max {ad['k_max']:g}, mean {ad['mean_k']:g}, "
                         f"last {ad['k_final']:g} (rose {ad['raised']}x, fell {ad['lowered']}x; wall load p90 "
                         f"{ad['wall_load']['p90']:g}, max {ad['wall_load']['max']:g})")
    lines.append(f"  wall              {s['wall_s']:.3f} s")
    return "\n".join(lines)


def percentiles_ms(samples_s) -> dict:
    a = np.asarray(samples_s, dtype=np.float64) * 1e3
    if a.size == 0:
        return {"p50": 0.0, "p90": 0.0, "p99": 0.0, "max": 0.0}
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {"p50": round(float(p50), 3), "p90": round(float(p90), 3), "p99": round(float(p99), 3),
            "max": round(float(a.max()), 3)}
