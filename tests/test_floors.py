"""The floors of DESIGN.md, enforced: import-linter's contracts (pyproject.toml, [tool.importlinter])
must hold, and every package under services/ must sit on a named floor (a new package cannot
slip past the contracts by not being listed)."""
from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _contracts() -> list[dict]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]


def test_import_contracts_hold():
    exe = shutil.which("lint-imports", path=str(Path(sys.executable).parent)) or shutil.which("lint-imports")
    assert exe, "lint-imports not installed (pip install -e '.[test]')"
    r = subprocess.run([exe, "--no-cache", "--no-logo"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert "0 broken" in r.stdout


def test_every_services_package_is_on_a_floor():
    floors = next(c for c in _contracts() if c["id"] == "floors")["layers"]
    named = {m.strip().strip("()") for layer in floors for m in layer.replace("|", ":").split(":")}
    packages = {f"services.{p.name}" for p in (ROOT / "services").iterdir() if (p / "__init__.py").exists()}
    assert packages - named == set(), f"add these to the floors contract in pyproject.toml: {packages - named}"
    for top in ("edge_agent", "cloud_server", "channel_emulator"):
        assert top in named


def test_edge_contract_names_the_heavy_imports():
    forbidden = next(c for c in _contracts() if c["id"] == "edge-numpy-only")["forbidden_modules"]
    assert {"torch", "numba", "scipy"} <= set(forbidden)


def test_nothing_outside_the_cli_imports_it():
    """The CLI is argument parsing and printing on top of the library: the contract protects it, and
    deploy/ (outside the linted packages) calls the library too."""
    cli = next(c for c in _contracts() if c["id"] == "cli-on-top")
    assert cli["type"] == "protected"
    assert cli["protected_modules"] == cli["allowed_importers"] == ["services.cli"]
    for path in (ROOT / "deploy").glob("*.py"):
        text = path.read_text()
        assert "from services.cli" not in text and "import services.cli" not in text, path
