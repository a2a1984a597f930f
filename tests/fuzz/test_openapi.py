"""Schemathesis against the real ``afm serve``: every route of its own OpenAPI schema, with bad input too.

The schema is the one the running service publishes (``/openapi.json``);
every request carries the operator token and one fixed ``X-AFM-Client``
name, so control routes (land, sweep, selector, design jobs, the lease) are
reached and not just refused with 401/409. Generated requests may move the
tip on the simulated target; that is fine. What must hold for every request:

* never a 5xx (``not_a_server_error``);
* the status code, content type and body are the ones the schema documents
  (a 422 is the located ``ValidationErrorResponse``, other errors the
  one-sentence ``ErrorResponse``);
* bad input (negative mode) is refused with a 4xx (``negative_data_rejection``);
* a method the path does not have is a 405 (``unsupported_method``) whose
  ``Allow`` lists every method the schema gives the path
  (:func:`allow_lists_every_method`);
* schema-valid setpoints and preset names are accepted: the schema carries
  the ranges and names the service checks (issue 10, item 7).

Afterwards the live loop still runs: its time goes on advancing.

(Schemathesis' own pytest integration, ``schemathesis.pytest.from_fixture``,
does not run on pytest 9; each operation is driven here through its
Hypothesis strategy instead, ``APIOperation.as_strategy``.)
"""

from __future__ import annotations

import collections
import itertools
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    response_schema_conformance,
    status_code_conformance,
    unsupported_method,
)

from tests.service.conftest import serve_cli, wait_loop

pytestmark = [pytest.mark.xdist_group("fuzz-openapi"), pytest.mark.slow]

#: the one client name of every generated request: it takes the control lease and keeps renewing it
CLIENT = "fuzz"


@schemathesis.check
def allow_lists_every_method(ctx, response, case) -> bool | None:
    """A 405's ``Allow`` holds exactly the methods the schema documents for the path (not just one route's)."""
    if response.status_code != 405:
        return None
    documented = {m.upper() for m in case.operation.schema.raw_schema["paths"][case.operation.path]}
    allowed = {m.strip() for m in response.headers.get("allow", [""])[0].split(",") if m.strip()}
    if allowed != documented:
        raise AssertionError(f"405 on {case.operation.path}: Allow {sorted(allowed)}, documented {sorted(documented)}")
    return None


CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
    negative_data_rejection,
    unsupported_method,
    allow_lists_every_method,
]
#: examples per operation and mode of the fuzzing phase, and at most this many coverage-phase cases per
#: operation (POST /api/designs alone has ~1200): the whole file stays well under a minute on 2 cores
EXAMPLES = 15
COVERAGE_CASES = 80
#: status codes answered, per operation (what the fuzzing reached)
SEEN: dict[str, set[int]] = collections.defaultdict(set)

#: every operation of the schema, and whether it takes input to corrupt (a path, a query or a body:
#: the headers are fixed); test_the_schema_has_exactly_these_operations keeps the table complete
OPERATIONS = {
    "GET /api/health": False,
    "GET /api/lease": False,
    "POST /api/lease": False,
    "DELETE /api/lease": False,
    "GET /api/designs": False,
    "POST /api/designs": True,
    "GET /api/designs/{design_id}": True,
    "GET /api/jobs": True,
    "GET /api/jobs/{job_id}": True,
    "DELETE /api/jobs/{job_id}": True,
    "GET /api/loop": False,
    "POST /api/loop/land": True,
    "POST /api/loop/retract": True,
    "POST /api/loop/selector": True,
    "POST /api/loop/force-setpoint": True,
    "POST /api/loop/design": True,
    "GET /api/identification": False,
    "POST /api/identification": True,
    "POST /api/sweeps": True,
    "GET /api/sweeps": False,
    "GET /api/sweeps/{sweep_id}.csv": True,
    "GET /api/sweeps/{sweep_id}": True,
    "GET /api/events": True,
}
#: operations no input is invalid for: the retract executes for any request (tests/security)
ANY_INPUT = {"POST /api/loop/retract"}
CASES = [(label, GenerationMode.POSITIVE) for label in OPERATIONS] + [
    (label, GenerationMode.NEGATIVE) for label, has_input in OPERATIONS.items() if has_input and label not in ANY_INPUT
]


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    with serve_cli(tmp_path_factory.mktemp("fuzz-openapi")) as svc:
        svc.lease_ids = LEASE_IDS  # svc.client(CLIENT) renews the lease the generated requests hold, and back
        yield svc
        # design jobs from generated valid specs are not waited for: cancel what is left
        with svc.client(CLIENT) as c:
            for job in c.get("/api/jobs", params={"limit": 1000}).json():
                if job["state"] in ("queued", "running"):
                    c.delete(f"/api/jobs/{job['job_id']}")


