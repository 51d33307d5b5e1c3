"""Property-based API fuzzing: schemathesis generates requests from the control plane's own
OpenAPI schema against a real server with a token, none of which may end in a 5xx
(``not_a_server_error``, what ``schemathesis run --checks not_a_server_error`` checks):

* schemathesis' coverage phase: the boundary values of every constraint, valid and invalid;
* every operation, valid (positive) and invalid (negative) input, at least 25 examples each;
* the id-taking operations with ids that exist;
* stateful sequences along the schema's OpenAPI links (``schema.as_state_machine()``: submit an
  experiment or a sweep, then read, stop, delete it ...);
* and the same operations without the token: every one but ``/health`` answers 401.

(Driven through Hypothesis directly: schemathesis' pytest plugin does not load under pytest 9.)
"""
from __future__ import annotations

import httpx
import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis.errors import Unsatisfiable  # noqa: E402
from schemathesis import GenerationMode  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402

from services.control_plane.serverproc import ServerProcess  # noqa: E402

from tests.helpers import MAPS_DIR as MAPS  # noqa: E402

EXAMPLES = 25
TOKEN = "fuzz-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}

pytestmark = pytest.mark.timeout(240)


@pytest.fixture(scope="module")
def cp_server(tmp_path_factory):
    d = tmp_path_factory.mktemp("cpf")
    # K = 0: whatever valid experiment the fuzzer submits is queued, never run
    srv = ServerProcess(d / "runs", maps_dir=str(MAPS) if MAPS.is_dir() else None, max_parallel=0,
                        token=TOKEN).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def schema(cp_server):
    return schemathesis.openapi.from_url(f"{cp_server.url}/openapi.json", headers=AUTH)


@pytest.fixture(scope="module")
def operations(schema):
    ops = []
    for result in schema.get_all_operations():
        op = result.ok()
        if op.path.endswith("/stream"):
            continue  # an open-ended stream: its 404/401 answers are checked below, its events in test_api_lifecycle
        ops.append(op)
    assert len(ops) >= 18, [f"{o.method} {o.path}" for o in ops]
    return ops


def _call(case, base_url: str):
    return case.call_and_validate(base_url=base_url, headers=AUTH, checks=[not_a_server_error], timeout=30)


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE], ids=["positive", "negative"])
def test_no_server_errors(cp_server, operations, mode):
    failures = []
    seen: dict[str, int] = {}
    for op in operations:
        label = f"{op.method.upper()} {op.path}"
        try:
            strategy = op.as_strategy(generation_mode=mode)
        except Exception as e:  # an operation without negatable parts
            if mode is GenerationMode.NEGATIVE:
                continue
            raise AssertionError(f"{label}: {e}") from e

        @settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True,
                  database=None)
        @given(strategy)
        def run(case):
            seen[label] = seen.get(label, 0) + 1
            _call(case, cp_server.url)

        try:
            run()
        except Unsatisfiable:
            # nothing in this operation can be made invalid (e.g. only a free-form string id)
            assert mode is GenerationMode.NEGATIVE, f"{label}: no valid input generated"
        except Exception as e:  # collect every operation's failure, not only the first
            failures.append(f"{label}: {str(e)[:800]}")
    assert not failures, "\n\n".join(failures)
    if mode is GenerationMode.POSITIVE:
        # every operation got its examples (GET /health takes no input: Hypothesis sends its one request)
        few = {k: n for k, n in seen.items() if n < EXAMPLES and k != "GET /health"}
        assert not few and len(seen) == len(operations), (few, sorted(seen))
    assert httpx.get(cp_server.url + "/health", timeout=10).json()["ok"] is True


def test_coverage_phase_no_server_errors(schema, cp_server, operations):
    """Schemathesis' coverage phase (what ``schemathesis run`` does first): per operation, the boundary
    values of every constraint, valid and invalid (a name of exactly the maximum length and one more,
    each enum value and a value outside it, a missing required field, a wrong type ...). This is the
    phase that found ``POST /experiments`` with a 256-character ``scen`` answering 500."""
    failures, sent = [], 0
    longest = {"map": 0, "scen": 0}
    for op in operations:
        gen = schema.config.generation_for(operation=op)
        for case in schema.iter_coverage_cases(op, generation_modes=[GenerationMode.POSITIVE,
                                                                     GenerationMode.NEGATIVE], generation_config=gen):
            sent += 1
            if isinstance(case.body, dict):
                for k in longest:
                    if isinstance(case.body.get(k), str):
                        longest[k] = max(longest[k], len(case.body[k]))
            try:
                _call(case, cp_server.url)
            except Exception as e:
                failures.append(f"{op.method.upper()} {op.path} {case.body!r:.200}: {str(e)[:600]}")
    assert not failures, "\n\n".join(failures[:20])
    assert sent >= 10 * len(operations), sent
    # names at (and one past) the maximum length were sent
    from services.control_plane.models import NAME_MAX

    assert longest["map"] >= NAME_MAX and longest["scen"] >= NAME_MAX, longest


