"""The channel compiles its kernels before it announces itself: after its warm-up, a real step
(positions decoded from the wire: read-only int64 arrays) compiles nothing new. Without this,
the first steps of a service run lost every UL-DL exchange to the grant deadline (``make run``:
steps 0-2 with numba's cache warm, 0-6 with it cold)."""
from __future__ import annotations

import importlib

import numpy as np
from numba.core.registry import CPUDispatcher

from channel_emulator.core import ChannelCore
from channel_emulator.process import _warm
from services.bus import schemas
from services.mapf.maps import resolve_map
from services.runner.config import RunConfig

MODULES = ("channel_emulator.schedulers", "channel_emulator.risk", "channel_emulator.air", "services.mapf.fov",
           "services.radio.los", "services.radio.fbl", "services.radio.snr_field")


def _signatures() -> dict[str, int]:
    out = {}
    for name in MODULES:
        mod = importlib.import_module(name)
        for attr, f in vars(mod).items():
            if isinstance(f, CPUDispatcher):
                out[f"{name}.{attr}"] = len(f.signatures)
    return out


def _step(core: ChannelCore, t: int, positions: np.ndarray) -> None:
    wire = schemas.decode(schemas.encode("state", t=t, t0=0, pos=positions, goals=positions, completed=0,
                                         done=False))
    ul_ids, _ = core.begin(t, np.asarray(wire["pos"], np.int64))
    core.uplink(t, {int(i): bytes(40) for i in ul_ids}, set())
    core.downlink(t, None)


def test_a_real_step_compiles_nothing_after_the_warm_up():
    for scheduler in ("topk-snr", "submodular-ul"):
        cfg = RunConfig(mode="service", controller="pibt", rch=0.5, agents=24, scheduler=scheduler,
                        map="gen:random:16x16:0.2:seed=3").validate()
        grid = resolve_map(cfg.map)
        core = ChannelCore(grid, cfg)
        _warm(grid, cfg, 0, cfg.agents)
        before = _signatures()
        pos = np.random.default_rng(1).choice(grid.free_cells, cfg.agents, replace=False).astype(np.int64)
        _step(core, 0, pos)
        assert _signatures() == before, scheduler
