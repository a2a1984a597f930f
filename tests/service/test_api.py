"""The REST API of a real ``afm serve`` process, seen by an HTTP client.

One service for the module (it takes seconds to start); every test that
takes the control lease gives it back, so the tests stay independent.
"""

from __future__ import annotations

import json
import stat
import time

import httpx
import pytest

import afm
from afm.design import default_design_path

from .conftest import serve_cli, small_spec


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    with serve_cli(tmp_path_factory.mktemp("api") / "data") as svc:
        yield svc


@pytest.fixture(autouse=True)
def release_lease(service):
    yield
    with httpx.Client(base_url=service.url) as anon:
        holder = anon.get("/api/lease").json()["holder"]
    if holder is not None:
        with service.client(holder) as c:
            assert c.delete("/api/lease").status_code == 200


@pytest.fixture
def api(service):
    with service.client("tests") as c:
        yield c


def test_token_file_is_private(service):
    path = service.data_dir / "operator-token"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert len(service.token) >= 32


def test_health(api):
    deadline = time.monotonic() + 30  # the live loop starts in the background after the service answers
    while not (h := api.get("/api/health").json())["target_online"]:
        assert h["status"] == "degraded" and h["loop_mode"] == "offline", h  # until then it says so
        assert time.monotonic() < deadline, h
        time.sleep(0.1)
    assert h["version"] == afm.__version__ and h["target_kind"] == "sim"
    assert (h["status"], h["loop_mode"]) == ("ok", "retracted")
    assert h["deadline_misses"] >= 0 and h["uptime_s"] > 0


def test_bundled_design_is_listed_and_served_exactly_as_the_file(api):
    designs = api.get("/api/designs").json()
    assert [d["design_id"] for d in designs] == ["paper-default"]
    d = designs[0]
    assert (d["source"], d["name"], d["meets_specs"], d["c1_order"], d["c2_order"]) == ("bundled", "paper", True, 5, 5)
    assert d["summary"][0].startswith("design 'paper' on 90 models")
    r = api.get("/api/designs/paper-default")
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    assert r.text == default_design_path().read_text()


@pytest.mark.parametrize("path", ["/api/designs/nope", "/api/jobs/nope"], ids=["design", "job"])
def test_unknown_ids_are_404_naming_them(api, path):
    r = api.get(path)
    assert r.status_code == 404 and "'nope'" in r.json()["detail"]


def test_cancelling_an_unknown_job_is_404(api):
    r = api.delete("/api/jobs/nope")
    assert r.status_code == 404 and r.json()["detail"] == "no job with id 'nope'"


@pytest.mark.parametrize(
    ("method", "path", "body"),
    [
        ("POST", "/api/designs", {"preset": "paper"}),
        ("DELETE", "/api/jobs/nope", None),
        ("POST", "/api/lease", None),
        ("DELETE", "/api/lease", None),
    ],
)
@pytest.mark.parametrize("token", ["", "wrong-token-0123456789abcdef"], ids=["no token", "wrong token"])
def test_control_needs_the_operator_token(service, api, method, path, body, token):
    with service.client("intruder", token=token) as c:
        r = c.request(method, path, json=body)
    assert r.status_code == 401, r.text
    assert r.headers["www-authenticate"] == "Bearer"
    assert ("operator token required" if not token else "invalid operator token") in r.json()["detail"]
    assert not api.get("/api/jobs").json()  # nothing was queued
    assert not api.get("/api/lease").json()["held"]  # and nobody got control


def test_a_basic_auth_header_is_not_a_token(service):
    with httpx.Client(base_url=service.url) as c:
        r = c.post("/api/lease", headers={"Authorization": f"Basic {service.token}"})
    assert r.status_code == 401


def test_one_operator_at_a_time(service):
    with service.client("alice") as alice, service.client("bob") as bob:
        r = alice.post("/api/lease")
        assert r.status_code == 200 and r.json()["holder"] == "alice" and r.json()["expires_in_s"] > 25
        for method, path in (("POST", "/api/lease"), ("DELETE", "/api/lease"), ("DELETE", "/api/jobs/x")):
            r = bob.request(method, path)
            assert r.status_code == 409, (method, path, r.text)
            assert "control is held by 'alice' until" in r.json()["detail"]
        r = bob.post("/api/designs", json={"preset": "paper"})
        assert r.status_code == 409 and "'alice'" in r.json()["detail"]
        info = bob.get("/api/lease").json()  # reading needs nothing
        assert info["held"] and info["holder"] == "alice"
        assert alice.delete("/api/lease").json()["held"] is False
        assert bob.post("/api/lease").json()["holder"] == "bob"
    with service.client("tests") as c:
        assert not c.get("/api/jobs").json()  # bob's refused design request queued nothing


def _raw(spec: dict, path: tuple, literal: str) -> str:
    """The request body with one value replaced by a raw JSON literal (NaN, Infinity... are not JSON)."""
    marker = "__MARK__"
    node = spec
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = marker
    return json.dumps({"spec": spec}).replace(f'"{marker}"', literal)


def _with(spec: dict, path: tuple, value) -> dict:
    node = spec
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return {"spec": spec}


