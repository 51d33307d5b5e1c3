"""The Python API: what a script or a notebook needs, on the same functions the CLI runs.

- :func:`run` — one experiment (batch or service mode) from a :class:`RunConfig`, a dict or
  keyword arguments; a :class:`Result` (``cdc run``);
- :func:`sweep` — a grid of run-config axes over a base config, through the one sweep runner
  (:func:`services.control_plane.sweep_run.run_sweep`, the store plus the pool or Ray); a
  :class:`Rows` table, one row per cell (``cdc sweep run``);
- :func:`load_recording` — an MCAP recording as arrays: positions and goals over time, events,
  actions and packets per step (``cdc recording cat`` reads its messages with
  :func:`recording_messages`).

Bad input raises a :class:`ValueError` subclass whose one-line message starts with the field
(``ConfigError``, ``SweepRunError``, ``RecordingError``). Documented in docs/python_api.md.
It sits on the experiments floor's top: the CLI imports it, nothing else below does.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from services.mapf.grid import ConfigError
from services.recorder.mcap_writer import RecordingError
from services.runner.config import RunConfig

__all__ = ["run", "Result", "sweep", "run_grid", "Rows", "load_recording", "Recording", "recording_messages",
           "RunConfig", "ConfigError", "RecordingError"]


# -- run ---------------------------------------------------------------------------------------------
def as_config(config: RunConfig | dict | None = None, **overrides) -> RunConfig:
    """A validated :class:`RunConfig` from a config, a dict of its fields, and/or keyword overrides."""
    if config is None:
        d: dict = {}
    elif isinstance(config, RunConfig):
        d = config.to_dict()
    elif isinstance(config, dict):
        d = dict(config)
    else:
        raise ConfigError(f"config: expected a RunConfig or a dict, got {type(config).__name__}")
    d.update(overrides)
    return RunConfig.from_dict(d).validate()


@dataclass(frozen=True)
class Result:
    """One run's summary: its fields as attributes (``tnct``, ``throughput``, ``events``, ``packets``,
    ...), the whole summary as ``raw`` (the dict ``cdc run --json`` prints), the recording's path."""

    raw: dict
    recording: str | None = None

    def __getattr__(self, name: str) -> Any:
        raw = object.__getattribute__(self, "raw")
        if name in raw:
            return raw[name]
        raise AttributeError(f"{name}: not a field of this run's summary (fields: {', '.join(raw)})")

    def __dir__(self):
        return sorted(set(super().__dir__()) | set(self.raw))

    @property
    def config(self) -> RunConfig:
        return RunConfig.from_dict(self.raw["config"])

    def __repr__(self) -> str:
        r = self.raw
        return (f"Result(tnct={r['tnct']}, steps={r['steps']}, agents={r['agents']}, controller={r['controller']!r}, "
                f"mode={r['mode']!r}, seed={r['seed']})")


def run(config: RunConfig | dict | None = None, *, progress: bool = False, metrics_port: int | None = None,
        metrics_linger_s: float = 0.0, **overrides) -> Result:
    """Run one experiment in its mode (``mode="batch"`` or ``"service"``) and return its :class:`Result`.

    ``run(RunConfig(...))``, ``run({"agents": 16, ...})`` or ``run(agents=16, steps=32, seed=1)``;
    keyword arguments override the config's fields. ``progress``: a bar on a terminal (batch) or the
    service run's progress lines. ``metrics_port`` (service mode): serve the run's Prometheus metrics
    on 127.0.0.1 (0: any free port), lingering at most ``metrics_linger_s`` for a final scrape
    (docs/metrics.md)."""
    from services.runner.flags import run_experiment

    cfg = as_config(config, **overrides)
    if metrics_port is not None and not 0 <= metrics_port <= 65535:
        raise ConfigError(f"--metrics-port: {metrics_port} is not a port number (0-65535)")
    if metrics_port is not None and cfg.mode != "service":
        raise ConfigError("--metrics-port: only a service-mode run serves metrics (--mode service)")
    if metrics_linger_s < 0:
        raise ConfigError(f"--metrics-linger: must be >= 0, got {metrics_linger_s}")
    extra = {} if metrics_port is None else {"metrics_port": metrics_port, "metrics_linger_s": metrics_linger_s}
    summary = run_experiment(cfg, progress=progress, **extra)
    return Result(raw=summary, recording=summary.get("recording") or cfg.record)


