"""The paper's claims tested on the reproduction's stored cells, one verdict per claim.

``data``: per sweep name (``reproduce/<part>/<group>``) its completed cells as dicts (config
fields, ``tnct``, and per part ``step_ms`` or the service-mode counts), plus
``reproduce/training/runs`` (the training part's evaluations). Every claim is tested on paired
per-seed differences (:func:`services.experiments.stats.paired_by_seed`) with the one ``holds``
rule (:func:`services.experiments.stats.holds`): "≥" holds when the paired mean is ≥ 0 or its
95 % interval reaches 0, ">" (``strict``) when the interval is above 0.

Controllers without communication run once per map, N and seed (their sweep has r_ch = 0); the
verdicts use that value at every r_ch and in both settings.
"""
from __future__ import annotations

import numpy as np

from services.experiments.grids import SETTINGS
from services.experiments.stats import holds, mean_ci95, paired_by_seed


def by_seed(rows: list[dict], *keys) -> dict:
    """``{(row[k] for k in keys): {seed: row}}``."""
    d: dict = {}
    for r in rows:
        d.setdefault(tuple(r[k] for k in keys), {})[r["seed"]] = r
    return d


def _pair(a: dict, b: dict, field: str = "tnct") -> dict | None:
    """Paired difference of two {seed: row} maps on ``field``, over their common seeds (None below 2)."""
    return paired_by_seed({s: r[field] for s, r in a.items()}, {s: r[field] for s, r in b.items()})


def _strict(p: dict) -> dict:
    return {**p, "better": holds(p, strict=True)}


def tnct_table(data: dict, setting: str) -> dict:
    """(controller, map, agents, rch) -> {seed: tnct}; channel-free controllers copied to every r_ch."""
    comm = data.get(f"reproduce/tnct/{setting}", [])
    free = data.get("reproduce/tnct/free", [])
    rchs = sorted({r["rch"] for r in comm}) or [0.0]
    t: dict = {}
    for r in comm:
        t.setdefault((r["controller"], r["map"], r["agents"], r["rch"]), {})[r["seed"]] = r["tnct"]
    for r in free:
        for x in rchs:
            t.setdefault((r["controller"], r["map"], r["agents"], x), {})[r["seed"]] = r["tnct"]
    return t


def local_lines(data: dict, runs: list[dict]) -> dict[str, dict]:
    """{seed: TNCT} of the local-only lines on the training part's evaluation seeds: the baselines
    sweep, ``local-gru`` falling back to the trainer's own evaluation of it on the same seeds."""
    bl = by_seed(data.get("reproduce/training/baselines", []), "controller")
    lines = {c: {s: r["tnct"] for s, r in bl.get((c,), {}).items()} for c in ("local-gru", "local-gru-noil")}
    if not lines["local-gru"]:
        lines["local-gru"] = next((t["evals"][-1]["local"] for t in runs if t["evals"]), {})
    return lines


def _pd(t: dict, a: tuple, b: tuple) -> dict | None:
    return paired_by_seed(t[a], t[b]) if a in t and b in t else None


def _c1(t: dict, maps, ns, rchs) -> dict:
    """C1: TNCT rises with r_ch (no significant drop between consecutive r_ch), with diminishing returns."""
    c1 = []
    for m in maps:
        for n in ns:
            ys = [t.get(("hybrid", m, n, x)) for x in rchs]
            if any(y is None for y in ys):
                continue
            ok = all(holds(_pd(t, ("hybrid", m, n, rchs[i + 1]), ("hybrid", m, n, rchs[i])) or
                           {"mean": 0, "ci95": 0}) for i in range(len(rchs) - 1))
            means = [float(np.mean(list(y.values()))) for y in ys]
            half = len(means) // 2
            dim = (means[half] - means[0]) >= (means[-1] - means[half])
            c1.append({"map": m, "agents": n, "means": [round(x, 1) for x in means], "rises": ok,
                       "diminishing": dim})
    return {"cells": c1, "holds": sum(c["rises"] and c["diminishing"] for c in c1), "of": len(c1)}


def _vs(t: dict, cells, other: str, rch_above_0: bool = False) -> list[dict]:
    """Per (map, N, r_ch): hybrid − ``other`` paired, with its "≥" verdict."""
    out = []
    for m, n, x in cells:
        if rch_above_0 and x <= 0:
            continue
        p = _pd(t, ("hybrid", m, n, x), (other, m, n, x))
        if p is not None:
            out.append({"map": m, "agents": n, "rch": x, **p, "holds": holds(p)})
    return out


