"""The batch/world recording: the public ``/world/*`` and ``/mac/*`` channels of a run."""
from __future__ import annotations

import json

import numpy as np

from services.mapf.kernel import EVENT_NAMES, WAIT_NAMES
from services.recorder.mcap_writer import Recorder


class RunRecorder:
    def __init__(self, path, cfg, grid):
        self.grid = grid
        self.rec = Recorder(path, {"config": json.dumps(cfg.to_dict())})

    def initial(self, env) -> None:
        g = self.grid
        obs = np.argwhere(g.obstacles).tolist()
        self.rec.write_json("/world/map", {"height": g.height, "width": g.width, "obstacles": obs, "name": g.name})
        self.rec.write_json("/world/state", {"t": 0, "positions": g.rc(env.pos).tolist(),
                                             "goals": g.rc(env.goals).tolist(), "completed": 0})
        self.rec.flush()

    def step(self, rec) -> None:
        g = self.grid
        info = rec.info
        t = int(rec.t) + 1  # state after executing step rec.t
        self.rec.write_json("/world/state", {"t": t, "positions": g.rc(rec.positions).tolist(),
                                             "goals": g.rc(rec.goals).tolist(), "completed": int(rec.completed_total)})
        flags = {name: np.flatnonzero(info.events & (1 << b)).tolist() for b, name in enumerate(EVENT_NAMES)}
        self.rec.write_json("/world/events", {"t": t, "events": flags,
                                              "wait": [WAIT_NAMES[w] for w in info.wait.tolist()],
                                              "completed": np.flatnonzero(info.completed).tolist(),
                                              "actions": info.actions.tolist()})
        if rec.link is not None:
            grants, outcomes = rec.link.record()
            self.rec.write_json("/mac/grants", {"t": int(rec.t), **grants})
            self.rec.write_json("/mac/outcomes", {"t": int(rec.t), **outcomes})
        self.rec.flush()

    def close(self) -> None:
        self.rec.close()
