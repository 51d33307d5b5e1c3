"""Prometheus metrics of one service-mode run, served by its launcher (see docs/metrics.md).

The launcher already receives every step's world message and the channel's counts of each step,
and every process's final report: it turns them into Prometheus metrics on one loopback endpoint
(``/metrics``), so the role processes need no HTTP server of their own. What only a process knows
at its end (bad bus messages, handler errors) is counted when its final report arrives; the
processes' resident memory is read from ``/proc`` at each scrape (by PID: the launcher started
them). The address is written to ``<run_dir>/metrics.json`` while the endpoint serves.
"""
from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path
from wsgiref.simple_server import WSGIRequestHandler, WSGIServer, make_server

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, make_wsgi_app
from prometheus_client.core import GaugeMetricFamily

# 1 ms .. 5 s: a step is T_pkt (default 100 ms) or, in lockstep, as long as its slowest role takes
STEP_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 5.0)
LOSS_CAUSES = {"lost_fbl": "fbl", "lost_deadline": "deadline"}
_PAGE = 4096 if not hasattr(os, "sysconf") else os.sysconf("SC_PAGE_SIZE")


def rss_bytes(pid: int) -> int | None:
    """Resident memory of process ``pid`` (Linux ``/proc``), None if it is gone or unreadable."""
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * _PAGE
    except (OSError, ValueError, IndexError):
        return None


class _Processes:
    """Scrape-time gauges of the launcher's children: resident memory and whether each runs."""

    def __init__(self, launch):
        self.launch = launch

    def collect(self):
        rss = GaugeMetricFamily("cdc_process_resident_memory_bytes",
                                "Resident memory of each process of the run", labels=["run_id", "process"])
        up = GaugeMetricFamily("cdc_process_up", "1 while the process runs", labels=["run_id", "process"])
        rid = self.launch.run_id
        procs = [("launcher", os.getpid(), True)] + [(name, p.pid, p.poll() is None)
                                                      for name, p in list(self.launch.procs.items())]
        for name, pid, running in procs:
            up.add_metric([rid, name], 1.0 if running else 0.0)
            r = rss_bytes(pid) if running else None
            if r is not None:
                rss.add_metric([rid, name], float(r))
        yield rss
        yield up


class _QuietHandler(WSGIRequestHandler):
    def log_message(self, format, *args):  # no access log on the run's stderr
        pass