def tnct_claims(t: dict) -> dict:
    """C1-C3 and the marginal means of one setting's TNCT table."""
    cells = sorted({(m, n, x) for (_, m, n, x) in t})
    maps = sorted({m for m, _, _ in cells})
    ns = sorted({n for _, n, _ in cells})
    rchs = sorted({x for _, _, x in cells})
    v: dict = {"C1": _c1(t, maps, ns, rchs)}
    # C2: hybrid >= odrm-astar at r_ch > 0; the gap by map and by N
    c2 = _vs(t, cells, "odrm-astar", rch_above_0=True)
    gap_map = {m: round(float(np.mean([c["mean"] for c in c2 if c["map"] == m])), 1) for m in maps
               if any(c["map"] == m for c in c2)}
    gap_n = {n: round(float(np.mean([c["mean"] for c in c2 if c["agents"] == n])), 1) for n in ns
             if any(c["agents"] == n for c in c2)}
    v["C2"] = {"cells": c2, "holds": sum(c["holds"] for c in c2), "of": len(c2), "gap_by_map": gap_map,
               "gap_by_agents": gap_n}
    # C3: hybrid never below local (local-gru, astar-plain), every r_ch
    v["C3"] = {}
    for other in ("local-gru", "astar-plain"):
        cs = _vs(t, cells, other)
        v["C3"][other] = {"cells": cs, "holds": sum(c["holds"] for c in cs), "of": len(cs)}
    # marginal means beside the paired verdicts
    v["marginal"] = {f"{c}|{m}|{n}|{x}": [round(a, 2) for a in mean_ci95(list(s.values()))]
                     for (c, m, n, x), s in sorted(t.items()) if len(s) >= 2}
    return v


def runtime_claim(rt: list[dict]) -> dict:
    """C4: per-step time near-linear in N and weak in map size for hybrid; growing with map size for odrm-astar."""
    med: dict = {}
    for r in rt:
        if r.get("step_ms") is not None:
            med.setdefault((r["controller"], r["map"], r["agents"], r["rch"]), []).append(r["step_ms"])
    rows = [{"controller": c, "map": m, "agents": n, "rch": x, "step_ms": round(float(np.median(v)), 2)}
            for (c, m, n, x), v in sorted(med.items())]
    maps = sorted({r["map"] for r in rows}, key=lambda m: (len(m), m))
    ratio, slope = {}, {}
    for c in sorted({r["controller"] for r in rows}):
        if len(maps) == 2:
            nmax = max(r["agents"] for r in rows)
            a = [r["step_ms"] for r in rows if r["controller"] == c and r["map"] == maps[1] and r["agents"] == nmax]
            b = [r["step_ms"] for r in rows if r["controller"] == c and r["map"] == maps[0] and r["agents"] == nmax]
            if a and b:
                ratio[c] = round(float(np.median(a) / np.median(b)), 3)
        pts = [(r["agents"], r["step_ms"]) for r in rows if r["controller"] == c and r["rch"] == max(
            x["rch"] for x in rows) and r["step_ms"] > 0]
        if len({n for n, _ in pts}) >= 2:  # exponent of step time in N (log-log least squares)
            ln = np.log([n for n, _ in pts])
            lt = np.log([t for _, t in pts])
            slope[c] = round(float(np.polyfit(ln, lt, 1)[0]), 3)
    return {"rows": rows, "ratio_second_over_first_map": ratio, "maps": maps, "exponent_in_n": slope}


def ablation_claim(ab: list[dict], af: list[dict]) -> dict:
    """C5: EEM + belief carry the cloud gain; imitation lifts the local floor."""
    c5 = {"hybrid_vs_noeem": [], "local_gru_vs_noil": None}
    by = by_seed(ab, "controller", "rch")
    for x in sorted({r["rch"] for r in ab}):
        p = _pair(by.get(("hybrid", x), {}), by.get(("hybrid-noeem", x), {}))
        if p is not None:
            c5["hybrid_vs_noeem"].append({"rch": x, **_strict(p)})
    byf = by_seed(af, "controller")
    p = _pair(byf.get(("local-gru",), {}), byf.get(("local-gru-noil",), {}))
    if p is not None:
        c5["local_gru_vs_noil"] = _strict(p)
    return c5


