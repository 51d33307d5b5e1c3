"""No silent fallbacks: every registered controller and every CLI command group exists, and a
missing one is an error, not an entry quietly left out."""
from __future__ import annotations

import importlib

import pytest

import services.cli as cli
from services.runner import controllers
from services.runner.controllers import CONTROLLERS, ControllerSpec


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_every_registered_controller_resolves(name):
    spec = CONTROLLERS[name]
    for ref in (spec.edge, spec.cloud):
        if ref is not None:
            mod, cls = ref.split(":")
            assert isinstance(getattr(importlib.import_module(mod), cls), type), ref


def test_registry_offers_every_entry():
    assert set(CONTROLLERS) == {s.name for s in controllers._ALL}


def test_a_missing_controller_module_fails_loudly():
    spec = ControllerSpec("ghost", "edge_agent.no_such_module:Ghost")
    with pytest.raises(ModuleNotFoundError):
        spec.make_edge()


def test_every_command_group_registers():
    parser = cli.build_parser()
    names = set(parser._subparsers._group_actions[0].choices)
    assert {"run", "serve", "world", "edge", "channel", "cloud", "launch", "bench"} <= names


def test_every_command_module_is_in_the_one_table():
    """Every module of services/cli/ is a command group of the table in services/cli/commands.py or a
    bench family of services/cli/bench.py: none is left out of the CLI silently."""
    from pathlib import Path

    from services.cli import bench, commands

    listed = {g.__name__.rsplit(".", 1)[1] for g in commands.GROUPS}
    listed |= {f.__module__.rsplit(".", 1)[1] for f in bench.FAMILIES}
    here = {p.stem for p in Path(cli.__file__).parent.glob("*.py")} - {"__init__", "__main__", "commands"}
    assert here == listed
    assert all(callable(g.register) for g in commands.GROUPS)


def test_every_bench_family_registers():
    from services.cli import bench

    parser = cli.build_parser()
    bench_parser = parser._subparsers._group_actions[0].choices["bench"]
    names = set(bench_parser._subparsers._group_actions[0].choices)
    assert len(names) >= len(bench.FAMILIES) and {"sim", "radio", "service", "api"} <= names
