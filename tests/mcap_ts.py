"""The official TypeScript MCAP reader (``@mcap/core``'s ``McapIndexedReader``, what Foxglove
seeks with), run through ``tools/mcap-ts/read_indexed.mjs``. ``make setup`` installs it; a
missing node or package is an error here, never a skip."""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

TOOLS = Path(__file__).resolve().parents[1] / "tools" / "mcap-ts"


def node() -> str:
    exe = shutil.which("node")
    assert exe, "node is not installed: the official MCAP reader needs Node.js (apt-get install nodejs)"
    missing = [p for p in ("@mcap/core", "@mcap/nodejs", "@mcap/support", "@foxglove/schemas")
               if not (TOOLS / "node_modules" / p / "package.json").is_file()]
    assert not missing, f"{', '.join(missing)} not installed in {TOOLS}/node_modules: run `make setup`"
    return exe


def read_indexed(path: str | Path) -> dict:
    """The TypeScript indexed reader's view of ``path``: messages, per-topic counts, chunks, statistics."""
    out = subprocess.run([node(), str(TOOLS / "read_indexed.mjs"), str(path)], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, f"McapIndexedReader failed on {path}: {out.stderr.strip()[-2000:]}"
    return json.loads(out.stdout)


def foxglove_schemas() -> dict:
    """Foxglove's published JSON Schemas (npm ``@foxglove/schemas``) of the types we record."""
    out = subprocess.run([node(), str(TOOLS / "foxglove_schemas.mjs")], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)