INVALID_BODIES = {
    "nan": (_raw(small_spec(), ("c1", "specs", "u_max_v"), "NaN"), "body.spec.c1.specs.u_max_v", "finite"),
    "infinity": (
        _raw(small_spec(), ("hinf", "bandwidth_rad_s"), "Infinity"),
        "body.spec.hinf.bandwidth_rad_s",
        "finite",
    ),
    "overflow": (
        _raw(small_spec(), ("force_pid", "slope_hz_per_m"), "-1e999"),
        "body.spec.force_pid.slope_hz_per_m",
        "finite",
    ),
    "nan in a list": (
        _raw(small_spec(), ("c1", "blocks", 0, "poles", 1), "NaN"),
        "body.spec.c1.blocks.0.poles.1",
        "finite",
    ),
    "preset not a string": ({"preset": 5}, "body.preset", "Input should be 'paper'"),
    "order not an integer": (_with(small_spec(), ("c1", "max_order"), "five"), "body.spec.c1.max_order", "integer"),
    "pole not a number": (
        _with(small_spec(), ("c1", "blocks", 0, "poles"), "fast"),
        "body.spec.c1.blocks.0.poles",
        "list",
    ),
    "unknown preset": ({"preset": "nope"}, "body.preset", "Input should be 'paper'"),
    "pole at 0": (
        _with(small_spec(), ("c1", "blocks", 0, "poles"), [-20.0, 0.0, -220.0, -5000.0]),
        "body.spec.c1.blocks.0.poles",
        "a pole at 0 is the integrator's",
    ),
    "unstable complex pole": (
        _with(small_spec(), ("c1", "blocks", 0, "poles"), [{"re": 5.0, "im": 2.0}, -300.0]),
        "body.spec.c1.blocks.0.poles",
        "open left half plane",
    ),
    "neither preset nor spec": ({}, "body", "exactly one of 'preset' or 'spec'"),
    "both preset and spec": ({"preset": "paper", "spec": small_spec()}, "body", "exactly one of"),
    "unknown field": ({"preset": "paper", "priority": 1}, "body.priority", "Extra inputs are not permitted"),
    "missing actuator": (
        _with(small_spec(), ("c1", "nominal", "actuator"), 9),
        "body.spec.c1.nominal",
        "actuator 9 does not exist",
    ),
    "a server-side model file": (
        _with(small_spec(), ("actuator_file",), "/nonexistent/act.json"),
        "body.spec.actuator_file",
        "send the actuator model inline as actuator_model",
    ),
    "an inline model that is no model": (
        _with(small_spec(), ("actuator_model",), {"format": "afm-actuator/1"}),
        "body.spec.actuator_model",
        "name: Field required",
    ),
    "an unknown model name": (
        _with(small_spec(), ("actuator_name",), "etc-passwd"),
        "body.spec.actuator_name",
        "Input should be 'slc1720'",
    ),
    "true for a number": (
        _with(small_spec(), ("c1", "specs", "overshoot_max_pct"), True),  # would have asked for 1 %
        "body.spec.c1.specs.overshoot_max_pct",
        "a number is expected, not true or false",
    ),
    "not an object": ([1, 2], "body", "valid dictionary"),
    "not json": ("{preset: paper", "body.1", "JSON decode error: Expecting property name enclosed in double quotes"),
}


@pytest.mark.parametrize(("body", "where", "message"), INVALID_BODIES.values(), ids=INVALID_BODIES.keys())
def test_invalid_design_requests_are_422_naming_the_field(api, body, where, message):
    if isinstance(body, str):
        r = api.post("/api/designs", content=body, headers={"Content-Type": "application/json"})
    else:
        r = api.post("/api/designs", json=body)
    assert r.status_code == 422, r.text
    out = r.json()
    assert any(".".join(map(str, p["loc"])).startswith(where) for p in out["detail"]), out
    assert message in out["message"], out["message"]
    assert not api.get("/api/jobs").json()  # refused before anything was queued


@pytest.mark.parametrize("query", ["limit=0", "limit=abc", "limit=1e999"])
def test_invalid_queries_are_422(api, query):
    r = api.get(f"/api/jobs?{query}")
    assert r.status_code == 422 and "query.limit" in r.json()["message"]


def test_openapi_documents_every_route(api):
    doc = api.get("/openapi.json").json()
    ops = {(m.upper(), p): op for p, item in doc["paths"].items() for m, op in item.items()}
    expected = {
        ("GET", "/api/health"),
        ("GET", "/api/designs"),
        ("POST", "/api/designs"),
        ("GET", "/api/designs/{design_id}"),
        ("GET", "/api/jobs"),
        ("GET", "/api/jobs/{job_id}"),
        ("DELETE", "/api/jobs/{job_id}"),
        ("GET", "/api/lease"),
        ("POST", "/api/lease"),
        ("DELETE", "/api/lease"),
    }
    assert expected <= ops.keys()
    for key in expected:
        assert ops[key].get("summary"), key
        assert "200" in ops[key]["responses"] or "202" in ops[key]["responses"], key
    post = ops[("POST", "/api/designs")]
    assert {"202", "401", "409", "422"} <= post["responses"].keys()
    assert post["security"] == [{"OperatorToken": []}]
    assert "404" in ops[("GET", "/api/designs/{design_id}")]["responses"]
    assert doc["components"]["schemas"]["JobResponse"]["properties"]["state"]
