"""The identification experiments through the service: ``/api/identification`` on the real ``afm serve``.

One service (simulated AFM, the bundled stage: 5.95 kHz, its third mode beyond the
loop's Nyquist frequency) for the module, in one xdist group; each test starts from the
retracted state it needs.
"""

from __future__ import annotations

import time

import pytest

from afm.model.actuator import load_actuator
from afm_shared.schemas import EventMsg
from tests.service.conftest import serve_cli, wait_loop

pytestmark = [pytest.mark.xdist_group("identification"), pytest.mark.slow]


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    with serve_cli(tmp_path_factory.mktemp("identification")) as svc:
        yield svc


@pytest.fixture
def op(service):
    with service.client("operator-1") as c:
        c.post("/api/loop/retract", json={"reason": "test set-up"}).raise_for_status()
        wait_loop(c, lambda s: s["mode"] in ("retracted", "fault"), 30)
        yield c


def wait_run(op, timeout_s: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while (st := op.get("/api/identification").json())["state"] == "running":
        assert time.monotonic() < deadline, st
        time.sleep(0.2)
    return st


def test_the_experiments_run_identify_the_stage_and_say_so_in_the_events(op):
    assert op.get("/api/identification").json()["state"] in ("idle", "done", "failed")
    r = op.post("/api/identification", json={"stage": "Z stage", "modes": 2})
    assert r.status_code == 202, r.text
    run = r.json()
    assert run["state"] == "running" and run["stage"] == "Z stage"
    # while it runs: one run at a time, and no landing (the loop is identifying)
    again = op.post("/api/identification", json={})
    assert again.status_code == 409 and "is running" in again.json()["detail"], again.text
    assert op.get("/api/loop").json()["mode"] == "identifying"
    land = op.post("/api/loop/land", json={})
    assert land.status_code == 409 and "cannot land while identifying" in land.json()["detail"], land.text
    st = wait_run(op)
    assert st["state"] == "done", st
    a = load_actuator_from(st["actuator"])
    bundled = load_actuator()
    assert a.actuators[0].name == "Z stage"
    assert abs(a.actuators[0].fundamental_hz / bundled.actuators[2].fundamental_hz - 1) < 0.03, a.actuators
    assert abs(a.modes[1].frequency_ratio / bundled.modes[1].frequency_ratio - 1) < 0.03, a.modes
    # the plan's fixed 3.5 s, and its clearance: 1.2-2.7 s in seeded runs (python -m afm.studies.clearance), the
    # crash guard slowing the tip where the probe begins to feel the sample, its time limit 5 s
    assert 4.5 < st["instrument_s"] < 3.5 + 5.0 and st["summary"][0].startswith("Z stage: fundamental")
    assert wait_loop(op, lambda s: s["mode"] == "retracted", 10)["mode"] == "retracted"
    events = op.get("/api/events", params={"limit": 200}).json()["events"]
    kinds = [e["kind"] for e in events]
    assert "identification" in kinds and "identification_done" in kinds, kinds
    # streamed to the clients too, of a kind they read (the UI dropped it as unreadable before)
    done = next(e for e in events if e["kind"] == "identification_done")
    EventMsg(kind=done["kind"], time_s=0.0, wall_time=0.0, message=done["message"])


def test_a_fit_the_records_cannot_carry_is_reported_failed_naming_the_mode(op):
    r = op.post("/api/identification", json={"modes": 3})  # the third mode lies beyond what the loop excites
    assert r.status_code == 202, r.text
    st = wait_run(op)
    assert st["state"] == "failed" and "mode 3 is not identifiable" in st["message"], st
    assert st["actuator"] is None


def test_a_retract_stops_the_experiments_and_the_run_fails(op):
    assert op.post("/api/identification", json={"modes": 2}).status_code == 202
    wait_loop(op, lambda s: s["phase"] in ("dynamics", "hysteresis-1"), 30)
    op.post("/api/loop/retract", json={"reason": "operator stop"}).raise_for_status()
    st = wait_run(op)
    assert st["state"] == "failed", st
    assert wait_loop(op, lambda s: s["mode"] == "retracted", 30)["mode"] == "retracted"


def test_the_experiments_need_the_tip_retracted_and_the_lease(service, op):
    op.post("/api/loop/land", json={}).raise_for_status()
    try:
        r = op.post("/api/identification", json={})
        assert r.status_code == 409 and "did not start the experiments" in r.json()["detail"], r.text
    finally:
        op.post("/api/loop/retract", json={"reason": "test"}).raise_for_status()
    with service.client("someone-else") as other:
        r = other.post("/api/identification", json={})
        assert r.status_code == 409 and "control is held by" in r.json()["detail"], r.text
    bad = op.post("/api/identification", json={"modes": 0, "stage": ""})
    assert bad.status_code == 422 and {p["loc"][-1] for p in bad.json()["detail"]} == {"modes", "stage"}, bad.text


def load_actuator_from(raw: dict):
    from afm.model.actuator import parse_actuator

    return parse_actuator(raw, source="the service's answer")