# -- sweep -------------------------------------------------------------------------------------------
class Rows(list):
    """A sweep's table: a list of dicts, one per cell (the grid's axes, ``seed``, ``status``, ``id``,
    ``tnct``, ``throughput``); :meth:`to_pandas` when pandas is installed."""

    def column(self, name: str) -> list:
        return [r.get(name) for r in self]

    def to_pandas(self):
        try:
            import pandas as pd
        except ImportError:
            raise ImportError("to_pandas: pandas is not installed (pip install pandas); the rows are plain dicts") \
                from None
        return pd.DataFrame(list(self))


def run_grid(grid: dict | None = None, base: dict | RunConfig | None = None, *, name: str | None = None,
             resume: str | None = None, data_dir: str | Path = "runs", maps_dir: str | None = None,
             backend: str = "pool", workers: int | None = None, ray_address: str | None = None,
             db_url: str | None = None, progress: Callable[[dict], None] | None = None):
    """Run (or ``resume``) a sweep to completion in the store of ``data_dir``; (its aggregate, the
    settings it ran under). The sweep runner of ``cdc sweep run``."""
    from services.control_plane.settings import Settings
    from services.control_plane.sweep_run import SweepRunError, run_sweep

    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise SweepRunError(f"--workers: must be >= 1, got {workers}")
    if isinstance(base, RunConfig):
        base = base.to_dict()
    settings = Settings(data_dir=Path(data_dir), maps_dir=maps_dir, backend=backend, database_url=db_url,
                        ray_address=ray_address, max_parallel=workers).check()
    agg = run_sweep(settings, grid=grid, base=base, name=name, resume=resume, progress=progress)
    return agg, settings


def sweep(grid: dict, base: dict | RunConfig | None = None, *, backend: str = "pool", workers: int | None = None,
          data_dir: str | Path = "runs", maps_dir: str | None = None, name: str | None = None,
          ray_address: str | None = None, db_url: str | None = None) -> Rows:
    """Run the cartesian product of ``grid`` (``{field: [values, ...]}``) over ``base`` (run-config
    fields) on the process pool or on Ray, in the control plane's store under ``data_dir`` (the
    same store ``cdc serve`` shows); one row per cell, in cell order."""
    from services.control_plane.store import Store

    if not isinstance(grid, dict) or not grid:
        from services.control_plane.sweep_run import SweepRunError

        raise SweepRunError("grid: give at least one field with a list of values, e.g. {'seed': [0, 1]}")
    agg, settings = run_grid(grid, base, name=name, data_dir=data_dir, maps_dir=maps_dir, backend=backend,
                             workers=workers, ray_address=ray_address, db_url=db_url)
    axes = list(agg["axes"])
    store = Store(settings.db_url, migrate=False)
    try:
        rows = Rows()
        for c in store.sweep_cells(agg["id"]):
            s = store.summary(c["id"]) if c["status"] == "completed" else None
            row = {a: c["config"].get(a) for a in axes}
            row.setdefault("seed", c["config"].get("seed"))
            row.update(id=c["id"], status=c["status"], tnct=c["tnct"],
                       throughput=s.get("throughput") if s else None, summary=s)
            rows.append(row)
        return rows
    finally:
        store.close()


# -- recordings --------------------------------------------------------------------------------------
def recording_messages(path: str | Path, topics: list[str] | None = None) -> Iterator[tuple[str, str, int, Any]]:
    """(topic, encoding, log_time_ns, payload) of every message, payloads decoded (JSON as it is,
    the bus's msgpack to JSON-able values); raises :class:`RecordingError` for a missing or bad file."""
    from services.recorder import mcap_tools
    from services.recorder.payloads import payload_json

    for topic, enc, ns, data in mcap_tools.messages(path, topics):
        yield topic, enc, ns, payload_json(enc, data)


PACKET_OUTCOMES = ("ul_delivered", "ul_lost_fbl", "ul_lost_deadline", "dl_delivered", "dl_lost_fbl",
                   "dl_lost_deadline")