class RunMetrics:
    """The run's metrics registry and its HTTP endpoint (127.0.0.1 only)."""

    def __init__(self, launch, port: int = 0, host: str = "127.0.0.1"):
        if host not in ("127.0.0.1", "::1", "localhost"):
            raise ValueError(f"metrics_host: {host} is not a loopback address")
        self.launch = launch
        reg = self.registry = CollectorRegistry()
        run = ["run_id"]
        self.steps = Counter("cdc_steps", "World steps completed", run, registry=reg)
        self.tasks = Counter("cdc_tasks_completed", "Tasks completed (TNCT so far)", run, registry=reg)
        self.step_seconds = Histogram("cdc_step_duration_seconds", "Time from a step's start until its inputs "
                                      "were complete (the world's step latency)", run, buckets=STEP_BUCKETS,
                                      registry=reg)
        self.missing_intents = Counter("cdc_missing_intents", "Agents whose intent missed its step (taken as stay)",
                                       run, registry=reg)
        self.attempted = Counter("cdc_packets_attempted", "UL-DL exchanges attempted", run, registry=reg)
        self.delivered = Counter("cdc_packets_delivered", "UL-DL exchanges delivered", run, registry=reg)
        self.lost = Counter("cdc_packets_lost", "UL-DL exchanges lost, by cause", run + ["cause"], registry=reg)
        self.deadline_misses = Counter("cdc_deadline_misses", "Steps with a deadline miss (as in the run summary)",
                                       run, registry=reg)
        self.bad = Counter("cdc_bad_messages", "Undecodable or wrong-version bus messages, by process "
                           "(from its final report)", run + ["process"], registry=reg)
        self.handler_errors = Counter("cdc_handler_errors", "Messages whose handler raised, by process",
                                      run + ["process"], registry=reg)
        self.queue = Gauge("cdc_launcher_queue_depth", "Messages waiting in the launcher's inbox, and world steps "
                           "waiting for the channel's counts", run + ["queue"], registry=reg)
        self.finished = Gauge("cdc_run_finished", "1 once the run summary is final (every counter complete)", run,
                              registry=reg)
        reg.register(_Processes(launch))
        self.rid = launch.run_id
        for c in (self.steps, self.tasks, self.missing_intents, self.attempted, self.delivered,
                  self.deadline_misses, self.step_seconds):
            c.labels(self.rid)
        for cause in LOSS_CAUSES.values():
            self.lost.labels(self.rid, cause)
        self.finished.labels(self.rid).set(0)
        self._final_at: float | None = None
        self._scraped_after_final = threading.Event()
        app = make_wsgi_app(reg)

        def counting(environ, start_response):
            # a scrape that began after the run was final carries the final values
            final_before = self._final_at is not None
            out = app(environ, start_response)
            if final_before and environ.get("PATH_INFO", "/") in ("/metrics", "/"):
                self._scraped_after_final.set()
            return out

        try:
            self.server: WSGIServer = make_server(host, port, counting, handler_class=_QuietHandler)
        except OSError as e:
            raise ValueError(f"metrics_port: cannot listen on {host}:{port} ({e.strerror or e})") from None
        self.port = self.server.server_port
        self.address = f"{host}:{self.port}"
        self._thread = threading.Thread(target=self.server.serve_forever, name="metrics-http", daemon=True)
        self._thread.start()
        self._address_file = Path(launch.run_dir) / "metrics.json"
        self._address_file.write_text(json.dumps({"address": self.address,
                                                                       "path": "/metrics"}))

    # ------------------------------------------------------------------ feeding
    def on_world_step(self, msg: dict) -> None:
        self.steps.labels(self.rid).inc()
        self.tasks.labels(self.rid).inc(int(msg.get("completed", 0)))
        self.step_seconds.labels(self.rid).observe(float(msg.get("step_s", 0.0)))
        self.missing_intents.labels(self.rid).inc(int(msg.get("missing_intents", 0)))

    def on_channel_counts(self, counts: dict) -> None:
        self.attempted.labels(self.rid).inc(int(counts.get("attempted", 0)))
        self.delivered.labels(self.rid).inc(int(counts.get("delivered", 0)))
        for k, cause in LOSS_CAUSES.items():
            self.lost.labels(self.rid, cause).inc(int(counts.get(k, 0)))

    def queues(self, inbox: int, pending: int) -> None:
        self.queue.labels(self.rid, "inbox").set(inbox)
        self.queue.labels(self.rid, "pending_steps").set(pending)

    def on_summary(self, summary: dict) -> None:
        """The run's end: what only the final reports know (per-process bad messages and handler
        errors, the steps with a deadline miss, the last step's UL packets that reached the channel
        after its DLs had gone out); then the run is marked finished."""
        packets = summary.get("packets") or {}
        for counter, key in ((self.attempted.labels(self.rid), "attempted"),
                             (self.delivered.labels(self.rid), "delivered"),
                             *((self.lost.labels(self.rid, c), k) for k, c in LOSS_CAUSES.items())):
            short = int(packets.get(key, 0)) - counter._value.get()
            if short > 0:  # (a counter only rises: one the per-step counts overran stays, and tests catch it)
                counter.inc(short)
        for proc, n in (summary.get("bad_messages") or {}).items():
            self.bad.labels(self.rid, proc).inc(int(n))
        errors = summary.get("handler_errors") or {}
        for proc in ("world", "edges"):
            self.handler_errors.labels(self.rid, proc).inc(int(errors.get(proc, 0)))
        self.deadline_misses.labels(self.rid).inc(int(summary.get("deadline_misses", 0)))
        self.finished.labels(self.rid).set(1)
        self._final_at = time.monotonic()

    def linger(self, timeout_s: float) -> bool:
        """Keep serving until one scrape after the run's end (at most ``timeout_s``): the final
        values reach the scraper. True if it came."""
        if timeout_s <= 0:
            return self._scraped_after_final.is_set()
        return self._scraped_after_final.wait(timeout_s)

    def close(self) -> None:
        """Stop serving; the address file goes too (it names a live endpoint only)."""
        self._address_file.unlink(missing_ok=True)
        self.server.shutdown()
        self.server.server_close()
        self._thread.join(timeout=5)
