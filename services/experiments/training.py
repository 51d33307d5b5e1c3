"""The reproduction's training part: two cloud trainings (``cdc train cloud`` with and without
EEM + belief, in ``<data-dir>/training/<name>``), resumable from their checkpoints (a finished one,
with ``done.json``, is kept), and their evaluations read back for the report.

A training run is not a run config, so it does not go through the sweep store: each is one
process of :func:`train_one` (spawned, one torch and one BLAS thread) whose progress lives in its
own run directory (``state.pt`` checkpoints, ``log.csv``), which is what makes it resumable. Its
baselines (``local-gru``, ``local-gru-noil`` on the evaluation seeds) are a sweep
(:func:`services.experiments.grids.training_plan`).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from services.experiments.grids import TRAIN_RUNS, training_plan
from services.experiments.sweeps import Log, SweepRunner, _quiet

_RUN_ONLY = ("out", "resume", "maps_dir", "threads")  # CloudConfig fields that do not change the result


def _comparable(cfg: dict) -> dict:
    return json.loads(json.dumps({k: v for k, v in cfg.items() if k not in _RUN_ONLY}))


def train_one(fields: dict) -> dict:
    """One cloud training in a fresh process (one torch and one BLAS thread); its console output
    goes to ``train.log`` in its run directory. Writes ``done.json`` when it has finished."""
    import contextlib
    import dataclasses

    from services.runner.threads import one_thread
    from services.train.cloud import CloudConfig, train

    one_thread()
    cfg = CloudConfig(**fields)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    with open(out / "train.log", "a") as f, contextlib.redirect_stdout(f), contextlib.redirect_stderr(f):
        result = train(cfg, progress=False)
    done = {"config": _comparable(dataclasses.asdict(cfg)), "iteration": int(result.get("iteration", -1)),
            "wall_s": round(time.monotonic() - t0, 1)}
    (out / "done.json").write_text(json.dumps(done, indent=1))
    return done


def _to_run(name: str, fields: dict, out: Path, log: Log) -> dict | None:
    """The fields to train ``name`` with (``resume`` set from its checkpoint), or None when it finished earlier."""
    import dataclasses

    from services.train.cloud import CloudConfig

    cfg = CloudConfig(**fields)
    want = _comparable(dataclasses.asdict(cfg))
    have = None
    for f in ("done.json", "config.json"):
        if (out / f).is_file():
            d = json.loads((out / f).read_text())
            have = _comparable(d["config"] if f == "done.json" else d)
            break
    if have is not None and have != want:
        raise ValueError(f"--data-dir: {out} already holds a {name} training with other settings "
                         f"(other flags than this run's); use another --data-dir")
    if (out / "done.json").is_file():
        d = json.loads((out / "done.json").read_text())
        log(f"reproduce/training/{name}: finished earlier (iteration {d['iteration']}), kept")
        return None
    resume = (out / "state.pt").is_file()
    log(f"reproduce/training/{name}: {cfg.iterations} iterations"
        f"{' (resuming from its last checkpoint)' if resume else ''}; log in {out / 'train.log'}")
    return dict(fields, resume=resume)


def run_training(runner: SweepRunner, quick: bool = False, seeds: int | None = None, steps: int | None = None,
                 iterations: int | None = None, log: Log = _quiet) -> int:
    """The two cloud trainings (in parallel, at most ``runner.workers``), then the baselines sweep."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    plan = training_plan(quick, seeds, steps, iterations)
    root = Path(runner.data_dir) / "training"
    todo = []
    for name, fields in plan["runs"].items():
        f = _to_run(name, dict(fields, out=str(root / name), maps_dir=runner.maps_dir), root / name, log)
        if f is not None:
            todo.append(f)
    rc = 0
    if todo:
        with ProcessPoolExecutor(min(runner.workers or 2, len(todo)), mp_context=mp.get_context("spawn")) as ex:
            for fields, fut in [(f, ex.submit(train_one, f)) for f in todo]:
                name = Path(fields["out"]).name
                try:
                    d = fut.result()
                except Exception as e:  # noqa: BLE001 - reported per run, the other run still finishes
                    log(f"reproduce/training/{name}: failed ({type(e).__name__}: {e}); see "
                        f"{Path(fields['out']) / 'train.log'}")
                    rc = 1
                    continue
                log(f"reproduce/training/{name}: done at iteration {d['iteration']} in {d['wall_s']:.0f} s")
    return max(rc, runner.run([plan["baselines"]], log=log))


def load_training(data: Path) -> list[dict]:
    """The training part's runs from their ``log.csv``: per evaluation the iteration, samples and
    per-seed TNCT of the network and of ``local-gru`` (``[{"run", "done", "iterations",
    "last_iteration", "cell", "evals": [{"iteration", "samples", "tnct": {seed: v}, "local": {...}}]}]``)."""
    import csv

    runs = []
    for name in TRAIN_RUNS:
        d = data / "training" / name
        if not (d / "log.csv").is_file():
            continue
        cfg = json.loads((d / "config.json").read_text()) if (d / "config.json").is_file() else {}
        seeds = list(cfg.get("eval_seeds", []))
        with open(d / "log.csv") as f:
            rows = list(csv.DictReader(f))
        evals, cell = [], None
        for r in rows:
            keys = [k for k in r if k.startswith("eval_seeds/") and r[k]]
            if not keys:
                continue
            cell = keys[0].split("/", 1)[1]
            got = [float(v) for v in r[keys[0]].split(";")]
            base = [float(v) for v in r[f"local_seeds/{cell}"].split(";")]
            ss = seeds if len(seeds) == len(got) else list(range(len(got)))
            evals.append({"iteration": int(r["iteration"]), "samples": int(r["samples"]),
                          "tnct": dict(zip(ss, got)), "local": dict(zip(ss, base))})
        runs.append({"run": name, "done": (d / "done.json").is_file(), "iterations": int(cfg.get("iterations", 0)),
                     "last_iteration": int(rows[-1]["iteration"]) if rows else -1, "cell": cell, "evals": evals})
    return runs
