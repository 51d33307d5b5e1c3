"""``cdc bench plan``: ``hybrid-plan`` against ``local-gru`` and the cloud baselines at an equal DL budget.

Every run is a real batch episode (FBL channel, stochastic kernel), every variant on the same
seeds, so each claim is tested on per-seed (paired) differences with 95 % t-intervals
(:mod:`services.experiments.stats`). The variants (:data:`VARIANTS`), each a run-config cell:

- ``local-gru``: no cloud, once per map × N × seed; its TNCT is the r_ch-0 column of every r_ch.
- ``hybrid-plan`` (every r_ch, 0 included: there it must equal ``local-gru``), ``hybrid-plan-snr``
  (r_ch 0.25 and 0.5 only: the allocation ablation), ``pibt``, ``pibt+local-gru`` (``pibt`` with
  ``local = local-gru`` and intent ULs) and ``odrm-astar``: every cloud variant under the radio
  ``hybrid-plan`` ships with (``dl_budget = "binding"``, C_DL = min(K_o, round(0.25 N))), so the
  comparison is at an equal DL budget; the baselines at r_ch > 0 only.
- ``hybrid-plan-scatter`` (r_ch 0.5, 0.75 and 1 only: below, C_DL = K_o grants every candidate
  and it equals ``hybrid-plan``): the ablation of clustered DLs (``plan_on_belief`` step 3b).
- ``pibt-full-dl``: ``pibt`` under ``dl_budget = "k_o"`` (C_DL = K_o, the project's default radio),
  the labelled full-DL reference (not a must-reach baseline).

Runner: the cells go through :class:`services.experiments.sweeps.SweepRunner` (the sweep store of
a data directory). A cell already completed in any ``bench-plan/`` sweep of the store is never
run again, whatever subset of the grid an earlier run had, so the grid can be filled piece by
piece (``--maps``, ``--agents``, ``--rch``, ``--seeds``, ``--only``) and reported whole. The
report (:func:`report`) names every cell of the requested grid that has no stored result, and a
verdict over cells that were not run is "undecided", never met.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from services.experiments.stats import holds, mean_ci95, paired_diff
from services.experiments.sweeps import Log, SweepRunner, _quiet, as_sweeps, stored_cells

PLAN_MAPS = ("random-32-32-20", "random-64-64-20", "maze-32-32-4", "den312d", "empty-48-48")
PLAN_AGENTS = (64, 128, 256)
PLAN_RCH = (0.0, 0.25, 0.5, 0.75, 1.0)
SNR_RCH = (0.25, 0.5)  # where the allocation ablation runs
SCATTER_RCH = (0.5, 0.75, 1.0)  # where the clustering ablation can differ (C_DL < K_o)
ABLATION_RCH = {"hybrid-plan-snr": SNR_RCH, "hybrid-plan-scatter": SCATTER_RCH}
# each ablation's report: (variant, report key, hybrid-plan's name there, the ablation's, verdict line, table title)
ABLATIONS = (
    ("hybrid-plan-snr", "allocator", "score", "snr", "score DL vs SNR DL at r_ch 0.25 / 0.5 (paired)",
     "DL allocation: score (hybrid-plan) vs SNR rank (hybrid-plan-snr), same binding budget"),
    ("hybrid-plan-scatter", "clustering", "clustered", "scatter",
     "clustered DLs vs scattered (hybrid-plan vs hybrid-plan-scatter) at r_ch 0.5 / 0.75 / 1 (paired)",
     "Clustered DLs (hybrid-plan) vs scattered (hybrid-plan-scatter, step 3b off), same binding budget"),
)
BINDING = {"dl_budget": "binding"}  # hybrid-plan's shipped radio: every cloud variant runs under it
# variant -> its run-config fields (beside map, agents, seed, rch, steps)
VARIANTS = {
    "local-gru": {"controller": "local-gru"},
    "hybrid-plan": {"controller": "hybrid-plan", "ul_content": "intents", "radio": BINDING},
    "hybrid-plan-snr": {"controller": "hybrid-plan-snr", "ul_content": "intents", "radio": BINDING},
    "hybrid-plan-scatter": {"controller": "hybrid-plan-scatter", "ul_content": "intents", "radio": BINDING},
    "pibt": {"controller": "pibt", "radio": BINDING},
    "pibt+local-gru": {"controller": "pibt", "local": "local-gru", "ul_content": "intents", "radio": BINDING},
    "odrm-astar": {"controller": "odrm-astar", "radio": BINDING},
    "pibt-full-dl": {"controller": "pibt", "radio": {"dl_budget": "k_o"}},
}
BASELINES = ("pibt", "pibt+local-gru", "odrm-astar")  # the must-reach "hybrid-plan >= each" baselines
HP_FAMILY = ("hybrid-plan", "hybrid-plan-snr", "hybrid-plan-scatter")  # the variants --onboard moves to other edges
ODRM_LAST = ("odrm-astar",)  # run after every other variant (its budget is being changed on another branch)
PREFIX = "bench-plan/"


def odrm_budget_fields() -> dict:
    """odrm-astar's plan budget, set explicitly on its cells: the RunConfig defaults of its budget
    fields (the expansion-count budget), so a cell run under the wall-clock budget never stands in."""
    import dataclasses

    from services.runner.config import RunConfig

    return {f.name: f.default for f in dataclasses.fields(RunConfig) if f.name.startswith("odrm_")}


def jobs(maps, agents, rchs, seeds, steps: int, only=None, odrm: dict | None = None,
         onboard: str | None = None) -> list[dict]:
    """The grid's episodes: ``{"variant", "cell"}`` (``cell``: RunConfig fields), odrm-astar's last.
    ``odrm``: the odrm-astar cells' plan-budget fields (default :func:`odrm_budget_fields`).
    ``onboard``: the on-board controller under the ``hybrid-plan`` variants (their cells gain
    ``local``; None: hybrid-plan's own, ``local-gru``); the baselines and ``local-gru`` stay as they are,
    so one store holds both and each report pairs on the same baseline episodes."""
    if onboard is not None:
        from services.runner.controllers import CONTROLLERS

        if onboard in CONTROLLERS and CONTROLLERS[onboard].edge is CONTROLLERS["hybrid-plan"].edge:
            onboard = None  # hybrid-plan's own edges: its stored cells (local unset), not a second run of them
    out = []
    for v, fields in VARIANTS.items():
        if only is not None and v not in only:
            continue
        if onboard is not None and v in HP_FAMILY:
            fields = {**fields, "local": onboard}
        for m in maps:
            for n in agents:
                if v == "local-gru":
                    rs = [0.0]
                elif v == "hybrid-plan":
                    rs = list(rchs)
                elif v in ABLATION_RCH:
                    rs = [r for r in rchs if r in ABLATION_RCH[v]]
                else:
                    rs = [r for r in rchs if r > 0]
                for r in rs:
                    for s in seeds:
                        cell = {"map": m, "agents": int(n), "seed": int(s), "rch": float(r), "steps": int(steps),
                                **fields}
                        if v == "odrm-astar":
                            cell.update(odrm_budget_fields() if odrm is None else odrm)
                        out.append({"variant": v, "cell": cell})
    out.sort(key=lambda j: j["variant"] in ODRM_LAST)
    return out


def _frozen(d: dict) -> str:
    return json.dumps(d, sort_keys=True)


def _sweep_name(sw: dict) -> str:
    ctrls = sw["grid"].get("controller") or [sw["base"]["controller"]]
    spec = hashlib.sha256(_frozen({"grid": sw["grid"], "base": sw["base"]}).encode()).hexdigest()[:12]
    return f"{PREFIX}{'+'.join(ctrls)}/{spec}"


def _result(cell: dict) -> dict:
    """A stored cell's result: TNCT, wall time, the cloud's per-plan timing and the packet counts."""
    s = cell.get("summary") or {}
    res = {"tnct": int(cell["tnct"]), "wall_s": round(float(s.get("wall_s", 0.0)), 3)}
    cloud = s.get("cloud") or {}
    timing = cloud.get("hybrid_plan") if isinstance(cloud.get("hybrid_plan"), dict) else (
        cloud if "plan_ms_p50" in cloud else
        next((v for v in cloud.values() if isinstance(v, dict) and "plan_ms_p50" in v), None))
    if timing and "plan_ms_p50" in timing:
        res.update(cloud_ms_p50=timing["plan_ms_p50"], cloud_ms_mean=timing.get("plan_ms_mean"),
                   cloud_ms_p99=timing.get("plan_ms_p99"))
        if "c_dl" in timing:
            res["c_dl"] = timing["c_dl"]
    for link, pk in (s.get("packets") or {}).items():
        if isinstance(pk, dict) and "delivered" in pk:
            res[f"{link}_delivered"] = pk["delivered"]
    return res


def resolved(cell: dict) -> dict:
    """The cell as the store records it: the validated RunConfig with its defaults filled in."""
    from services.runner.config import RunConfig

    return RunConfig.from_dict(cell).validate().to_dict()


def stored_results(data_dir: Path, cells: list[dict]) -> dict[str, dict]:
    """Per wanted cell (frozen): its result, from any completed cell of any ``bench-plan/`` sweep
    whose stored (resolved) config records every field the cell sets and equals the cell's resolved
    config on the fields it records (a default that did not exist yet when a cell ran is not
    assumed; a field the bench sets, such as odrm-astar's budget, must be on record)."""
    want = {_frozen(c): (set(c), resolved(c)) for c in cells}
    index: dict[tuple, dict[str, str]] = {}  # stored field set -> resolved key -> wanted frozen cell
    out = {}
    for sweep_cells in stored_cells(Path(data_dir), PREFIX, summary=True).values():
        for c in sweep_cells:
            if c["status"] != "completed":
                continue
            fields = tuple(sorted(c["config"]))
            if fields not in index:  # a field the cell sets must be recorded (a run from before it existed differs)
                index[fields] = {_frozen({f: r.get(f) for f in fields}): k for k, (given, r) in want.items()
                                 if given <= set(fields)}
            k = index[fields].get(_frozen({f: c["config"][f] for f in fields}))
            if k is not None and k not in out:
                out[k] = _result(c)
    return out


def run_plan(js: list[dict], runner: SweepRunner, log: Log = _quiet, run: bool = True) -> tuple[int, dict[str, dict]]:
    """Run the jobs whose cells are not stored yet (odrm-astar's last); (1 if a cell did not
    complete else 0, results by frozen cell). ``run=False``: report what the store holds."""
    cells = [j["cell"] for j in js]
    before = stored_results(runner.data_dir, cells)
    todo = [j for j in js if _frozen(j["cell"]) not in before]
    log(f"{len(js)} episodes, {len(js) - len(todo)} stored, {len(todo)} to run")
    rc = 0
    if run and todo:
        for group in ([j for j in todo if j["variant"] not in ODRM_LAST], [j for j in todo if j["variant"] in ODRM_LAST]):
            if group:
                rc |= runner.run(as_sweeps([j["cell"] for j in group], _sweep_name), log=log, skip_complete=True)
    got = stored_results(runner.data_dir, cells) if run and todo else before
    return (1 if rc or (run and len(got) < len({_frozen(c) for c in cells})) else 0), got


# ---------------------------------------------------------------------- the report
def _stats(vals) -> dict:
    m, h = mean_ci95(vals)
    return {"mean": m, "ci95": h, "per_seed": [int(v) for v in vals]}


class _Table:
    """Per (variant, map, N, r_ch): ``{seed: result}``."""

    def __init__(self, js, results):
        self.by: dict[tuple, dict[int, dict]] = {}
        self.wanted: dict[tuple, list[int]] = {}
        for j in js:
            c = j["cell"]
            k = (j["variant"], c["map"], c["agents"], c["rch"])
            self.wanted.setdefault(k, []).append(c["seed"])
            r = results.get(_frozen(c))
            if r is not None:
                self.by.setdefault(k, {})[c["seed"]] = r

    def tn(self, v, m, n, r) -> dict[int, int]:
        return {s: x["tnct"] for s, x in self.by.get((v, m, n, r), {}).items()}

    def complete(self, v, m, n, r) -> bool:
        want = self.wanted.get((v, m, n, r))
        return bool(want) and set(want) <= set(self.by.get((v, m, n, r), {}))

    def missing(self) -> list[dict]:
        out = []
        for (v, m, n, r), seeds in self.wanted.items():
            lack = sorted(set(seeds) - set(self.by.get((v, m, n, r), {})))
            if lack:
                out.append({"variant": v, "map": m, "agents": n, "rch": r, "seeds": lack})
        return out


def _paired(a: dict[int, int], b: dict[int, int], seeds) -> dict | None:
    """Paired a − b over the seeds both hold; None when either lacks a requested seed."""
    if not all(s in a and s in b for s in seeds) or len(seeds) < 2:
        return None
    return paired_diff([a[s] for s in seeds], [b[s] for s in seeds])


def _rows(t: _Table, m, n, rchs, seeds) -> list[dict]:
    rows = []
    local = t.tn("local-gru", m, n, 0.0)
    for r in rchs:
        hp = t.tn("hybrid-plan", m, n, r)
        row = {"map": m, "agents": n, "rch": r}
        if t.complete("local-gru", m, n, 0.0):
            row["local-gru"] = _stats([local[s] for s in seeds])
        if t.complete("hybrid-plan", m, n, r):
            row["hybrid-plan"] = _stats([hp[s] for s in seeds])
            row["vs_local-gru"] = _paired(hp, local, seeds)
        for v in (*BASELINES, "pibt-full-dl", *ABLATION_RCH):
            if t.complete(v, m, n, r):
                vv = t.tn(v, m, n, r)
                row[v] = _stats([vv[s] for s in seeds])
                row[f"vs_{v}"] = _paired(hp, vv, seeds)
        cms = [x["cloud_ms_p50"] for x in t.by.get(("hybrid-plan", m, n, r), {}).values() if "cloud_ms_p50" in x]
        if cms and "hybrid-plan" in row:
            row["hybrid-plan_cloud_ms_p50"] = float(np.median(cms))
        if len(row) > 3:
            rows.append({k: v for k, v in row.items() if v is not None})
    return rows


def _line(rows: list[dict], rchs) -> dict | None:
    """One map × N line of hybrid-plan over r_ch: rises (every consecutive paired step ≥ 0 in the
    ``holds`` sense and r_ch 1 significantly above r_ch 0) and diminishing returns (mean gain over
    r_ch 0 → 0.5 ≥ gain over 0.5 → 1). Needs every r_ch of the full range."""
    by = {r["rch"]: r for r in rows if "hybrid-plan" in r}
    if any(x not in by for x in PLAN_RCH):
        return None
    per = {x: by[x]["hybrid-plan"]["per_seed"] for x in PLAN_RCH}
    steps = [paired_diff(per[b], per[a]) for a, b in zip(PLAN_RCH, PLAN_RCH[1:])]
    end = paired_diff(per[1.0], per[0.0])
    mean = {x: by[x]["hybrid-plan"]["mean"] for x in PLAN_RCH}
    first, second = mean[0.5] - mean[0.0], mean[1.0] - mean[0.5]
    return {"means": [round(mean[x], 2) for x in PLAN_RCH], "steps": steps, "end": end,
            "rises": all(holds(s) for s in steps) and holds(end, strict=True),
            "gain_first_half": first, "gain_second_half": second, "diminishing": first >= second}


def _verdict(ok: int, total: int, needed: int, missing: int, unit: str = "cells") -> str:
    """``needed`` of ``total`` cells (or lines) must pass; ``missing`` of them have no result."""
    if ok >= needed:
        return "met"
    if ok + missing < needed:
        return "not met"
    return f"undecided ({missing} {unit} not run)"


def _odrm_budget(js) -> dict | None:
    """odrm-astar's plan-budget fields as its cells resolve them (the wall-clock ``tau_ms`` and any
    expansion-budget field a RunConfig has), None when no odrm-astar cell is in the grid."""
    cell = next((j["cell"] for j in js if j["variant"] == "odrm-astar"), None)
    if cell is None:
        return None
    r = resolved(cell)
    return {k: v for k, v in r.items() if k.startswith("odrm_") or (k == "tau_ms" and r.get("odrm_budget") == "wall")}


def report(js: list[dict], results: dict, maps, agents, rchs, seeds, onboard: str | None = None) -> dict:
    """Per cell the means and the paired differences, the map × N lines over r_ch, the allocator
    pairs, hybrid-plan's cloud time at N = 256, r_ch = 1, the must-reach verdicts over the cells
    run and the cells of the requested grid that have no result."""
    t = _Table(js, results)
    seeds = list(seeds)
    out = {"steps": js[0]["cell"]["steps"] if js else None, "channel": "fbl", "seeds": seeds,
           "hybrid-plan on board": onboard or "local-gru",
           "radio": {"cloud variants": BINDING, "pibt-full-dl": VARIANTS["pibt-full-dl"]["radio"]},
           "odrm": _odrm_budget(js),
           "grid": [], "lines": [], "allocator": [], "clustering": [], "timing": {}, "verdicts": {},
           "missing": t.missing()}
    for m in maps:
        for n in agents:
            rows = _rows(t, m, n, rchs, seeds)
            out["grid"] += rows
            ln = _line(rows, rchs)
            if ln:
                out["lines"].append({"map": m, "agents": n, **ln})
            for r in rows:
                for v, key, ours, other, _, _ in ABLATIONS:
                    if f"vs_{v}" in r:
                        out[key].append({"map": m, "agents": n, "rch": r["rch"], ours: r["hybrid-plan"],
                                         other: r[v], f"vs_{other}": r[f"vs_{v}"]})
            if 1.0 in rchs and n == 256:
                d = [x for x in t.by.get(("hybrid-plan", m, 256, 1.0), {}).values() if "cloud_ms_p50" in x]
                if d:
                    out["timing"][m] = {"cloud_ms_p50": float(np.median([x["cloud_ms_p50"] for x in d])),
                                        "cloud_ms_p99": float(np.median([x["cloud_ms_p99"] for x in d])),
                                        "episodes": len(d)}
    out["verdicts"] = _verdicts(out, t, maps, agents, rchs, seeds)
    return out


def _ablation(pairs: list[dict], key: str, ours: str, other: str, want: int) -> dict:
    """An ablation's paired counts over the cells run: ``ours`` significantly above ``other``, at least
    equal, ahead in mean; ``want`` cells were asked for."""
    return {f"{ours} significantly above": f"{sum(holds(a[key], strict=True) for a in pairs)}/{len(pairs)} cells run",
            f"{ours} >= {other}": f"{sum(holds(a[key]) for a in pairs)}/{len(pairs)}",
            "mean difference above 0": f"{sum(a[key]['mean'] > 0 for a in pairs)}/{len(pairs)}",
            "missing": want - len(pairs)}


def _verdicts(out, t: _Table, maps, agents, rchs, seeds) -> dict:
    v = {}
    grid = {(r["map"], r["agents"], r["rch"]): r for r in out["grid"]}
    cells = [(m, n, r) for m in maps for n in agents for r in rchs]
    pos = [c for c in cells if c[2] >= 0.25]

    def count(keys, key, test):
        have = [grid[c][key] for c in keys if c in grid and key in grid[c]]
        return sum(test(p) for p in have), len(keys) - len(have)

    ok, miss = count(cells, "vs_local-gru", holds)
    eq0 = [c for c in cells if c[2] == 0]
    ok0, miss0 = count(eq0, "vs_local-gru", lambda p: p["mean"] == 0 and p["tied"] == p["seeds"])
    v["hybrid-plan >= local-gru in every cell"] = {
        "holds": f"{ok}/{len(cells) - miss} cells run", "missing": miss,
        "equal at r_ch 0": f"{ok0}/{len(eq0) - miss0} cells run (every seed tied)",
        "verdict": "not met" if ok < len(cells) - miss or ok0 < len(eq0) - miss0
        else ("met" if not miss else f"undecided ({miss} cells not run)")}
    sig, miss = count(pos, "vs_local-gru", lambda p: holds(p, strict=True))
    need = int(np.ceil(0.9 * len(pos)))
    v["hybrid-plan significantly above local-gru in >= 90 % of cells with r_ch >= 0.25"] = {
        "significant": f"{sig}/{len(pos) - miss} cells run", "needed": f"{need} of {len(pos)}", "missing": miss,
        "verdict": _verdict(sig, len(pos), need, miss)}
    for b in BASELINES:
        ok, miss = count(pos, f"vs_{b}", holds)
        bad = len(pos) - miss - ok
        v[f"hybrid-plan >= {b} in every cell with r_ch >= 0.25"] = {
            "holds": f"{ok}/{len(pos) - miss} cells run", "missing": miss,
            "failing": [f"{m} N={n} r_ch={r:g}" for (m, n, r) in pos if (m, n, r) in grid
                        and f"vs_{b}" in grid[(m, n, r)] and not holds(grid[(m, n, r)][f"vs_{b}"])],
            "verdict": "not met" if bad else ("met" if not miss else f"undecided ({miss} cells not run)")}
    ok, miss = count(pos, "vs_pibt-full-dl", holds)
    v["reference: hybrid-plan (binding DL) >= pibt under dl_budget k_o (C_DL = K_o), r_ch >= 0.25"] = {
        "holds": f"{ok}/{len(pos) - miss} cells run", "missing": miss}
    lines = out["lines"]
    n_lines = len(maps) * len(agents)
    rises = sum(x["rises"] for x in lines)
    dim = sum(x["diminishing"] for x in lines)
    miss = n_lines - len(lines)
    need_dim = int(np.ceil(0.8 * n_lines))  # the issue's 12 of 15
    v["TNCT rises with r_ch in every map x N line"] = {
        "rises": f"{rises}/{len(lines)} lines run", "missing": miss,
        "verdict": "not met" if rises < len(lines) else ("met" if not miss else f"undecided ({miss} lines not run)")}
    v["diminishing returns (gain 0 -> 0.5 >= gain 0.5 -> 1) in >= 80 % of map x N lines (12 of 15)"] = {
        "diminishing": f"{dim}/{len(lines)} lines run", "needed": f"{need_dim} of {n_lines}", "missing": miss,
        "verdict": _verdict(dim, n_lines, need_dim, miss, "lines")}
    for var, key, ours, other, line, _ in ABLATIONS:
        v[line] = _ablation(out[key], f"vs_{other}", ours, other, len([c for c in cells if c[2] in ABLATION_RCH[var]]))
    tm = out["timing"]
    if 256 in agents and 1.0 in rchs:
        worst = max((x["cloud_ms_p50"] for x in tm.values()), default=None)
        miss = len(maps) - len(tm)
        v["hybrid-plan cloud compute per step at N=256, r_ch=1 <= 10 ms p50"] = {
            "per map": {m: round(x["cloud_ms_p50"], 2) for m, x in tm.items()}, "missing maps": miss,
            "verdict": ("not met" if worst is not None and worst > 10 else
                        "met" if worst is not None and not miss else f"undecided ({miss} maps not run)")}
    return v


def _fmt(s: dict | None) -> str:
    return "–" if not s else f"{s['mean']:.1f} ± {s['ci95']:.1f}"


def _fmt_p(p: dict | None) -> str:
    return "–" if not p else f"{p['mean']:+.1f} ± {p['ci95']:.1f} ({p['won']}/{p['seeds']})"


def tables(out: dict) -> str:
    """The report as markdown: the grid, the lines over r_ch, the allocator pairs, the cloud time,
    the verdicts and the missing cells."""
    odrm = out.get("odrm")
    L = [f"TNCT, {out.get('steps')} steps, FBL channel, stochastic kernel, seeds {out['seeds'][0]}–{out['seeds'][-1]} "
         f"({len(out['seeds'])}); mean ± 95 % t-interval; paired = hybrid-plan − other (mean ± 95 %, seeds hybrid-plan "
         "won). Every cloud variant under dl_budget binding (C_DL = min(K_o, round(0.25 N))); pibt-full-dl: pibt under "
         f"dl_budget k_o (C_DL = K_o)." + (f" odrm-astar's plan budget (its RunConfig fields): {odrm}." if odrm else "")
         + (f" hybrid-plan's edges run {out['hybrid-plan on board']} (--onboard), not its own local-gru."
            if out.get("hybrid-plan on board", "local-gru") != "local-gru" else ""),
         "",
         "| map | N | r_ch | hybrid-plan | local-gru | hp − local-gru | hp − pibt | hp − pibt+local-gru | hp − odrm-astar "
         "| hp − pibt-full-dl |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    L += [f"| {r['map']} | {r['agents']} | {r['rch']:g} | {_fmt(r.get('hybrid-plan'))} | {_fmt(r.get('local-gru'))} | "
          f"{_fmt_p(r.get('vs_local-gru'))} | {_fmt_p(r.get('vs_pibt'))} | {_fmt_p(r.get('vs_pibt+local-gru'))} | "
          f"{_fmt_p(r.get('vs_odrm-astar'))} | {_fmt_p(r.get('vs_pibt-full-dl'))} |" for r in out["grid"]]
    base = [r for r in out["grid"] if r["rch"] > 0 and any(k in r for k in (*BASELINES, "pibt-full-dl"))]
    if base:
        L += ["", "Baselines' TNCT (mean ± 95 %)", "| map | N | r_ch | pibt | pibt+local-gru | odrm-astar | pibt-full-dl |",
              "|---|---|---|---|---|---|---|"]
    L += [f"| {r['map']} | {r['agents']} | {r['rch']:g} | {_fmt(r.get('pibt'))} | {_fmt(r.get('pibt+local-gru'))} | "
          f"{_fmt(r.get('odrm-astar'))} | {_fmt(r.get('pibt-full-dl'))} |" for r in base]
    if out["lines"]:
        L += ["", "hybrid-plan over r_ch (means at r_ch 0 / 0.25 / 0.5 / 0.75 / 1; rises: every step ≥ 0 and r_ch 1 "
              "significantly above r_ch 0)", "| map | N | means | gain 0→0.5 | gain 0.5→1 | rises | diminishing |",
              "|---|---|---|---|---|---|---|"]
        L += [f"| {x['map']} | {x['agents']} | {' / '.join(f'{m:.1f}' for m in x['means'])} | "
              f"{x['gain_first_half']:+.1f} | {x['gain_second_half']:+.1f} | {'yes' if x['rises'] else 'no'} | "
              f"{'yes' if x['diminishing'] else 'no'} |" for x in out["lines"]]
    for _, key, ours, other, _, title in ABLATIONS:
        if out.get(key):
            L += ["", title, f"| map | N | r_ch | {ours} | {other} | {ours} − {other} |", "|---|---|---|---|---|---|"]
            L += [f"| {a['map']} | {a['agents']} | {a['rch']:g} | {_fmt(a[ours])} | {_fmt(a[other])} | "
                  f"{_fmt_p(a[f'vs_{other}'])} |" for a in out[key]]
    if out["timing"]:
        L += ["", "hybrid-plan cloud compute per step (plan_ms, median over episodes of the per-episode p50 / p99), "
              "N = 256, r_ch = 1", "| map | p50 ms | p99 ms | episodes |", "|---|---|---|---|"]
        L += [f"| {m} | {x['cloud_ms_p50']:.2f} | {x['cloud_ms_p99']:.2f} | {x['episodes']} |"
              for m, x in out["timing"].items()]
    L += ["", "Must-reach verdicts (over the cells run; a verdict that needs cells not run is undecided)"]
    for k, val in out["verdicts"].items():
        L.append(f"- {k}: " + "; ".join(f"{a}: {b}" for a, b in val.items() if a != "failing" or b))
    miss = out["missing"]
    if miss:
        by: dict[str, dict] = {}
        for x in miss:
            by.setdefault(x["variant"], {}).setdefault((x["map"], x["agents"]), set()).add(x["rch"])
        L += ["", f"Missing ({len(miss)} variant × map × N × r_ch cells without every seed's result)"]
        for var, d in by.items():
            L.append(f"- {var}: " + "; ".join(f"{m} N={n} r_ch {','.join(f'{r:g}' for r in sorted(rs))}"
                                              for (m, n), rs in d.items()))
    else:
        L += ["", "Missing: none (every cell of the requested grid ran)"]
    return "\n".join(L)
