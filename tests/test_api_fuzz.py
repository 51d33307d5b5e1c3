"""Property-based API fuzzing: schemathesis generates requests from the control plane's own
OpenAPI schema, valid (positive) and invalid (negative), against a real server; none may end in
a 5xx. (Driven through Hypothesis directly: schemathesis' pytest plugin does not load under
pytest 9.)"""
from __future__ import annotations


import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis.errors import Unsatisfiable  # noqa: E402
from schemathesis import GenerationMode  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402

from services.control_plane.serverproc import ServerProcess  # noqa: E402

from tests.helpers import MAPS_DIR as MAPS
EXAMPLES = 30


@pytest.fixture(scope="module")
def cp_server(tmp_path_factory):
    d = tmp_path_factory.mktemp("cpf")
    # K = 0: whatever valid experiment the fuzzer submits is queued, never run
    srv = ServerProcess(d / "runs", maps_dir=str(MAPS) if MAPS.is_dir() else None, max_parallel=0).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def operations(cp_server):
    schema = schemathesis.openapi.from_url(f"{cp_server.url}/openapi.json")
    ops = []
    for result in schema.get_all_operations():
        op = result.ok()
        if op.path.endswith("/stream"):
            continue  # an open-ended stream; covered by tests/test_api_lifecycle.py
        ops.append(op)
    assert len(ops) >= 15, [f"{o.method} {o.path}" for o in ops]
    return ops


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE], ids=["positive", "negative"])
def test_no_server_errors(cp_server, operations, mode):
    failures = []
    for op in operations:
        try:
            strategy = op.as_strategy(generation_mode=mode)
        except Exception as e:  # an operation without negatable parts
            if mode is GenerationMode.NEGATIVE:
                continue
            raise AssertionError(f"{op.method} {op.path}: {e}") from e

        @settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True,
                  database=None)
        @given(strategy)
        def run(case):
            case.call_and_validate(base_url=cp_server.url, checks=[not_a_server_error], timeout=30)

        try:
            run()
        except Unsatisfiable:
            # nothing in this operation can be made invalid (e.g. only a free-form string id)
            assert mode is GenerationMode.NEGATIVE, f"{op.method} {op.path}: no valid input generated"
        except Exception as e:  # collect every operation's failure, not only the first
            failures.append(f"{op.method.upper()} {op.path}: {str(e)[:800]}")
    assert not failures, "\n\n".join(failures)
    # and the server is still healthy
    import httpx

    assert httpx.get(cp_server.url + "/health", timeout=10).json()["ok"] is True


def test_no_server_errors_on_existing_ids(cp_server, operations):
    """The id-taking operations with ids that exist (a queued experiment, a sweep), the rest fuzzed."""
    import httpx

    with httpx.Client(base_url=cp_server.url, timeout=30) as c:
        cfg = {"map": "gen:random:12x12:0.1", "agents": 3, "steps": 5}
        eids = [c.post("/experiments", json=cfg).json()["id"] for _ in range(3)]
        sid = c.post("/sweeps", json={"grid": {"seed": [0, 1]}, "base": cfg}).json()["id"]
    failures = []
    for op in operations:
        names = {p.name for p in op.path_parameters}
        if not names:
            continue
        params = {"eid": eids[0]} if "eid" in names else {"sid": sid}
        if op.method.upper() in ("DELETE", "POST"):
            params = {"eid": eids[1]} if "eid" in names else {"sid": sid}

        @settings(max_examples=10, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True,
                  database=None)
        @given(op.as_strategy(path_parameters=params))
        def run(case):
            case.call_and_validate(base_url=cp_server.url, checks=[not_a_server_error], timeout=30)

        try:
            run()
        except Exception as e:
            failures.append(f"{op.method.upper()} {op.path} {params}: {str(e)[:800]}")
    assert not failures, "\n\n".join(failures)
