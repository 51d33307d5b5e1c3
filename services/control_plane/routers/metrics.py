"""``GET /metrics``: the control plane's Prometheus metrics and those of its running experiments.

The control plane's own: experiments by status, the experiments running now, its process (CPU,
resident memory, open files). Each running service-mode experiment's launcher serves its own metrics
on a loopback port (services/runner/prometheus.py, address in ``<data-dir>/<id>/metrics.json``);
this endpoint fetches them at scrape time and adds an ``experiment`` label, so one scrape target
sees everything. ``GET /metrics/targets`` lists the same launcher endpoints in Prometheus's HTTP
service-discovery format, for scraping them directly. See docs/metrics.md.
"""
from __future__ import annotations

import json
import urllib.request

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, ProcessCollector, generate_latest
from prometheus_client.core import GaugeMetricFamily, Metric
from prometheus_client.parser import text_string_to_metric_families

from ..store import STATUSES
from . import R401, cp, require_token

router = APIRouter(tags=["metrics"], dependencies=[Depends(require_token)], responses=R401)

RUN_SCRAPE_TIMEOUT_S = 1.0  # a run's endpoint that does not answer in time is left out of this scrape


def _run_endpoints(c) -> dict[str, str]:
    """experiment id -> the loopback address its launcher serves metrics on (running ones only)."""
    out = {}
    for eid in c.dispatcher.running():
        try:
            addr = json.loads((c.settings.data_dir / eid / "metrics.json").read_text())["address"]
        except (OSError, ValueError, KeyError, TypeError):
            continue  # a batch run, or a service run not started yet
        if isinstance(addr, str) and addr.startswith("127.0.0.1:"):
            out[eid] = addr
    return out


class _ControlPlane:
    def __init__(self, c):
        self.c = c

    def collect(self):
        store = self.c.store
        g = GaugeMetricFamily("cdc_experiments", "Experiments in the store, by status", labels=["status"])
        for status in STATUSES:
            g.add_metric([status], float(store.list_experiments(status=status, limit=1)[1]))
        yield g
        running = self.c.dispatcher.running()
        yield GaugeMetricFamily("cdc_experiments_running", "Experiments running now (worker processes or tasks)",
                                value=float(len(running)))
        yield from _federated(_run_endpoints(self.c))


def _federated(endpoints: dict[str, str]):
    """The running experiments' metrics, one family per name across runs, each sample labelled
    with its ``experiment``."""
    families: dict[str, Metric] = {}
    for eid, addr in sorted(endpoints.items()):
        try:
            with urllib.request.urlopen(f"http://{addr}/metrics", timeout=RUN_SCRAPE_TIMEOUT_S) as r:
                text = r.read().decode("utf-8")
        except OSError:
            continue  # the run ended between listing and fetching
        for fam in text_string_to_metric_families(text):
            out = families.get(fam.name)
            if out is None:
                out = families[fam.name] = Metric(fam.name, fam.documentation, fam.type, fam.unit)
            for s in fam.samples:
                out.add_sample(s.name, {**s.labels, "experiment": eid}, s.value, s.timestamp)
    yield from families.values()


def _registry(request: Request) -> CollectorRegistry:
    reg = getattr(request.app.state, "metrics_registry", None)
    if reg is None:
        reg = CollectorRegistry()
        ProcessCollector(registry=reg)
        reg.register(_ControlPlane(cp(request)))
        request.app.state.metrics_registry = reg
    return reg


@router.get("/metrics", operation_id="metrics", include_in_schema=False)
def metrics(request: Request):
    return Response(generate_latest(_registry(request)), media_type=CONTENT_TYPE_LATEST)


@router.get("/metrics/targets", operation_id="metrics_targets", include_in_schema=False)
def metrics_targets(request: Request):
    """Prometheus HTTP service discovery (``http_sd_configs``): one target per running service run."""
    return [{"targets": [addr], "labels": {"experiment": eid}} for eid, addr in _run_endpoints(cp(request)).items()]
