"""What the local-policy training stages share.

- :func:`expert_actions`: the expert's action for every agent of a live env (a perfect channel:
  the expert sees every true position, as ``cdc expert`` records it);
- :class:`Cell`: one (map, N) training or evaluation cell;
- :func:`evaluate`: TNCT of exported weights through the product's own batch runner
  (``BatchRun`` with the ``local-gru`` controller), so what training reports is what ``cdc run``
  measures;
- :class:`Log`: the CSV log and the training-curve plot (PNG and SVG);
- :func:`start_run`: the seeds, the run directory and its ``config.json``.

The reinforcement-learning pieces (rewards, GAE, the PPO loss, checkpoint and resume) are in
``rl.py``.
"""
from __future__ import annotations

import csv
import json
import os
import random
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from services.mapf.controller import CloudView, select_actions
from services.mapf.grid import Grid
from services.mapf.heuristics import DistanceCache
from services.mapf.maps import resolve_map

EXPERTS = {"odrm": "odrm-astar", "pibt": "pibt"}
POLICIES = {"local-gru": 3, "local-follow": 4}  # the on-board networks trained here -> their FOV channels


def check_policy(policy: str) -> int:
    if policy not in POLICIES:
        raise ValueError(f"--policy: must be one of {', '.join(POLICIES)}, got {policy!r}")
    return POLICIES[policy]


def net_input(policy: str, grid: Grid, agents: int, seed: int):
    """The rule that turns one episode's observations into the network's FOV input: the
    observation's own for ``local-gru``, ``edge_agent.local_follow.FollowInput`` (the on-board
    plan as a fourth channel) for ``local-follow`` -- the edge controller's own code."""
    if policy == "local-gru":
        return lambda obs: obs.fov
    from edge_agent.local_follow import FollowInput

    rule = FollowInput()
    rule.reset(grid, np.arange(agents, dtype=np.int64), None, seed)
    return rule


def seed_everything(seed: int, threads: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    torch.set_num_threads(max(1, int(threads)))
    torch.use_deterministic_algorithms(True)


def start_run(cfg) -> Path:
    """Seeds every stream from ``cfg.seed`` (``cfg.threads`` torch threads), creates ``cfg.out``
    and writes the config there; returns the run directory."""
    seed_everything(cfg.seed, cfg.threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=1))
    return out


@dataclass(frozen=True)
class Cell:
    map: str
    agents: int

    def grid(self, maps_dir: str | None) -> Grid:
        return resolve_map(self.map, maps_dir)


def parse_cells(maps: tuple[str, ...], agents: tuple[int, ...]) -> list[Cell]:
    return [Cell(m, int(n)) for m in maps for n in agents]


def parse_eval_cells(specs: tuple[str, ...]) -> list[Cell]:
    """``("map/N", ...)`` -> cells."""
    out = []
    for s in specs:
        m, _, n = s.rpartition("/")
        if not m or not n.isdigit() or int(n) < 1:
            raise ValueError(f"cell {s!r}: expected MAP/N with N a positive integer")
        out.append(Cell(m, int(n)))
    return out


class Expert:
    """A cloud planner that sees everything, for labels: ``odrm`` (ODrM* + A*) or ``pibt``."""

    def __init__(self, kind: str, grid: Grid, agents: int, cache: DistanceCache, seed: int, tau_ms: float = 20.0):
        from services.runner.controllers import CONTROLLERS

        if kind not in EXPERTS:
            raise ValueError(f"expert: must be one of {', '.join(EXPERTS)}, got {kind!r}")
        # the expert keeps its wall-clock budget tau_ms (odrm-astar's default is an expansion count)
        self.planner = CONTROLLERS[EXPERTS[kind]].make_cloud(tau_ms=tau_ms, budget="wall")
        self.planner.reset(grid, agents, cache, seed)
        self.everyone = np.ones(agents, bool)

    def actions(self, t: int, obs) -> np.ndarray:
        view = CloudView(t, obs.positions.copy(), np.full(len(self.everyone), t, np.int64), obs.goals.copy(),
                         self.everyone.copy(), self.everyone.copy())
        return select_actions(self.planner.plan(view), obs.mask, False)


def evaluate(weights: str, cells: list[Cell], seeds: list[int], maps_dir: str | None, steps: int = 128,
             controller: str = "local-gru") -> dict:
    """Mean TNCT per cell of ``weights`` run as ``controller`` by ``BatchRun`` (stochastic kernel on)."""
    from services.runner.batch import BatchRun
    from services.runner.config import RunConfig

    from edge_agent.controllers import EDGE_CONTROLLERS

    key = EDGE_CONTROLLERS[controller].env_override
    old = os.environ.get(key)
    os.environ[key] = str(weights)
    try:
        out = {}
        for c in cells:
            t = [BatchRun(RunConfig(map=c.map, agents=c.agents, steps=steps, seed=s, controller=controller,
                                    maps_dir=maps_dir)).run()["tnct"] for s in seeds]
            out[f"{c.map}/{c.agents}"] = float(np.mean(t))
        return out
    finally:
        if old is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = old


class Log:
    """Appends rows to ``log.csv`` (a header from the first row's keys) and redraws the curve."""

    def __init__(self, out: Path, resume: bool):
        self.path = out / "log.csv"
        self.out = out
        self.rows: list[dict] = []
        if resume and self.path.exists():
            with open(self.path) as f:
                self.rows = [dict(r) for r in csv.DictReader(f)]
        elif self.path.exists():
            self.path.unlink()
        self.t0 = time.perf_counter()

    def keep_before(self, start: int, key: str = "iteration") -> None:
        """On resume from a checkpoint at ``start - 1``: drop the rows logged after it (they are
        done again from the checkpoint), so each iteration appears once."""
        self.rows = [r for r in self.rows if int(r[key]) < start]

    def write(self, row: dict) -> None:
        """Rows may gain columns (evaluations come every few rows): the file is rewritten with the
        union of the columns, so every row stays aligned with the header."""
        self.rows.append({k: str(v) for k, v in row.items()})
        cols: list[str] = []
        for r in self.rows:
            cols += [k for k in r if k not in cols]
        tmp = self.path.with_suffix(".csv.part")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=cols, restval="")
            w.writeheader()
            w.writerows(self.rows)
        os.replace(tmp, self.path)

    def plot(self, x: str, title: str) -> None:
        """TNCT of the periodic evaluations over training: one line per eval cell (``eval/...``)."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        rows = [r for r in self.rows if any(k.startswith("eval/") and r.get(k) not in ("", None) for k in r)]
        if not rows:
            return
        keys = [k for k in rows[-1] if k.startswith("eval/")]
        fig, ax = plt.subplots(figsize=(4.8, 3.2), dpi=150)
        for k in keys:
            pts = [(float(r[x]), float(r[k])) for r in rows if r.get(k) not in ("", None)]
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", ms=3, label=k[5:])
        ax.set_xlabel(x.replace("_", " "))
        ax.set_ylabel("TNCT (128 steps)")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
        fig.tight_layout()
        for ext in ("png", "svg"):
            fig.savefig(self.out / f"curve.{ext}")
        plt.close(fig)