@pytest.fixture(scope="module")
def api_schema(service):
    schema = schemathesis.openapi.from_url(f"{service.url}/openapi.json")
    schema.config.update(
        base_url=service.url,
        request_timeout=30,
        headers={"Authorization": f"Bearer {service.token}", "X-AFM-Client": CLIENT},
    )
    return schema


def test_the_schema_has_exactly_these_operations(service):
    doc = httpx.get(f"{service.url}/openapi.json").json()
    found = {}
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            params = [p for p in op.get("parameters", []) if p["in"] in ("path", "query")]
            found[f"{method.upper()} {path}"] = bool(params) or "requestBody" in op
    assert found == OPERATIONS


@pytest.mark.parametrize(("label", "mode"), CASES, ids=[f"{label}-{mode}" for label, mode in CASES])
def test_generated_requests_answer_as_documented_and_never_5xx(api_schema, label, mode):
    """Hypothesis-generated requests (schemathesis' fuzzing phase) for one operation in one mode."""
    operation = api_schema.find_operation_by_label(label)
    assert operation is not None, label

    @given(case=operation.as_strategy(mode))
    @settings(max_examples=EXAMPLES, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    def run(case):
        _call(case)

    run()


def test_boundary_values_answer_as_documented_and_never_5xx(api_schema):
    """Schemathesis' coverage phase: each parameter at and just beyond its bounds, wrong types, missing fields."""
    for result in api_schema.get_all_operations():
        operation = result.ok()
        cases = api_schema.iter_coverage_cases(
            operation,
            generation_modes=[GenerationMode.POSITIVE, GenerationMode.NEGATIVE],
            generation_config=api_schema.config.generation,
        )
        for case in itertools.islice(cases, COVERAGE_CASES):
            _call(case)


#: the lease id CLIENT was last granted (``X-AFM-Lease``): the fuzzing and the operator clients share it
LEASE_IDS: dict[str, str] = {}


def _call(case) -> None:
    generated = {k.lower() for k in case.headers or {}}
    # the lease id granted last, unless the case brings its own (a generated one, possibly invalid on purpose)
    headers = {"X-AFM-Lease": LEASE_IDS[CLIENT]} if CLIENT in LEASE_IDS and "x-afm-lease" not in generated else None
    response = case.call_and_validate(checks=CHECKS, headers=headers)
    if granted := response.headers.get("x-afm-lease"):
        LEASE_IDS[CLIENT] = granted[0]
    SEEN[case.operation.label].add(response.status_code)


@pytest.mark.parametrize(
    ("method", "path", "body", "where"),
    [
        # found by the fuzzing: each was a 500 or a bare, undocumented 400
        ("GET", "/api/events?before_id=271778872491704483840", None, "query.before_id"),  # beyond SQLite's int64
        ("POST", "/api/loop/selector", b'{"position": "\xc3\x28"}', "body.14"),  # not UTF-8
        ("POST", "/api/sweeps", b"\xff\xfe\x00\xd8", "body.0"),  # a UTF-16 BOM, then a lone surrogate
        ("POST", "/api/loop/land", b"[" * 5000 + b"]" * 5000, "body.0"),  # nested too deeply to parse
        # found by an attacker's review: valid JSON Python will not read (a bare 400)
        ("POST", "/api/loop/force-setpoint", b'{"delta_f_hz": -1' + b"0" * 4300 + b"}", "body.0"),
    ],
    ids=["huge-before-id", "not-utf8", "bad-utf16", "deep-nesting", "4301-digit-integer"],
)
def test_what_the_fuzzing_found_is_a_422_naming_the_place(service, method, path, body, where):
    with service.client(CLIENT) as c:
        r = c.request(method, path, content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    assert r.json()["message"].startswith(f"{where}: "), r.json()


def test_schema_valid_setpoints_are_accepted(service, api_schema):
    """Before: a schema-valid ``{"delta_f_hz": 0.0}`` was a 422 (the safe range was checked in code only).

    The bodies are schemathesis' positive cases; they are sent by the operator client (which keeps its lease).
    """
    operation = api_schema.find_operation_by_label("POST /api/loop/force-setpoint")
    with service.client(CLIENT) as c:

        @given(case=operation.as_strategy(GenerationMode.POSITIVE))
        @settings(max_examples=EXAMPLES, deadline=None, database=None, suppress_health_check=list(HealthCheck))
        def run(case):
            response = c.post("/api/loop/force-setpoint", json=case.body)
            assert response.status_code == 200, (case.body, response.text)
            assert response.json() == {"delta_f_hz": case.body["delta_f_hz"]}

        run()


def test_every_preset_name_of_the_schema_is_accepted(service, api_schema):
    """Before: any string was a schema-valid preset, and ``{"preset": "0"}`` a 422."""
    schema = api_schema.raw_schema["components"]["schemas"]["DesignRequest"]["properties"]["preset"]
    names = [a["const"] for a in schema["anyOf"] if "const" in a]
    assert names
    with service.client(CLIENT) as c:
        for job in c.get("/api/jobs", params={"limit": 1000}).json():  # the fuzzing's jobs fill the queue cap
            if job["state"] in ("queued", "running"):
                c.delete(f"/api/jobs/{job['job_id']}")
        for name in names:
            r = c.post("/api/designs", json={"preset": name})
            assert r.status_code == 202, r.text
            assert c.delete(f"/api/jobs/{r.json()['job_id']}").status_code == 200


def test_a_405_lists_every_method_of_its_path(service, api_schema):
    """Before: ``/api/lease``, ``/api/sweeps`` and ``/api/jobs/{job_id}`` listed one route's methods only."""
    paths = api_schema.raw_schema["paths"]
    with service.client(CLIENT) as c:
        for path, ops in paths.items():
            documented = {m.upper() for m in ops}
            url = path.replace("{sweep_id}", "x").replace("{job_id}", "x").replace("{design_id}", "x")
            for method in sorted({"GET", "POST", "PUT", "PATCH", "DELETE"} - documented):
                r = c.request(method, url)
                assert r.status_code == 405, (method, path, r.text)
                assert set(r.headers["allow"].split(", ")) == documented, (method, path, r.headers["allow"])


def test_schemathesis_run_with_every_check_passes(tmp_path):
    """The command line the issue names: ``schemathesis run --checks all`` with the operator token, 0 failures.

    Every operation, every phase (examples, coverage, fuzzing, stateful
    through the schema's links), fixed seed. Its requests carry one client
    name but no lease id: once a generated request holds the lease the
    others are answered 409 (documented), which every check accepts. A
    service of its own: the lease its requests leave taken lapses with it.
    The lease lasts the whole run: with the default 30 s it lapsed half-way
    on a loaded machine (a run of 45 s), and which requests met the lease
    and which the validation of their body depended on the machine's speed.
    """
    with serve_cli(tmp_path / "data", "--lease-s", "3600") as service:
        run = subprocess.run(
            [
                str(Path(sys.executable).with_name("schemathesis")), "run", f"{service.url}/openapi.json",
                "--checks", "all", "--max-examples", "10", "--seed", "1", "--request-timeout", "30",
                "-H", f"Authorization: Bearer {service.token}", "-H", "X-AFM-Client: schemathesis-cli",
            ],
            capture_output=True, text=True, timeout=600, cwd=tmp_path,  # its cache (.schemathesis/) goes there
        )  # fmt: skip
    summary = run.stdout[run.stdout.rfind("SUMMARY") :]
    print(summary)
    assert run.returncode == 0, run.stdout[-6000:]
    assert f"Tested: {len(OPERATIONS)}" in summary and " passed" in summary and "failed" not in summary


def test_the_loop_runs_on_after_the_fuzzing(service):
    if SEEN:  # the fuzzing ran in this session: it got through the token and lease checks of control routes
        assert 200 in SEEN["POST /api/lease"] and 200 in SEEN["POST /api/loop/retract"], dict(SEEN)
        assert SEEN["POST /api/loop/land"] & {202, 409}, dict(SEEN)  # accepted, or refused as not retracted
    with service.client(CLIENT) as c:
        h = c.get("/api/health").json()
        assert h["status"] == "ok" and h["target_online"], h
        # the simulated time moves on: waited for, not timed (a loaded machine may hold the loop back a while,
        # which its deadline misses count; 0.3 s of wall time once gave less than 0.1 s of simulated time)
        t1 = c.get("/api/loop").json()["time_s"]
        wait_loop(c, lambda s: s["time_s"] > t1 + 0.1, 60)
        # the safety stop is always accepted, and the service still grants control
        assert c.post("/api/loop/retract", json={"reason": "end of fuzzing"}).json()["accepted"]
        assert c.post("/api/lease").json()["holder"] == CLIENT