def allocator_claim(al: list[dict]) -> list[dict]:
    """C6: greedy UL selection beats round-robin and random-K."""
    by = by_seed(al, "scheduler", "rch")
    c6 = []
    for x in sorted({r["rch"] for r in al}):
        for other in ("round-robin", "random-k", "topk-snr"):
            for ours in ("submodular-ul", "submodular-ul-paper"):
                p = _pair(by.get((ours, x), {}), by.get((other, x), {}))
                if p is not None:
                    c6.append({"rch": x, "greedy": ours, "other": other, **_strict(p)})
    return c6


def _curve(t: dict) -> list[dict]:
    return [{"iteration": e["iteration"], "samples": e["samples"],
             **dict(zip(("mean", "ci95"), (round(x, 2) for x in mean_ci95(list(e["tnct"].values())))))}
            for e in t["evals"]]


def training_claim(data: dict, tr: dict) -> dict:
    """Training (the paper's Fig. 4b): TNCT over cloud training, hybrid vs hybrid-noeem vs the local lines."""
    tv: dict = {"curves": {name: _curve(t) for name, t in tr.items()}, "final": {}}
    lines = local_lines(data, list(tr.values()))
    h = tr.get("hybrid")
    if h and h["evals"]:
        last = h["evals"][-1]
        others = {"local-gru": lines["local-gru"], "local-gru-noil": lines["local-gru-noil"]}
        if tr.get("hybrid-noeem") and tr["hybrid-noeem"]["evals"]:
            others["hybrid-noeem"] = tr["hybrid-noeem"]["evals"][-1]["tnct"]
        for other, vals in others.items():
            p = paired_by_seed(last["tnct"], vals) if vals else None
            if p is not None:
                tv["final"][other] = _strict(p)
        first = h["evals"][0]
        p = paired_by_seed(last["tnct"], first["tnct"])
        if p is not None and len(h["evals"]) > 1:
            tv["gain_first_to_last"] = {"from": first["iteration"], "to": last["iteration"], **p}
    tv["lines"] = {c: [round(x, 2) for x in mean_ci95(list(v.values()))] for c, v in lines.items() if len(v) >= 2}
    tv["cell"] = next((t["cell"] for t in tr.values() if t["cell"]), None)
    tv["done"] = {name: t["done"] for name, t in tr.items()}
    return tv


def service_claim(sv: list[dict]) -> list[dict]:
    """Service-mode spot checks: TNCT service − batch on the same cells, paired by seed."""
    by = by_seed(sv, "controller", "map", "mode")
    cells = []
    for c, m in sorted({(r["controller"], r["map"]) for r in sv}):
        srv, bat = by.get((c, m, "service"), {}), by.get((c, m, "batch"), {})
        p = _pair(srv, bat)
        if p is None:
            continue
        sr = list(srv.values())
        att = sum(r.get("attempted") or 0 for r in sr)
        cells.append({"controller": c, "map": m, **p,
                      "batch_mean": round(float(np.mean([r["tnct"] for r in bat.values()])), 1),
                      "service_mean": round(float(np.mean([r["tnct"] for r in sr])), 1),
                      "deadline_misses": int(sum(r.get("deadline_misses") or 0 for r in sr)),
                      "steps": int(sum(r["steps"] for r in sr)),
                      "lost_deadline_share": round((sum(r.get("lost_deadline") or 0 for r in sr) / att), 4)
                      if att else None})
    return cells


def verdicts(data: dict) -> dict:
    """Every claim's verdict: per setting C1-C3 (``out[setting]``), then C4-C6 (``C4`` for the
    default settings, ``C4_literal`` for the paper-literal ones), training and service."""
    out: dict = {}
    for setting in SETTINGS:
        if data.get(f"reproduce/tnct/{setting}"):  # else that setting's grid was not run
            out[setting] = tnct_claims(tnct_table(data, setting))
    for setting in SETTINGS:
        sfx = "" if setting == "default" else f"_{setting}"
        rt = data.get(f"reproduce/runtime/{setting}", [])
        if rt:
            out[f"C4{sfx}"] = runtime_claim(rt)
        ab = data.get(f"reproduce/ablation/{setting}", [])
        af = data.get("reproduce/ablation/free", [])
        if ab or (af and setting == "default"):  # the channel-free pair belongs to no setting: once
            out[f"C5{sfx}"] = ablation_claim(ab, af)
        al = data.get(f"reproduce/allocator/{setting}", [])
        if al:
            out[f"C6{sfx}"] = allocator_claim(al)
    tr = {t["run"]: t for t in data.get("reproduce/training/runs", [])}
    if tr:
        out["training"] = training_claim(data, tr)
    sv = data.get("reproduce/service/default", [])
    if sv:
        out["service"] = service_claim(sv)
    return out