@dataclass
class Recording:
    """A run's ``/world/*`` and ``/mac/*`` channels as arrays (T = the steps executed, N agents;
    cells are ``[row, col]``):

    - ``positions``, ``goals``: (T + 1, N, 2) int, the state after t = 0 … T steps;
    - ``completed``: (T + 1,) the tasks completed after t steps (``completed[-1]`` is the TNCT);
    - ``events``: per event name (wall, vertex, edge, blocked, slip) a (T, N) bool array, row t - 1
      for step t; ``wait``: (T, N) wait-cause names; ``actions``: (T, N) int; ``finished``: (T, N)
      bool, the agents that completed a task in that step;
    - ``packets``: per outcome (``ul_delivered``, ``ul_lost_fbl``, ... ``dl_lost_deadline``) a
      (T, N) bool array from ``/mac/outcomes`` (empty dict for a run without a cloud link);
    - ``map``: the ``/world/map`` message (height, width, obstacles, name)."""

    path: str
    positions: np.ndarray
    goals: np.ndarray
    completed: np.ndarray
    events: dict[str, np.ndarray]
    wait: np.ndarray
    actions: np.ndarray
    finished: np.ndarray
    packets: dict[str, np.ndarray]
    map: dict = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return int(self.positions.shape[0]) - 1

    @property
    def agents(self) -> int:
        return int(self.positions.shape[1])

    @property
    def tnct(self) -> int:
        return int(self.completed[-1]) if self.completed.size else 0

    def packet_counts(self) -> dict[str, np.ndarray]:
        """Per outcome, the (T,) number of agents with that outcome in each step."""
        return {k: v.sum(axis=1) for k, v in self.packets.items()}


def load_recording(path: str | Path) -> Recording:
    """Read an MCAP recording (``cdc run --record``, a service run's ``recording.mcap``) into arrays."""
    from services.mapf.kernel import EVENT_NAMES

    states: dict[int, dict] = {}
    events: dict[int, dict] = {}
    outcomes: dict[int, dict] = {}
    world_map: dict = {}
    for topic, _, _, msg in recording_messages(path, ["/world/map", "/world/state", "/world/events",
                                                      "/mac/outcomes"]):
        if topic == "/world/state":
            states[int(msg["t"])] = msg
        elif topic == "/world/events":
            events[int(msg["t"])] = msg
        elif topic == "/mac/outcomes":
            outcomes[int(msg["t"])] = msg
        elif topic == "/world/map":
            world_map = msg
    if not states:
        raise RecordingError(f"{path}: no /world/state messages (not a run recording)")
    ts = sorted(states)
    if ts != list(range(len(ts))):
        raise RecordingError(f"{path}: /world/state is missing steps (a cut file? try `cdc recording recover`)")
    n = len(states[0]["positions"])
    T = len(ts) - 1
    positions = np.asarray([states[t]["positions"] for t in ts], dtype=np.int64).reshape(T + 1, n, 2)
    goals = np.asarray([states[t]["goals"] for t in ts], dtype=np.int64).reshape(T + 1, n, 2)
    completed = np.asarray([states[t]["completed"] for t in ts], dtype=np.int64)
    ev = {name: np.zeros((T, n), bool) for name in EVENT_NAMES}
    wait = np.full((T, n), "", dtype=object)
    actions = np.zeros((T, n), np.int64)
    finished = np.zeros((T, n), bool)
    for t, msg in events.items():
        if not 1 <= t <= T:
            continue
        for name, ids in msg["events"].items():
            ev.setdefault(name, np.zeros((T, n), bool))[t - 1, ids] = True
        wait[t - 1] = msg["wait"]
        actions[t - 1] = msg["actions"]
        finished[t - 1, msg["completed"]] = True
    packets: dict[str, np.ndarray] = {}
    if outcomes:
        packets = {k: np.zeros((T, n), bool) for k in PACKET_OUTCOMES}
        for t, msg in outcomes.items():
            if 0 <= t < T:
                for k in PACKET_OUTCOMES:
                    packets[k][t, msg.get(k, [])] = True
    return Recording(path=str(path), positions=positions, goals=goals, completed=completed, events=ev, wait=wait,
                     actions=actions, finished=finished, packets=packets, map=world_map)
