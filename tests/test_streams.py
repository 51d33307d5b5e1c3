"""Random stream ids are named once (services/mapf/rng.py) and used everywhere: a run's streams
are distinct, and no product code keys a generator or keyed uniforms with a bare number."""
from __future__ import annotations

import ast
from pathlib import Path

from services.mapf import rng

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("services", "edge_agent", "cloud_server", "channel_emulator")


def test_run_streams_are_distinct():
    assert len(set(rng.RUN_STREAMS.values())) == len(rng.RUN_STREAMS), rng.RUN_STREAMS
    assert {"ENV_KERNEL", "ENV_GOALS", "ENV_STARTS", "EDGE_SELECT", "EDGE_ESCAPE", "CHANNEL"} <= set(rng.RUN_STREAMS)


def _literal_streams(path: Path) -> list[str]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if not isinstance(node, ast.Call):
            continue
        name = getattr(node.func, "attr", getattr(node.func, "id", ""))
        stream = None
        if name == "default_rng" and node.args and isinstance(node.args[0], (ast.List, ast.Tuple)):
            elts = node.args[0].elts
            stream = elts[1] if len(elts) > 1 else None
        elif name == "keyed_uniforms" and len(node.args) > 1:
            stream = node.args[1]
        if isinstance(stream, ast.Constant):
            out.append(f"{path.relative_to(ROOT)}:{node.lineno} {name}(..., {stream.value!r})")
    return out


def test_no_bare_stream_numbers():
    found = [hit for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py")) for hit in _literal_streams(p)]
    assert not found, "name these streams in services/mapf/rng.py: " + "; ".join(found)
