"""The experiment flags (``--map``, ``--agents``, ``--controller``, ...) and the run config they
describe: shared by ``cdc run``, ``cdc launch``, ``cdc exp submit``, ``cdc sweep`` and
``deploy/netns.py``, so every front end reads one experiment the same way."""
from __future__ import annotations

import argparse
import json

from services.runner.config import DEFAULT_MAP, RunConfig


def add_run_flags(p: argparse.ArgumentParser, mode_default: str = "batch") -> None:
    """The experiment flags shared by ``cdc run``, ``cdc launch`` and ``cdc exp submit``."""
    d = RunConfig()
    p.add_argument("--mode", choices=["batch", "service"], default=mode_default)
    p.add_argument("--map", default=DEFAULT_MAP, help="path, MovingAI name, or gen:KIND:HxW:... spec")
    p.add_argument("--maps-dir", default=None, help="directory searched for MovingAI map names")
    p.add_argument("--scen", default=None, help="MovingAI .scen task list (starts and lifelong goals)")
    p.add_argument("--agents", type=int, default=d.agents)
    p.add_argument("--steps", type=int, default=d.steps, help="horizon H")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--controller", default=d.controller)
    p.add_argument("--local", default=d.local, metavar="NAME",
                   help="on-board controller run under --controller's cloud side (e.g. local-gru); "
                        "default: the controller's own")
    p.add_argument("--fov", type=int, default=d.fov)
    p.add_argument("--eps-stay", type=float, default=d.eps_stay)
    p.add_argument("--eps-side", type=float, default=d.eps_side)
    p.add_argument("--eps-back", type=float, default=d.eps_back)
    p.add_argument("--scheduler", default=d.scheduler)
    p.add_argument("--rch", type=float, default=d.rch, help="channel ratio r_ch = K_o / N in [0, 1]")
    p.add_argument("--channel", choices=["fbl", "ideal"], default=d.channel)
    p.add_argument("--radio", action="append", default=[], metavar="FIELD=VALUE",
                   help="radio parameter override, e.g. --radio f0_ghz=3.5 (repeatable; see docs/radio.md)")
    p.add_argument("--ul-content", default=d.ul_content, metavar="paper|intents|positions",
                   help="what a UL carries: peers' hidden states (paper), 3-bit intents, or positions only "
                        "(default: the controller's own, intents for hybrid-plan, paper for every other)")
    p.add_argument("--tau-ms", type=float, default=d.tau_ms,
                   help="cloud planner wall-clock budget per step (odrm-astar: with --odrm-budget wall)")
    p.add_argument("--odrm-budget", default=d.odrm_budget, metavar="expansions|wall",
                   help="odrm-astar's budget per step: --odrm-expansions ODrM* expansions (reproducible on any "
                        "machine and load) or --tau-ms of wall-clock time")
    p.add_argument("--odrm-expansions", type=int, default=d.odrm_expansions,
                   help="odrm-astar's expansion budget per step (with --odrm-budget expansions)")
    p.add_argument("--tpkt", type=float, default=d.tpkt, help="service mode: control-step duration (s)")
    p.add_argument("--lockstep", action="store_true", help="service mode: no deadlines; reproduces batch mode")
    p.add_argument("--edge-processes", type=int, default=d.edge_processes)
    p.add_argument("--time-dilation", default=None, metavar="K|auto",
                   help="service mode: emulated clock K x slower than wall time, compute charged as CPU time "
                        "(auto: K from the scale model and this host; docs/scale.md)")
    p.add_argument("--adaptive-dilation", action=argparse.BooleanOptionalAction, default=None,
                   help="service mode, with --time-dilation: K rises from its start when the host's fan-out "
                        "outgrows the wall windows and falls back when calm (default: on for auto, off for a K)")
    p.add_argument("--record", default=None, metavar="PATH", help="write an MCAP recording")
    p.add_argument("--record-bus", action="store_true",
                   help="service mode: also record every raw bus message (/bus/<key>); default /world/*, /mac/*")


def parse_radio_overrides(items: list[str]) -> dict:
    out: dict = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--radio: expected FIELD=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v
    return out


def config_from_args(args: argparse.Namespace) -> RunConfig:
    return RunConfig(map=args.map, agents=args.agents, steps=args.steps, seed=args.seed, controller=args.controller,
                     local=getattr(args, "local", None), mode=args.mode, scen=args.scen, maps_dir=args.maps_dir, fov=args.fov, eps_stay=args.eps_stay,
                     eps_side=args.eps_side, eps_back=args.eps_back, scheduler=args.scheduler, rch=args.rch,
                     channel=args.channel, radio=parse_radio_overrides(args.radio),
                     ul_content=getattr(args, "ul_content", RunConfig.ul_content), tau_ms=args.tau_ms,
                     odrm_budget=getattr(args, "odrm_budget", RunConfig.odrm_budget),
                     odrm_expansions=getattr(args, "odrm_expansions", RunConfig.odrm_expansions),
                     tpkt=args.tpkt, lockstep=args.lockstep, edge_processes=args.edge_processes,
                     record=args.record, record_bus=args.record_bus,
                     time_dilation=getattr(args, "time_dilation", None),
                     adaptive_dilation=getattr(args, "adaptive_dilation", None)).validate()


def config_from_profile(path: str) -> RunConfig:
    """The service-mode run of a launch profile from deploy/ (its ``config`` object)."""
    from pathlib import Path

    prof = json.loads(Path(path).read_text())
    return RunConfig.from_dict({**prof.get("config", {}), "mode": "service"}).validate()


def run_experiment(cfg: RunConfig, progress: bool, **service_kwargs) -> dict:
    """One experiment in its mode; the summary. ``progress``: a bar (batch, on a terminal) or the service run's;
    ``service_kwargs``: for a service run (e.g. ``metrics_port``, see services/runner/service.py)."""
    import sys

    if cfg.mode != "batch":
        from services.runner.service import run_service

        return run_service(cfg, progress=progress, **service_kwargs)
    from services.runner.batch import BatchRun
    from services.runner.threads import one_thread

    one_thread()  # one process, one core's work per step: a BLAS pool only spins
    run = BatchRun(cfg)
    bar = None
    if progress and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, desc="steps", unit="step", file=sys.stderr, leave=False)
    summary = run.run(on_step=(lambda rec: bar.update(1)) if bar else None)
    if bar:
        bar.close()
    return summary
