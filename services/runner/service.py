"""The launcher: service mode as one command.

Opens the router (embedded: this process, on a free loopback port), starts the world, the
channel, the cloud (when the controller has one) and ``edge_processes`` edge processes as
separate OS processes (``cdc world|channel|cloud|edge``), waits for every liveliness token,
sends ``start``, records every bus message to MCAP while streaming progress, then stops
everything cleanly: a ``quit`` message, SIGTERM after a grace period, SIGKILL after another,
and every child reaped by PID.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections import deque
from pathlib import Path
from typing import Callable

import numpy as np

from services.bus import lifeline, schemas
from services.bus.keys import Keys, edge_partition
from services.bus.node import Node
from services.bus.session import open_router
from services.bus.timing import StepTiming
from services.runner.config import RunConfig
from services.runner.controllers import CONTROLLERS
from services.runner.summary import percentiles_ms
from services.runner.threads import one_thread_env

READY_TIMEOUT_S = 60.0
EDGE_NICE = 5


def edge_scheduling(pid: int) -> None:
    """Edge processes start under ``nice -n EDGE_NICE``; on top, SCHED_BATCH: the kernel does not
    let a waking edge preempt the running router or world (no wake-up preemption), it runs them
    as soon as a core is free. With dozens of edges waking on one step's observations,
    preemption would starve the router still sending that fan-out."""
    try:
        os.sched_setscheduler(pid, os.SCHED_BATCH, os.sched_param(0))
    except (OSError, AttributeError):
        pass  # not Linux, or not permitted: plain nice still applies


class ServiceError(RuntimeError):
    pass


def timing_for(cfg: RunConfig) -> StepTiming:
    from services.radio.config import RadioConfig

    air = RadioConfig(**{k: v for k, v in cfg.radio.items() if k in RadioConfig.__dataclass_fields__}).t_slot_s
    return StepTiming(tpkt=cfg.tpkt, lockstep=cfg.lockstep, air_s=air, dilation=cfg.dilation)


def edge_argv(cfg, config_path: str, endpoint: str, run_id: str, edge_index: int, agents: str,
              bus_config: str | None = None) -> list[str]:
    """Arguments for ``python -m edge_agent`` resolved from a run config (the top floor knows the
    controller registry; the edge gets only the name of the class to run and how the cloud
    answers, read from the cloud class: no cloud controller is built here)."""
    timing = timing_for(cfg)
    local = CONTROLLERS[cfg.edge_controller].edge_ref  # --local, else the controller's own
    argv = ["--endpoint", endpoint, "--run-id", run_id, "--config", config_path, "--edge-index", str(edge_index),
            "--agents", agents, "--local", local, "--cloud-mode", CONTROLLERS[cfg.controller].cloud_mode,
            "--tpkt", str(timing.tpkt), "--air-s", str(timing.air_s)]
    if timing.lockstep:
        argv.append("--lockstep")
    if timing.dilation is not None:
        argv += ["--time-dilation", repr(timing.dilation)]
    if cfg.ul_content != "paper":
        argv += ["--ul-content", cfg.ul_content]
        if CONTROLLERS[cfg.controller].reads_sender_hidden:
            argv.append("--sender-hidden")
    if bus_config:
        argv += ["--bus-config", bus_config]
    return argv


class ServiceRun:
    """One running service-mode experiment (processes, router, recorder)."""

    def __init__(self, cfg: RunConfig, run_dir: str | Path | None = None, run_id: str | None = None,
                 endpoint: str | None = None, env: dict | None = None,
                 wrap: Callable[[str], list[str]] | None = None, bus_config: str | None = None,
                 child_endpoint: str | Callable[[str], str] | None = None):
        """``endpoint``: an external router to use instead of the embedded one; ``child_endpoint``:
        the endpoint children connect to when it differs (e.g. across network namespaces), or
        ``child_endpoint(name)`` for one per process (a router mesh: each host's own router);
        ``wrap(name)``: a command prefix per process (e.g. ``["ip", "netns", "exec", "ns1"]``);
        ``bus_config``: a zenoh JSON5 file (TLS, access control) every child and the launcher use."""
        from services.runner.scale_model import resolve_time_dilation

        # time_dilation "auto": K picked here, from the scale model and this host, before any child
        # starts (they read the resolved K from config.json); ``dilation``: how it was decided
        self.cfg, self.dilation = resolve_time_dilation(cfg.validate())
        cfg = self.cfg
        self.run_id = run_id or uuid.uuid4().hex[:12]
        self.keys = Keys(self.run_id)
        self.run_dir = Path(run_dir or Path("runs") / self.run_id)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.spec = CONTROLLERS[cfg.controller]
        self.has_cloud = self.spec.cloud is not None
        self.procs: dict[str, subprocess.Popen] = {}
        self.router = None
        self.endpoint = endpoint
        self._env = env
        self._wrap = wrap
        self.bus_config = bus_config
        self.child_endpoint = child_endpoint
        self.metrics = None  # the run's Prometheus endpoint (services/runner/prometheus.py), if asked for
        (self.run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))

    # ------------------------------------------------------------------ processes
    def endpoint_for(self, name: str) -> str:
        """The router endpoint process ``name`` dials."""
        ep = self.child_endpoint
        if callable(ep):
            return ep(name)
        return ep or self.endpoint

    def _spawn(self, role: str, name: str, extra: list[str], cmd: list[str] | None = None,
               env: dict | None = None) -> None:
        if cmd is None:
            cmd = [sys.executable, "-m", "services.cli", role, "--endpoint", self.endpoint_for(name),
                   "--run-id", self.run_id, "--config", str(self.run_dir / "config.json"), *extra]
            if self.bus_config:
                cmd += ["--bus-config", self.bus_config]
        if self._wrap is not None:
            cmd = [*self._wrap(name), *cmd]
        log = open(self.run_dir / f"{name.replace('/', '-')}.log", "ab")
        env = dict(env if env is not None else os.environ if self._env is None else self._env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        one_thread_env(env)  # dozens of processes share the host's cores (services/runner/threads.py)
        if not env.get("ZENOH_RUNTIME", "x").strip():
            env.pop("ZENOH_RUNTIME")
        if self._wrap is None:  # a child on this host ends with this launcher (services/bus/lifeline.py)
            env[lifeline.ENV] = str(os.getpid())
        self.procs[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                                            start_new_session=True)
        log.close()

    def start_edge(self, k: int) -> None:
        r = edge_partition(self.cfg.agents, self.cfg.edge_processes)[k]
        argv = edge_argv(self.cfg, str(self.run_dir / "config.json"), self.endpoint_for(f"edge/{k}"),
                         self.run_id, k, f"{r.start}-{r.stop - 1}", self.bus_config)
        # (A reduced ZENOH_RUNTIME, 9 -> 4 threads, was tried: an idle edge then burned ~8 ms of
        # CPU per second instead of ~4, so edges keep zenoh's default runtime.)
        env = None
        # Edges run at a lower CPU priority than the world, channel and router: when dozens of them
        # wake on one step's observations they must not preempt the world still publishing them.
        self._spawn("edge", f"edge/{k}", [], ["nice", "-n", str(EDGE_NICE), sys.executable, "-m", "edge_agent", *argv],
                    env=env)
        edge_scheduling(self.procs[f"edge/{k}"].pid)

    def start_cloud(self) -> None:
        self._spawn("cloud", "cloud", [])

    def expected(self) -> set[str]:
        names = {"world", "channel"} | {f"edge/{k}" for k in range(self.cfg.edge_processes)}
        if self.has_cloud:
            names.add("cloud")
        return names

    def start(self) -> None:
        if self.endpoint is None:
            self.router, self.endpoint = open_router()
        from services.bus.session import client

        self.session = self.router if self.router is not None else client(self.endpoint, self.bus_config)
        self.node = Node(self.session, self.keys, "launcher")
        self.node.watch_alive()
        self._spawn("world", "world", [])
        self._spawn("channel", "channel", [])
        if self.has_cloud:
            self.start_cloud()
        for k in range(self.cfg.edge_processes):
            self.start_edge(k)
        # Wait for every liveliness token, watching the children: one that exits first (a bad
        # config, a missing checkpoint, a broken plugin) stops the run now, with its own last
        # error line, instead of a timeout naming everyone still missing.
        deadline = time.monotonic() + READY_TIMEOUT_S
        missing = self.expected()
        while True:
            missing = self.expected() - self.node.alive()
            if not missing:
                return
            exited = child_failure(self)
            if exited:
                self.stop()
                raise ServiceError(exited)
            if time.monotonic() > deadline:
                break
            time.sleep(0.02)
        self.stop()
        raise ServiceError(f"service: processes never became ready within {READY_TIMEOUT_S:.0f} s: "
                           f"{', '.join(sorted(missing))} (logs in {self.run_dir})")

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        p = self.procs.get(name)
        if p is not None and p.poll() is None:
            os.kill(p.pid, sig)
            p.wait(timeout=10)

    def stop(self, grace_s: float = 3.0) -> None:
        try:
            self.node.publish(self.keys.control, "control", cmd="quit")
        except Exception:
            pass
        deadline = time.monotonic() + grace_s
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.05, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        try:
            self.node.close()
            if self.router is None:
                self.session.close()
        except Exception:
            pass
        if self.router is not None:
            self.router.close()
            self.router = None

    def pids(self) -> list[int]:
        return [p.pid for p in self.procs.values()]


def child_failure(launch) -> str | None:
    """One line for the first child of ``launch`` that exited on its own with an error status (a
    signal's kill, e.g. a test's fault injection, is not one): its name, status and last error line."""
    for name, p in launch.procs.items():
        code = p.poll()
        if code is not None and code > 0:
            return f"service: {name} exited with status {code}: {last_error_line(launch.run_dir, name)}"
    return None


def last_error_line(run_dir: Path, name: str) -> str:
    """The last line of process ``name``'s log that reads as an error (else its last line)."""
    try:
        lines = [ln.strip() for ln in (run_dir / f"{name.replace('/', '-')}.log")
                 .read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        lines = []
    for ln in reversed(lines):
        if "error" in ln.lower():
            return ln
    return lines[-1] if lines else f"(no output; see {run_dir})"


def run_service(cfg: RunConfig, progress: bool = False, on_step: Callable | None = None,
                stop: threading.Event | None = None, run_dir: str | Path | None = None,
                faults: Callable[["ServiceRun", int], None] | None = None, metrics_port: int | None = None,
                metrics_linger_s: float = 0.0, **launch_kwargs) -> dict:
    """Run one service-mode experiment to the end; returns the same summary as batch mode plus
    ``latency``, ``deadline_misses`` and ``packets.lost_deadline``. ``faults(launch, t)`` is
    called after each step (tests inject process kills there). ``metrics_port``: serve the run's
    Prometheus metrics on 127.0.0.1 (0: any free port; the address goes to ``metrics.json`` in the
    run directory) and, at the end, keep serving until one scrape of the final values (at most
    ``metrics_linger_s``; docs/metrics.md)."""
    from services.runner.recording import BusRecorder
    from services.runner.scale_model import cpu_jiffies, host_cores, overload_warnings, runnable_now

    warnings = overload_warnings(cfg)  # before anything starts: what the scale model predicts here
    for w in warnings:
        print(f"cdc: warning: {w}", file=sys.stderr)
    launch = ServiceRun(cfg, run_dir, **launch_kwargs)
    cfg = launch.cfg  # (time_dilation resolved)
    runnable: list[int | None] = []  # runnable processes on the host, once per step (timing report)
    jiffies: list = [(-1, cpu_jiffies())]  # (t, the host's (steal, total) CPU time): at the start, once a step
    report = None
    if metrics_port is not None:
        from services.runner.prometheus import RunMetrics

        launch.metrics = RunMetrics(launch, metrics_port)
    t_start = time.perf_counter()
    try:
        launch.start()
    except BaseException:
        _close_metrics(launch, 0.0)
        raise
    rec_path = cfg.record or str(launch.run_dir / "recording.mcap")
    recorder = BusRecorder(rec_path, cfg, launch.node, launch.keys, bus=cfg.record_bus)
    bar = None
    if progress and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, desc="steps", unit="step", file=sys.stderr, leave=False)
    finals: dict[str, dict] = {}
    launch.node.subscribe(launch.keys.metrics)
    launch.node.publish(launch.keys.control, "control", cmd="start", start_ns=time.time_ns() + int(0.2e9))
    last_t = -1
    try:
        while "world" not in finals:
            if stop is not None and stop.is_set():
                launch.node.publish(launch.keys.control, "control", cmd="quit")
                deadline = time.monotonic() + 15
                while "world" not in finals and time.monotonic() < deadline:
                    _drain(launch, finals, on_step, bar, recorder, timeout=0.1)
                break
            t = _drain(launch, finals, on_step, bar, recorder, timeout=0.1)
            if t is not None and t > last_t:
                runnable.append(runnable_now())
                jiffies.append((t, cpu_jiffies()))
                if faults is not None:  # once for every step, also those drained together with a later one
                    for done in range(last_t + 1, t + 1):
                        faults(launch, done)
                last_t = t
            exited = child_failure(launch)  # a child that failed (a broken plugin): stop now, with its line
            if exited and "world" not in finals:
                raise ServiceError(exited)
            if launch.procs["world"].poll() is not None and "world" not in finals:
                _drain(launch, finals, on_step, bar, recorder, timeout=0.5)
                if "world" not in finals:
                    raise ServiceError(f"service: the world process exited early "
                                       f"(code {launch.procs['world'].returncode}; see {launch.run_dir}/world.log)")
        # Collect the other processes' final reports.
        launch.node.publish(launch.keys.control, "control", cmd="quit")
        want = {"channel"} | ({"cloud"} if launch.has_cloud and launch.procs["cloud"].poll() is None else set())
        want |= {name for name, p in launch.procs.items() if name.startswith("edge/") and p.poll() is None}
        deadline = time.monotonic() + 15  # a loaded machine may take seconds; it ends as soon as all are in
        while not want <= set(finals) and time.monotonic() < deadline:
            _drain(launch, finals, on_step, bar, recorder, timeout=0.1)
        finals["_missing"] = sorted(want - set(finals))
        if "channel" not in finals and "_link_late" in finals:
            finals["channel"] = {"stats": channel_stats_from_steps(finals), "from_steps": True}
        _emit_steps(finals, on_step, force=True)  # steps still waiting for the channel's counts
        from services.runner.timing_report import timing_report

        world = finals["world"]["summary"]["world"]
        report = timing_report(finals, world, int(finals["world"]["summary"].get("steps", 0)),
                               timing_for(cfg).to_dict(), host_cores(), runnable, launch.dilation, warnings,
                               jiffies)
    except BaseException:
        _close_metrics(launch, 0.0)
        raise
    finally:
        if bar:
            bar.close()
        launch.stop()
        recorder.close(metadata={"timing": json.dumps(report)} if report is not None else None)
    if "world" not in finals:
        _close_metrics(launch, 0.0)
        raise ServiceError(f"service: the world sent no final report (last step {last_t}); "
                           f"see {launch.run_dir}/world.log")
    summary = finals["world"]["summary"]
    summary = _merge(summary, finals, cfg, launch)
    summary["timing"] = report
    summary["wall_s"] = round(time.perf_counter() - t_start, 3)
    summary["recording"] = rec_path
    summary["run_dir"] = str(launch.run_dir)
    summary["plot"] = _plot(summary, launch.run_dir)
    (launch.run_dir / "summary.json").write_text(json.dumps(summary))
    if launch.metrics is not None:
        launch.metrics.on_summary(summary)
    _close_metrics(launch, metrics_linger_s)
    return summary


def _close_metrics(launch: "ServiceRun", linger_s: float) -> None:
    """Stop the run's metrics endpoint (after one scrape of the final values, at most ``linger_s``)."""
    m, launch.metrics = launch.metrics, None
    if m is not None:
        try:
            m.linger(linger_s)
        finally:
            m.close()


# How long a world step message waits for the channel's counts of the same step before it is handed
# on without them (they come from another process; without lockstep the world may close a step, e.g.
# at its deadline, before the channel has published that step's counts).
LINK_GRACE_S = 0.5


def _emit_steps(finals, on_step, force: bool = False) -> None:
    """Hand on the world's step messages in order, each with the channel's counts of its step
    (``packets``; None if they did not come within :data:`LINK_GRACE_S`, or ``force``)."""
    link = finals.setdefault("_link", {})
    pending = finals.setdefault("_pending", deque())
    now = time.monotonic()
    done_t = None
    while pending:
        recv, msg = pending[0]
        t = int(msg["t"])
        if t not in link and not force and now - recv < LINK_GRACE_S:
            break
        pending.popleft()
        msg["packets"] = link.pop(t, None)
        done_t = t
        if on_step is not None:
            on_step(msg)
    if done_t is not None:  # counts that came too late for their step
        for t in [t for t in link if t <= done_t]:
            del link[t]


def _drain(launch, finals, on_step, bar, recorder, timeout) -> int | None:
    """Handle queued metrics. Per-step callbacks get the world's step message with the channel's
    packet counts of that step merged in (``packets``), when the channel reported them; a step
    whose counts have not arrived yet waits for them (at most :data:`LINK_GRACE_S`), and so do
    the steps after it. Returns the last world step received."""
    last = None
    link = finals.setdefault("_link", {})
    pending = finals.setdefault("_pending", deque())
    metrics = launch.metrics
    item = launch.node.get(timeout)
    while item is not None:
        kind, msg, recv_ns, key = item
        if kind == "metrics":
            src = msg.get("source")
            if msg.get("final"):
                finals[src] = msg  # (a report sent again before its receipt came is the same report)
                if isinstance(src, str):
                    launch.node.publish(launch.keys.final_ack(src), schemas.Kind.CONTROL, cmd="ack")
            elif src == "channel":
                counts = msg.get("counts", {})
                link[int(msg["t"])] = counts
                # running totals: the packet counts stand even if the channel's final report is lost
                tot = finals.setdefault("_link_totals", {})
                for k, v in counts.items():
                    if isinstance(v, (int, float)):
                        tot[k] = tot.get(k, 0) + v
                late = msg.get("late")
                if isinstance(late, dict):  # the step's late counts (channel_emulator.process.LATE_COUNTERS)
                    after = int(late.get("ul_after_step", 0))
                    if after:  # exchanges of an earlier step, lost to its deadline after its counts went out
                        counts = {**counts, "attempted": counts.get("attempted", 0) + after,
                                  "lost_deadline": counts.get("lost_deadline", 0) + after}
                        for k in ("attempted", "lost_deadline"):
                            tot[k] = tot.get(k, 0) + after
                    acc = finals.setdefault("_link_late", {"late_steps": []})
                    for k, v in late.items():
                        if k == "late_step":
                            if v:
                                acc["late_steps"].append(int(msg["t"]))
                        elif isinstance(v, (int, float)):
                            acc[k] = acc.get(k, 0) + int(v)
                if metrics is not None:
                    metrics.on_channel_counts(counts)
            elif src == "world":
                pending.append((time.monotonic(), msg))
                if metrics is not None:
                    metrics.on_world_step(msg)
                last = int(msg["t"])
                if bar:
                    bar.update(1)
        item = launch.node.get(0)
    _emit_steps(finals, on_step)
    if metrics is not None:
        metrics.queues(launch.node.inbox.qsize(), len(pending))
    return last


def _latency(v) -> dict:
    return v if isinstance(v, dict) else percentiles_ms(v)


def channel_stats_from_steps(finals: dict) -> dict:
    """The channel's counts rebuilt from its per-step metrics, for a run whose channel final
    report never arrived (``missing_reports`` still names it): the packet counts, the late
    counters and the late steps; its latency samples and CPU time are in the final report only."""
    from channel_emulator.process import LATE_COUNTERS

    late = finals.get("_link_late", {})
    out = {k: int(late.get(k, 0)) for k in LATE_COUNTERS}
    out["late_steps"] = sorted(set(late.get("late_steps", [])))
    out["exchanges"] = dict(finals.get("_link_totals", {}))
    return out


def _merge(summary: dict, finals: dict, cfg: RunConfig, launch: ServiceRun) -> dict:
    world = summary.pop("world")
    ch = finals.get("channel", {}).get("stats", {})
    cl = finals.get("cloud", {}).get("stats", {})
    packets = summary["packets"]
    # the channel's final report, or (if it never came) the sum of its per-step counts
    exchanges = ch.get("exchanges") if "channel" in finals else finals.get("_link_totals", {})
    summary["channel_report"] = ("final" if "channel" in finals and not finals["channel"].get("from_steps")
                                 else "per-step metrics" if "channel" in finals else "none")
    for k in ("attempted", "delivered", "lost_fbl", "lost_deadline"):
        packets[k] = int((exchanges or {}).get(k, 0))
    for link in ("ul", "dl", "n_per_rb", "blocklength"):
        if link in ch:
            packets[link] = ch[link]
    summary["latency"] = {
        # the channel reports its latencies as percentiles (services.roles), older reports as samples
        "ul": _latency(ch.get("ul_latency_s", [])),
        "cloud": _latency(ch.get("cloud_latency_s", [])),
        "dl": percentiles_ms([x for k, f in finals.items() if k.startswith("edge/")
                              for x in f.get("stats", {}).get("dl_latency_s", [])]),
        "step": percentiles_ms(world["step_s"]),
        "overhead": percentiles_ms(world["overhead_s"]),
    }
    summary["deadline_misses"] = int(world["miss_steps"] + 0)
    summary["deadline_breakdown"] = {"missing_intents": world["missing_intents"],
                                     "clock_slips": len(world.get("clock_slips", [])),
                                     "ul_late": int(ch.get("ul_late_steps", 0)),
                                     "cloud_late": int(ch.get("cloud_late_steps", 0)),
                                     "grants_late": int(ch.get("grants_late_steps", 0)),
                                     # edges that got their grants after the UL deadline and sent no UL
                                     "ul_not_sent": sum(int(f.get("stats", {}).get("ul_after_deadline", 0))
                                                        for k, f in finals.items() if k.startswith("edge/")),
                                     # edge-steps closed at the UL deadline with no grants message yet
                                     # (the channel sends one every step): their agents took no part
                                     "grants_missing": sum(int(f.get("stats", {}).get("grants_missing", 0))
                                                           for k, f in finals.items() if k.startswith("edge/")),
                                     # UL packets that reached the channel after their step's DLs went out
                                     "ul_after_step": int(ch.get("ul_after_step", 0))}
    miss_steps = set(ch.get("late_steps", [])) | set(world.get("late_steps", []))
    summary["deadline_misses"] = max(summary["deadline_misses"], len(miss_steps))
    # Every intent an edge sent either arrived in time, arrived late, or is unaccounted for (a
    # message the bus lost: must be zero; the channel's drops are counted in `packets`).
    sent = sum(int(f.get("stats", {}).get("steps", 0)) for k, f in finals.items() if k.startswith("edge/"))
    got = int(world.get("intents_on_time", 0)) + int(world.get("late_intents", 0))
    summary["messages"] = {"intents_sent": sent, "intents_on_time": int(world.get("intents_on_time", 0)),
                           "intents_late": int(world.get("late_intents", 0)),
                           "unaccounted": max(0, sent - got) if sent else None}
    edge_stats = [f.get("stats", {}) for k, f in finals.items() if k.startswith("edge/")]
    per_step = [st["handler_cpu_s"] / st["steps"] for st in edge_stats if st.get("steps") and "handler_cpu_s" in st]
    summary["edge_cpu_ms_per_step"] = round(1e3 * sum(per_step) / len(per_step), 3) if per_step else None
    d2d = [st for st in edge_stats if "d2d_sent" in st]
    if d2d:  # the short-range exchange of hidden states (edge controllers with recurrent state only)
        summary["d2d"] = {k: sum(int(st.get(f"d2d_{k}", 0)) for st in d2d)
                          for k in ("sent", "needed", "heard", "missing", "late", "bad")}
        waits = [st["d2d_wait_s"] for st in d2d if isinstance(st.get("d2d_wait_s"), dict) and st["d2d_wait_s"]["n"]]
        summary["d2d"]["wait_ms_max"] = round(1e3 * max((w["max"] for w in waits), default=0.0), 3)
    obs_lat = [st["obs_latency_s"]["mean"] for st in edge_stats if isinstance(st.get("obs_latency_s"), dict)]
    summary["edge_obs_latency_ms_mean"] = round(1e3 * sum(obs_lat) / len(obs_lat), 3) if obs_lat else None
    if "controller" in cl:
        summary["cloud"] = cl["controller"]
    summary["faults"] = world["faults"]
    # processes whose final report did not arrive before the end (their stats are absent, not zero)
    summary["missing_reports"] = list(finals.get("_missing", []))
    summary["bad_messages"] = {"world": world["bad_messages"], "channel": ch.get("bad_messages", 0),
                               "cloud": cl.get("bad_messages", 0),
                               "edges": sum(int(st.get("bad_messages", 0)) for st in edge_stats)}
    # A message that decoded but made a step handler raise (a controller bug, say): counted and
    # shown with one of its errors, never silently swallowed.
    errors = {"world": int(world.get("handler_errors", 0)),
              "edges": sum(int(st.get("handler_errors", 0)) for st in edge_stats)}
    last = world.get("last_error") or next((st["last_error"] for st in edge_stats if st.get("last_error")), None)
    summary["handler_errors"] = {**errors, "example": last} if any(errors.values()) else errors
    summary["timing"] = timing_for(cfg).to_dict()
    summary["stopped"] = bool(world.get("stopped"))
    summary["run_id"] = launch.run_id
    return summary


def _plot(summary: dict, run_dir: Path) -> str | None:
    series = summary.get("series") or []
    if not series:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = [r["t"] for r in series]
    fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    ax[0].plot(t, [r["tnct"] for r in series], color="tab:blue")
    ax[0].set_ylabel("TNCT (cumulative)")
    ax[1].plot(t, [r.get("connected", 0) for r in series], label="UL-DL exchange ok", color="tab:green")
    ax[1].set_ylabel("agents")
    ax[1].set_xlabel("step")
    ax[1].legend(loc="upper right")
    fig.tight_layout()
    path = run_dir / "timeline.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return str(path)