def test_no_server_errors_on_existing_ids(cp_server, operations):
    """The id-taking operations with ids that exist (a queued experiment, a sweep), the rest fuzzed."""
    with httpx.Client(base_url=cp_server.url, timeout=30, headers=AUTH) as c:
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
            _call(case, cp_server.url)

        try:
            run()
        except Exception as e:
            failures.append(f"{op.method.upper()} {op.path} {params}: {str(e)[:800]}")
    assert not failures, "\n\n".join(failures)


def test_stateful_links_no_server_errors(cp_server):
    """Sequences along the OpenAPI links: a submitted experiment or sweep is read, stopped, deleted ..."""
    from hypothesis.stateful import run_state_machine_as_test

    schema = schemathesis.openapi.from_url(f"{cp_server.url}/openapi.json", headers=AUTH)

    @schema.hook
    def map_body(context, body):
        # A random grid almost never names valid configs, so half of the generated sweeps get a
        # small valid grid: then the links from a created sweep are followed too.
        op = context.operation
        if op is not None and op.path == "/sweeps" and isinstance(body, dict) and len(repr(body)) % 2:
            body = dict(body, grid={"seed": [0, 1]}, base={"map": "gen:empty:8x8", "agents": 2, "steps": 3})
        return body

    spec = httpx.get(cp_server.url + "/openapi.json", headers=AUTH, timeout=10).json()
    links = {name for path in spec["paths"].values() for op in path.values()
             for resp in op.get("responses", {}).values() for name in resp.get("links", {})}
    assert {"GetExperiment", "GetMetrics", "StopExperiment", "DeleteExperiment", "GetSweep", "DeleteSweep"} <= links
    base_url = cp_server.url
    calls: list[tuple[str, int]] = []

    class Machine(schema.as_state_machine()):
        def get_call_kwargs(self, case):
            return {"base_url": base_url, "headers": AUTH, "timeout": 30}

        def before_call(self, case):
            case.headers = {**(case.headers or {}), **AUTH}  # the generated cases' own auth header aside

        def after_call(self, response, case):
            calls.append((f"{case.operation.method.upper()} {case.operation.path}", response.status_code))

        def validate_response(self, response, case, additional_checks=None, **kwargs):
            case.validate_response(response, checks=[not_a_server_error], transport_kwargs=kwargs)

    run_state_machine_as_test(Machine, settings=settings(max_examples=40, stateful_step_count=6, deadline=None,
                                                         derandomize=True, database=None,
                                                         suppress_health_check=list(HealthCheck)))
    assert not [c for c in calls if c[1] >= 500], calls
    # the links were followed: operations on an id that a POST had just created, answered 2xx
    followed = {op for op, status in calls if "{" in op and 200 <= status < 300}
    assert any(op.startswith("GET /experiments/{eid}") for op in followed), sorted(set(calls))
    from collections import Counter
    print(len(calls), sorted(Counter(calls).items()))
    assert any(op.startswith(("GET /sweeps/{sid}", "DELETE /sweeps/{sid}", "POST /sweeps/{sid}")) for op in followed), \
        sorted(set(calls))


def test_every_operation_needs_the_token(cp_server, operations):
    """With a token configured, reads, the live stream and the dashboard's lookups answer 401 without
    it (and with a wrong one); only /health is open, and then says no more than liveness."""
    with httpx.Client(base_url=cp_server.url, timeout=30, headers=AUTH) as c:
        eid = c.post("/experiments", json={"map": "gen:random:12x12:0.1", "agents": 3, "steps": 5}).json()["id"]
        sid = c.post("/sweeps", json={"grid": {"seed": [0]}, "base": {"map": "gen:empty:8x8", "agents": 2}}).json()["id"]
        assert c.get(f"/experiments/{eid}").status_code == 200
    paths = {(op.method.upper(), op.path) for op in operations} | {("GET", "/experiments/{eid}/stream")}
    assert ("GET", "/experiments") in paths and ("GET", "/maps") in paths
    with httpx.Client(base_url=cp_server.url, timeout=30) as anon:
        for method, path in sorted(paths):
            url = path.replace("{eid}", eid).replace("{sid}", sid)
            body = {} if method == "POST" else None
            for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Basic {TOKEN}"}):
                r = anon.request(method, url, json=body, headers=headers)
                if path == "/health":
                    assert r.status_code == 200 and set(r.json()) == {"ok", "schema_version", "auth"}, r.text
                else:
                    assert r.status_code == 401, (method, url, headers, r.status_code, r.text)
                    assert r.json()["detail"].startswith("missing or wrong API token"), r.text
        # the experiment and the sweep are untouched
        assert httpx.get(f"{cp_server.url}/experiments/{eid}", headers=AUTH).json()["status"] == "queued"
        assert httpx.get(f"{cp_server.url}/sweeps/{sid}", headers=AUTH).status_code == 200
        # the dashboard shell itself is open (it asks for the token), and so is the schema
        assert anon.get("/").status_code == 200 and anon.get("/static/app.js").status_code == 200
        assert anon.get("/openapi.json").status_code == 200
