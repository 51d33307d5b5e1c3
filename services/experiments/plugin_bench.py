"""What the plugin path costs: a batch episode of a controller registered through a
``cdc.controllers`` entry point against the same work done by the built-in one.

The plugin is the project's own ``LocalAStar`` class registered by a throwaway package (a module
and a ``.dist-info`` folder in a temporary directory, what ``pip install`` leaves behind) under
another name, so both sides run the same code and any difference is the plugin path itself:
reading the entry points, importing and checking the spec (with its probe step), and the
run-time checks on every step's logits (which built-in controllers pass too). Episodes alternate
built-in / plugin in one process, each a whole ``BatchRun`` (construction included, the registry
warm as in a sweep worker); the verdict is the ratio of the median wall times (must be
<= 1 + ``BOUND``); the ratio of median CPU times is given beside it (steadier on a shared
machine). The one-time lookup (entry-point scan, plugin import, probe), which a process
pays once for all its episodes, is measured apart. Both sides must produce identical summaries.

Run: ``cdc bench plugin [--repeats 9] [--agents 64] [--steps 256] [--json]`` (exit 1 if the bound is
missed or the two sides disagree).
"""
from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

BOUND = 0.02  # the plugin path may add at most 2 % to a batch episode's wall time
PLUGIN_NAME = "plugin-local-astar"
_MODULE = '''
from edge_agent.local_astar import LocalAStar
from services.runner.controllers import ControllerSpec

SPEC = ControllerSpec("{name}", LocalAStar, None, "the built-in local A* class, registered as a plugin")
'''


def _install(site: Path) -> None:
    (site / "cdc_plugin_bench.py").write_text(_MODULE.format(name=PLUGIN_NAME))
    info = site / "cdc_plugin_bench-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: cdc_plugin_bench\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[cdc.controllers]\n{PLUGIN_NAME} = cdc_plugin_bench:SPEC\n")


def measure(repeats: int = 9, map_spec: str = "gen:random:32x32:0.2:seed=1", agents: int = 64, steps: int = 256,
            seed: int = 0, builtin: str = "local-astar") -> dict:
    """Median batch-episode wall time of ``builtin`` and of the same class as a plugin (alternating,
    ``repeats`` each), their ratio, the one-time plugin lookup, and whether the summaries agree."""
    import importlib

    from services.runner.batch import BatchRun
    from services.runner.config import RunConfig
    from services.runner.controllers import CONTROLLERS

    saved = (CONTROLLERS._entry_points, dict(CONTROLLERS._plugins))
    with tempfile.TemporaryDirectory(prefix="cdc-plugin-bench-") as tmp:
        _install(Path(tmp))
        sys.path.insert(0, tmp)
        importlib.invalidate_caches()
        CONTROLLERS._entry_points = None  # re-read: the throwaway package is on the path now
        try:
            def episode(controller: str) -> tuple[float, float, dict]:
                t, c = time.perf_counter(), time.process_time()
                s = BatchRun(RunConfig(map=map_spec, agents=agents, steps=steps, seed=seed,
                                       controller=controller)).run()
                return time.perf_counter() - t, time.process_time() - c, s

            episode(builtin)  # warm: caches, imports (the env's, which the plugin's probe uses too), the allocator
            t0 = time.perf_counter()
            spec = CONTROLLERS[PLUGIN_NAME]  # once per process: entry points, import, checks, probe
            lookup_s = time.perf_counter() - t0
            assert spec.edge is CONTROLLERS[builtin].edge
            walls: dict[str, list[float]] = {builtin: [], PLUGIN_NAME: []}
            cpus: dict[str, list[float]] = {builtin: [], PLUGIN_NAME: []}
            results = {}
            for r in range(repeats):
                for ctl in ((builtin, PLUGIN_NAME) if r % 2 == 0 else (PLUGIN_NAME, builtin)):
                    w, c, s = episode(ctl)
                    walls[ctl].append(w)
                    cpus[ctl].append(c)
                    results[ctl] = (s["tnct"], s["events"])
        finally:
            sys.path.remove(tmp)
            CONTROLLERS._entry_points, CONTROLLERS._plugins = saved[0], saved[1]
            sys.modules.pop("cdc_plugin_bench", None)
    med = {k: statistics.median(v) for k, v in walls.items()}
    ratio = med[PLUGIN_NAME] / med[builtin]
    cpu = {k: statistics.median(v) for k, v in cpus.items()}
    return {"map": map_spec, "agents": agents, "steps": steps, "seed": seed, "repeats": repeats,
            "builtin": builtin, "plugin": PLUGIN_NAME,
            "median_s": {k: round(v, 5) for k, v in med.items()},
            "walls_s": {k: [round(x, 5) for x in v] for k, v in walls.items()},
            "ratio": round(ratio, 4), "cpu_ratio": round(cpu[PLUGIN_NAME] / cpu[builtin], 4),
            "bound": 1 + BOUND, "ok": ratio <= 1 + BOUND,
            "same_results": results[builtin] == results[PLUGIN_NAME],
            "tnct": results[builtin][0], "lookup_once_ms": round(lookup_s * 1e3, 2)}
