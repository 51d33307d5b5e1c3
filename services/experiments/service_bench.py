"""The service-mode soak behind ``cdc bench service``: deadlines met, losses, overhead, memory.

After the soak, two same-machine references: the emulator's floor (the same soak with the
no-work ``stay`` controller, ``floor_steps``) and a bare zenoh fan-out/fan-in round over as
many processes (``ref_rounds``). Soak minus floor is what the controller costs; floor minus
bare round is what the emulator adds to the bus."""
from __future__ import annotations

import dataclasses

import psutil


def on_time(summary: dict) -> float:
    """Fraction of a run's steps in which every deadline was met."""
    return round(1 - summary["deadline_misses"] / max(summary["steps"], 1), 5)


def _rss_sampler(steps: int, rss: dict[str, list[float]]):
    """A ``run_service`` fault hook that samples every process's RSS (MB) ten times over the run."""
    def sample(launch, t):
        if t % max(1, steps // 10) and t != steps - 1:
            return
        procs = dict(launch.procs)
        procs["launcher"] = psutil.Process()  # the router and the recorder
        for name, p in procs.items():
            try:
                rss.setdefault(name, []).append(psutil.Process(p.pid).memory_info().rss / 2**20)
            except psutil.NoSuchProcess:
                pass
    return sample


def _soak_row(cfg, s: dict, rss: dict[str, list[float]]) -> dict:
    edge_rss = [v for k, v in rss.items() if k.startswith("edge/")]
    # Growth over the run, from the first sample after start-up (10 % into the run).
    growths = {k: (v[-1] - v[1]) / v[1] for k, v in rss.items() if len(v) >= 3}
    worst = max(growths, key=growths.get, default=None)
    growth = growths.get(worst, 0.0)
    lost_other = sum(s["bad_messages"].values()) + int(s["messages"]["unaccounted"] or 0)
    return {
        "map": s["map"], "agents": s["agents"], "edge_processes": cfg.edge_processes, "steps": s["steps"],
        "tpkt_s": cfg.tpkt, "controller": cfg.controller, "seed": int(cfg.seed),
        "steps_meeting_deadlines": on_time(s),
        "deadline_misses": s["deadline_misses"], "missing_intents": s["deadline_breakdown"]["missing_intents"],
        "clock_slips": s["deadline_breakdown"].get("clock_slips", 0), "messages": s["messages"],
        "messages_lost_unmodelled": int(lost_other),
        "overhead_ms": s["latency"]["overhead"], "step_ms": s["latency"]["step"],
        "edge_rss_mb_max": round(max((max(v) for v in edge_rss), default=0.0), 1),
        "rss_growth_max": round(growth, 4), "rss_growth_worst_process": worst,
        "rss_mb": {k: [round(v[1], 1), round(v[-1], 1)] for k, v in rss.items() if not k.startswith("edge/")}, "tnct": s["tnct"], "packets": s["packets"],
        "edge_cpu_ms_per_step": s.get("edge_cpu_ms_per_step"),
        "time_dilation": s["timing"].get("dilation"), "timing_faithful": s["timing"].get("faithful"),
        "timing": s["timing"], "wall_s": s["wall_s"],
    }


def _floor_rows(cfg, floor_steps: int, floor_bus: bool) -> dict:
    """The emulator's own floor, same machine and run: the same soak with controllers that do no
    work (``stay``); the main soak's overhead minus this is what its controller costs."""
    from services.runner.service import run_service

    floor_cfg = dataclasses.replace(cfg, controller="stay", steps=floor_steps).validate()
    f = run_service(floor_cfg)
    out = {"floor_stay": {"steps": f["steps"], "overhead_ms": f["latency"]["overhead"],
                          "steps_meeting_deadlines": on_time(f), "record_bus": False}}
    if floor_bus:
        # The same floor recording the raw bus too (--record-bus): what the second delivery of
        # every message to the recorder costs the step.
        fb = run_service(dataclasses.replace(floor_cfg, record_bus=True).validate())
        out["floor_stay_record_bus"] = {"steps": fb["steps"], "overhead_ms": fb["latency"]["overhead"],
                                        "steps_meeting_deadlines": on_time(fb), "record_bus": True}
    return out


def _bare_round(cfg, rounds: int, row: dict) -> None:
    """The reference, after the run (never beside it): a bare fan-out/fan-in round over as many
    processes, one message of the run's observation size each."""
    from services.experiments.fanout import bare_round
    from services.bus.keys import edge_partition
    from services.bus.schemas import encode_obs_batch
    from services.runner.batch import build_world

    _, env = build_world(cfg)
    first = edge_partition(cfg.agents, cfg.edge_processes)[:1]
    payload = len(encode_obs_batch(0, 0, env.observe(), first)[0])  # edge 0's step-0 message
    ref = bare_round(cfg.edge_processes, rounds=rounds, payload_bytes=payload)
    row["bare_round_ms"] = ref
    if ref.get("p50"):
        row["overhead_over_bare_round_p50"] = round(row["overhead_ms"]["p50"] / ref["p50"], 2)
        for k in ("floor_stay", "floor_stay_record_bus"):
            if k in row:
                row[k]["over_bare_round_p50"] = round(row[k]["overhead_ms"]["p50"] / ref["p50"], 2)


def check_counts(ref_rounds: int, floor_steps: int, compare_steps: int, batch_seeds: int = 0) -> None:
    from services.runner.config import ConfigError

    for flag, value in (("--floor-steps", floor_steps), ("--ref-rounds", ref_rounds),
                        ("--compare-steps", compare_steps), ("--batch-seeds", batch_seeds)):
        if value < 0:
            raise ConfigError(f"{flag}: must be a non-negative integer, got {value}")


def batch_interval(cfg, service_summary: dict, seeds: int) -> dict:
    """Batch mode's TNCT over ``seeds`` seeds (``cfg.seed`` .. ``cfg.seed + seeds - 1``) at the
    service run's settings and steps, against the service run's TNCT (the soak's check that its
    deadlines did not change the outcome).

    Three readings, because one seed's TNCT is a draw, not a mean: ``inside`` (the issue's check,
    the 95 % t-interval of the batch *mean*: a draw from a seed far from the mean falls outside
    even when service equals batch exactly), ``inside_prediction`` (the 95 % prediction interval
    of one more seed, ``t s sqrt(1 + 1/n)``: the check that fits a single run) and
    ``same_seed_diff`` (service minus batch at the soak's own seed, 0 when the deadlines changed
    nothing)."""
    import math

    from scipy import stats as st

    from services.experiments.stats import mean_ci95
    from services.runner.batch import run_batch

    steps = int(service_summary["steps"])
    vals = [int(run_batch(dataclasses.replace(cfg, mode="batch", steps=steps, seed=int(cfg.seed) + k, record=None,
                                              time_dilation=None).validate())["tnct"]) for k in range(int(seeds))]
    m, h = mean_ci95(vals)
    tnct = int(service_summary["tnct"])
    out = {"seeds": list(range(int(cfg.seed), int(cfg.seed) + int(seeds))), "tnct": vals, "mean": round(m, 2),
           "ci95": round(h, 2), "service_tnct": tnct, "inside": bool(m - h <= tnct <= m + h),
           "same_seed_diff": tnct - vals[0]}
    if len(vals) >= 2:
        sd = float(st.tstd(vals))
        p = float(st.t.ppf(0.975, len(vals) - 1)) * sd * math.sqrt(1 + 1 / len(vals))
        out.update(prediction95=round(p, 2), inside_prediction=bool(m - p <= tnct <= m + p))
    return out


def soak(cfg, ref_rounds: int = 200, floor_steps: int = 200, floor_bus: bool = True,
         compare_controller: str | None = None, compare_steps: int = 200, batch_ul: bool = False,
         batch_seeds: int = 0) -> dict:
    """The soak of ``cfg`` (a service-mode RunConfig) and its references: one row (``batch_ul``:
    batch mode at the same settings too, its UL attempts per step beside the soak's;
    ``batch_seeds``: batch mode's TNCT interval over that many seeds, the soak's TNCT against it)."""
    from services.runner.service import run_service

    check_counts(ref_rounds, floor_steps, compare_steps, batch_seeds)
    rss: dict[str, list[float]] = {}
    s = run_service(cfg, faults=_rss_sampler(cfg.steps, rss))
    row = _soak_row(cfg, s, rss)
    if batch_ul:
        from services.runner.ul_compare import ul_beside_batch

        row["ul_attempts_per_step"] = ul_beside_batch(cfg, s)
    if batch_seeds:
        row["batch_tnct_interval"] = batch_interval(cfg, s, batch_seeds)
    if compare_controller:
        # Another controller's edge cost, same machine and run (e.g. local-gru beside local-astar).
        cmp_cfg = dataclasses.replace(cfg, controller=compare_controller, steps=compare_steps).validate()
        c = run_service(cmp_cfg)
        row["compare"] = {"controller": cmp_cfg.controller, "steps": c["steps"],
                          "edge_cpu_ms_per_step": c.get("edge_cpu_ms_per_step"),
                          "overhead_ms": c["latency"]["overhead"], "steps_meeting_deadlines": on_time(c)}
    if floor_steps > 0 and cfg.controller != "stay":
        row.update(_floor_rows(cfg, floor_steps, floor_bus))
    if ref_rounds > 0:
        _bare_round(cfg, ref_rounds, row)
    return row
