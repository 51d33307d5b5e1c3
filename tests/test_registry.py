"""No silent fallbacks: every registered controller and every CLI command group exists, and a
missing one is an error, not an entry quietly left out."""
from __future__ import annotations

import pytest

import services.cli as cli
from edge_agent.controllers import EDGE_CONTROLLERS, resolve
from services.runner import controllers
from services.runner.controllers import CONTROLLERS, ControllerSpec


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_every_registered_controller_resolves(name):
    spec = CONTROLLERS[name]
    assert isinstance(spec.edge, type) and callable(spec.edge.act)
    # the edge process gets the class by its name in edge_agent's own table, the same class
    assert spec.edge_ref in EDGE_CONTROLLERS and resolve(spec.edge_ref) is spec.edge
    if spec.cloud is None:
        assert spec.cloud_mode == "none"
    else:
        cls = spec.cloud_class()
        assert isinstance(cls, type) and callable(cls.plan), name
        assert spec.cloud_mode == cls.mode in ("override", "residual")
        # the traits the table states (so the launcher and the channel import no cloud module)
        # are the class's own
        assert set(spec.cloud_traits) == {"mode", "allocates", "reads_sender_hidden"}, name
        for trait, value in spec.cloud_traits.items():
            assert value == getattr(cls, trait, False), (name, trait)


def test_reading_hybrids_traits_imports_no_torch():
    """The launcher and the channel read cloud_mode / allocates_dl / reads_sender_hidden; for hybrid
    that once imported cloud_server.hybrid, hence torch (2-3 s of CPU in each process)."""
    import subprocess
    import sys

    code = ("import sys; from services.runner.controllers import CONTROLLERS as C; "
            "s = C['hybrid']; print(s.cloud_mode, s.allocates_dl, s.reads_sender_hidden, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["residual", "True", "False", "False"]


def test_registry_offers_every_entry():
    assert set(CONTROLLERS) == {s.name for s in controllers._ALL}


def test_edge_table_names_each_class_by_its_own_name():
    assert all(cls.name == name for name, cls in EDGE_CONTROLLERS.items())
    assert {s.edge for s in controllers._ALL} == set(EDGE_CONTROLLERS.values())


def test_a_missing_controller_module_fails_loudly():
    def ghost():
        from cloud_server.no_such_module import Ghost  # noqa: F401

    spec = ControllerSpec("ghost", EDGE_CONTROLLERS["stay"], ghost)
    with pytest.raises(ModuleNotFoundError):
        spec.make_cloud()
    with pytest.raises(ModuleNotFoundError):
        resolve("edge_agent.no_such_module:Ghost")


def test_an_unknown_edge_name_is_a_one_line_error():
    with pytest.raises(ValueError, match="--local: unknown edge controller 'nope'"):
        resolve("nope")
    with pytest.raises(ValueError, match="has no 'Ghost'"):
        resolve("edge_agent.stay:Ghost")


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
    here = {p.stem for p in Path(cli.__file__).parent.glob("*.py")} - {"__init__", "__main__", "commands", "errors"}
    assert here == listed
    assert all(callable(g.register) for g in commands.GROUPS)


def test_every_bench_family_registers():
    from services.cli import bench

    parser = cli.build_parser()
    bench_parser = parser._subparsers._group_actions[0].choices["bench"]
    names = set(bench_parser._subparsers._group_actions[0].choices)
    assert len(names) >= len(bench.FAMILIES) and {"sim", "radio", "service", "api"} <= names
