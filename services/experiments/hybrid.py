"""``cdc bench hybrid``: the paper's method against its baselines under the same FBL channel.

Every run is a real batch episode (128 steps, stochastic kernel, FBL channel), every controller
on the same seeds, so each claim is tested on per-seed (paired) differences beside the marginal
means with 95 % t-intervals. The parts' episodes are :func:`services.experiments.grids.hybrid_jobs`.

Runner: the episodes are run configs, so they go through the one runner
(:class:`services.experiments.sweeps.SweepRunner`: the sweep store of a data directory, the pool
or Ray). :func:`run_hybrid` packs them into sweeps named ``bench-hybrid/<controllers>/<weights>/<spec>``
(the cloud checkpoint's SHA-256 prefix in the name, so a new checkpoint runs new cells and a rerun
with the same one resumes: completed cells are never run twice). Each cell's result is read back
from its stored summary: TNCT, the UL/DL packet counts and the cloud's own per-plan timing
(``hybrid``: the whole ``plan`` call, context build included; ``odrm-astar``: its ``plan_ms``).
The ``CDC_HYBRID*_WEIGHTS`` checkpoints reach pool workers through the environment; Ray workers
get only the shipped checkpoints, so a run with those variables set is refused on Ray.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from services.experiments.grids import BENCH_MAPS, CELL_FIELDS, GATE_RCH, TIMING_MAPS
from services.experiments.stats import holds, mean_ci95, paired_diff
from services.experiments.sweeps import Log, SweepRunner, _quiet, as_sweeps, stored_cells

WEIGHT_ENV = (("hybrid", "CDC_HYBRID_WEIGHTS"), ("hybrid-noeem", "CDC_HYBRID_NOEEM_WEIGHTS"))


def _sha(path: str) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def checkpoints(needed=("hybrid", "hybrid-noeem")) -> dict:
    """The cloud checkpoints the runs use (the shipped ones, or the ``CDC_HYBRID*_WEIGHTS`` files)."""
    from cloud_server.hybrid import WEIGHTS_DIR

    out = {}
    for name, env in WEIGHT_ENV:
        p = os.environ.get(env) or str(WEIGHTS_DIR / f"{name}.npz")
        if not os.path.isfile(p):
            if name in needed or (name == "hybrid" and "hybrid-snr" in needed):
                raise FileNotFoundError(f"{name}: cloud checkpoint {p} not found (cdc train cloud makes one)")
            continue
        out[name] = p
    if "hybrid" in out:
        out["hybrid-snr"] = out["hybrid"]
    return out


def cell_key(job: dict, ckpt: dict) -> str:
    """What a job's result depends on: its cell, seed and budgets, and the checkpoint's SHA-256."""
    k = {x: job.get(x) for x in CELL_FIELDS}
    k["weights"] = _sha(ckpt[job["controller"]]) if job["controller"] in ckpt else None
    if job.get("channel", "fbl") != "fbl":  # FBL keys stay as they were
        k["channel"] = job["channel"]
    return json.dumps(k, sort_keys=True)


def run_cell(job: dict) -> dict:
    """The job as a run config cell (RunConfig fields: ``c_dl`` is the radio's)."""
    cell = {k: job[k] for k in ("map", "agents", "seed", "controller", "rch", "steps")}
    if job.get("c_dl"):
        cell["radio"] = {"c_dl": job["c_dl"]}
    for k in ("tau_ms", "odrm_budget", "odrm_expansions"):
        if job.get(k) is not None:
            cell[k] = job[k]
    if job.get("channel", "fbl") != "fbl":
        cell["channel"] = job["channel"]
    return cell


def _frozen(d: dict) -> str:
    return json.dumps(d, sort_keys=True)


def _sweep_name(sw: dict) -> str:
    ctrls = sw["grid"].get("controller") or [sw["base"]["controller"]]
    spec = hashlib.sha256(_frozen({"grid": sw["grid"], "base": sw["base"]}).encode()).hexdigest()[:12]
    return f"bench-hybrid/{'+'.join(ctrls)}/{sw['tag'] or 'no-weights'}/{spec}"


def hybrid_sweeps(jobs: list[dict], ckpt: dict) -> list[dict]:
    """The jobs as sweeps, each holding exactly its jobs' cells (one sweep per checkpoint)."""
    def tag(j):
        c = j["controller"]
        return _sha(ckpt[c]) if c in ckpt else ""

    tags = {}
    for j in jobs:
        tags[_frozen(run_cell(j))] = tag(j)
    cells = [run_cell(j) for j in jobs]
    return as_sweeps(cells, _sweep_name, tag=lambda c: tags[_frozen(c)])


def _result(cell: dict) -> dict:
    """A stored cell's result: TNCT, the cloud's per-plan timing (ms) and the UL / DL packet counts."""
    s = cell.get("summary") or {}
    res = {"tnct": int(cell["tnct"]), "wall_s": round(float(s.get("wall_s", 0.0)), 3)}
    cloud = s.get("cloud") or {}
    timing = cloud if "plan_ms_p50" in cloud else next(
        (v for v in cloud.values() if isinstance(v, dict) and "plan_ms_p50" in v), None)
    if timing:
        res.update(cloud_ms_p50=timing["plan_ms_p50"], cloud_ms_mean=timing["plan_ms_mean"],
                   cloud_ms_p99=timing["plan_ms_p99"])
    pk = s.get("packets", {})
    for link in ("ul", "dl"):
        if link in pk:
            res[f"{link}_bits_per_packet"] = pk[link]["bits_per_packet"]
            res[f"{link}_fbl_loss"] = pk[link]["fbl_loss"]
            res[f"{link}_delivered"] = pk[link]["delivered"]
    return res


def stored_results(data_dir: Path, sweeps: list[dict]) -> dict[str, dict]:
    """Per run cell (frozen): the result of its completed cell in these sweeps."""
    have = stored_cells(Path(data_dir), "bench-hybrid/", summary=True, names={sw["name"] for sw in sweeps})
    out = {}
    for sw in sweeps:
        fields = set(sw["grid"]) | set(sw["base"])
        for c in have.get(sw["name"], []):
            if c["status"] == "completed":
                out[_frozen({f: c["config"].get(f) for f in fields})] = _result(c)
    return out


def run_hybrid(jobs: list[dict], runner: SweepRunner, ckpt: dict, log: Log = _quiet) -> tuple[int, dict[str, dict]]:
    """Run (or resume) the jobs' sweeps; (1 if a cell did not complete else 0, results by :func:`cell_key`)."""
    if runner.backend == "ray" and any(os.environ.get(env) for _, env in WEIGHT_ENV):
        raise ValueError("--backend: Ray workers get the shipped checkpoints only; unset CDC_HYBRID*_WEIGHTS "
                         "or use the pool")
    sweeps = hybrid_sweeps(jobs, ckpt)
    before = stored_results(runner.data_dir, sweeps)
    todo = sum(_frozen(run_cell(j)) not in before for j in jobs)
    log(f"{len(jobs)} episodes in {len(sweeps)} sweeps, {len(jobs) - todo} stored, {todo} to run")
    rc = runner.run(sweeps, log=log, skip_complete=True) if todo else 0
    got = stored_results(runner.data_dir, sweeps)
    results = {cell_key(j, ckpt): got[_frozen(run_cell(j))] for j in jobs if _frozen(run_cell(j)) in got}
    return (1 if rc or len(results) < len({cell_key(j, ckpt) for j in jobs}) else 0), results


# ---------------------------------------------------------------------- the report
def _stats(vals) -> dict:
    m, h = mean_ci95(vals)
    return {"mean": m, "ci95": h, "per_seed": [int(v) for v in vals]}


class _Table:
    """The results by (part, controller, map, N, r_ch, C_DL, tau): per-seed TNCT lists."""

    def __init__(self, jobs, results, ckpt, seeds):
        self.by: dict[tuple, dict[int, dict]] = {}
        for j in jobs:
            k = (j["part"], j["controller"], j["map"], j["agents"], j["rch"], j.get("c_dl"), j.get("tau_ms"))
            r = results.get(cell_key(j, ckpt))
            if r is not None:
                self.by.setdefault(k, {})[j["seed"]] = r
        self.seeds = seeds

    def tn(self, part, c, m, n, r, c_dl=None, tau=None):
        d = self.by.get((part, c, m, n, r, c_dl, tau))
        return None if d is None else [d[s]["tnct"] for s in self.seeds if s in d]


def _grid_rows(t: _Table, m, n, rchs) -> list[dict]:
    rows = []
    local = t.tn("grid", "local-gru", m, n, 0.0)
    for r in rchs:
        h = t.tn("grid", "hybrid", m, n, r)
        if h is None:
            continue
        row = {"map": m, "agents": n, "rch": r, "hybrid": _stats(h)}
        if local:
            row["local-gru"] = _stats(local)
            row["vs_local"] = paired_diff(h, local)
        for c in ("odrm-astar", "pibt"):
            v = t.tn("grid", c, m, n, r)
            if v:
                row[c] = _stats(v)
                row[f"vs_{c}"] = paired_diff(h, v)
        rows.append(row)
    return rows


def _ablation_and_allocator(t: _Table, jobs, m, n, out: dict) -> None:
    abl_c_dl = next((j.get("c_dl") for j in jobs if j["controller"] == "hybrid-noeem" and j["map"] == m
                     and j["agents"] == n), None)
    ne = t.tn("grid", "hybrid-noeem", m, n, 0.5, abl_c_dl)
    h5 = t.tn("grid", "hybrid", m, n, 0.5, abl_c_dl)
    if ne and h5:
        out["ablation"].append({"map": m, "agents": n, "rch": 0.5, "c_dl": abl_c_dl, "hybrid": _stats(h5),
                                "hybrid-noeem": _stats(ne), "vs_noeem": paired_diff(h5, ne)})
    for r, c_dl in {(x["rch"], x.get("c_dl")) for x in jobs if x["part"] == "allocator" and x["map"] == m
                    and x["agents"] == n}:
        a = t.tn("allocator", "hybrid", m, n, r, c_dl)
        b = t.tn("allocator", "hybrid-snr", m, n, r, c_dl)
        if a and b:
            out["allocator"].append({"map": m, "agents": n, "rch": r, "c_dl": c_dl, "score": _stats(a),
                                     "snr": _stats(b), "vs_snr": paired_diff(a, b)})


def _timing(t: _Table, jobs) -> dict:
    out = {}
    for c in ("hybrid", "odrm-astar"):
        for m in TIMING_MAPS:
            tau = None if c == "hybrid" else max((j.get("tau_ms") or 0.0 for j in jobs if j["part"] == "timing"),
                                                   default=None)
            d = [v for k, vv in t.by.items() if k[1:] == (c, m, 256, 1.0, None, tau) for v in vv.values()
                 if "cloud_ms_p50" in v]
            if d:
                out[f"{c}/{m}"] = {"cloud_ms_p50": float(np.median([x["cloud_ms_p50"] for x in d])),
                                   "cloud_ms_mean": float(np.mean([x["cloud_ms_mean"] for x in d])),
                                   "cloud_ms_p99": float(np.median([x["cloud_ms_p99"] for x in d])),
                                   "episodes": len(d)}
    return out


def _share(rows: list[dict], key: str) -> str:
    return (f"{sum(holds(r[key], strict=True) for r in rows)}/{len(rows)} cells; mean difference above 0 in "
            f"{sum(r[key]['mean'] > 0 for r in rows)}/{len(rows)}")


def _verdicts(out: dict) -> dict:
    v = {}
    g = out["grid"]
    if g:
        gate = [r for r in g if r["rch"] in GATE_RCH and "vs_odrm-astar" in r]
        v["hybrid >= odrm-astar (every map, N, r_ch > 0)"] = \
            f"{sum(holds(r['vs_odrm-astar']) for r in gate)}/{len(gate)} cells"
        loc = [r for r in g if "vs_local" in r]
        v["hybrid >= local-gru (every r_ch incl. 0)"] = f"{sum(holds(r['vs_local']) for r in loc)}/{len(loc)} cells"
    if out["ablation"]:
        v["hybrid > hybrid-noeem at r_ch 0.5 (interval above 0)"] = _share(out["ablation"], "vs_noeem")
    if out["allocator"]:
        v["score > snr DL allocation at r_ch 0.25, 0.5 (interval above 0)"] = _share(out["allocator"], "vs_snr")
    t = out["timing"]
    if "hybrid/random-64-64-20" in t:
        h64 = t["hybrid/random-64-64-20"]["cloud_ms_p50"]
        v["hybrid cloud compute N=256 <= 20 ms (p50, random-64-64-20)"] = f"{h64:.1f} ms"
        if "hybrid/random-32-32-20" in t:
            v["hybrid 64x64 / 32x32 per-step time <= 1.2"] = f"{h64 / t['hybrid/random-32-32-20']['cloud_ms_p50']:.2f}"
        if "odrm-astar/random-64-64-20" in t:
            o = t["odrm-astar/random-64-64-20"]["cloud_ms_p50"]
            v["hybrid <= 1/10 of odrm-astar per step (random-64-64-20, N=256)"] = f"ratio {h64 / max(o, 1e-9):.2f}"
    return v


def report(jobs: list[dict], results: dict, ckpt: dict, seeds) -> dict:
    """The bench's report: per cell the means and the paired differences, the ablation, the
    allocators, the cloud's timing and the verdicts (jobs without a result are left out)."""
    t = _Table(jobs, results, ckpt, seeds)
    cells = sorted({(j["map"], j["agents"]) for j in jobs if j["part"] != "timing"},
                   key=lambda c: (BENCH_MAPS.index(c[0]) if c[0] in BENCH_MAPS else 99, c[1]))
    out = {"steps": jobs[0]["steps"] if jobs else None, "channel": jobs[0].get("channel", "fbl") if jobs else "fbl",
           "seeds": list(seeds), "weights": {k: {"path": v, "sha256_16": _sha(v)} for k, v in ckpt.items()},
           "grid": [], "ablation": [], "allocator": [], "timing": {}, "verdicts": {}}
    rchs = sorted({j["rch"] for j in jobs if j["part"] == "grid" and j["controller"] == "hybrid"})
    for m, n in cells:
        out["grid"] += _grid_rows(t, m, n, rchs)
        _ablation_and_allocator(t, jobs, m, n, out)
    out["allocator"].sort(key=lambda r: (r["map"], r["agents"], r["rch"]))
    out["timing"] = _timing(t, jobs)
    out["verdicts"] = _verdicts(out)
    return out
