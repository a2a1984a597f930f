"""The live loop through the real service: ``afm serve`` (uvicorn, simulated AFM) driven over HTTP and WebSocket.

One service for the module, in one xdist group so they share it. Each test
asks for the state it needs (``landed``, ``recorded_sweep``, ``retracted``)
and gets there itself when the test before did not leave it there: any test
runs alone (``pytest -k``), in any order; in the file's order nothing lands
twice. The restart test stops its service, so it has one of its own.
"""

from __future__ import annotations

import asyncio
import functools
import json
import math
import re
import time

import httpx
import pytest
import websockets

from afm.plans.sweep import curve_figures
from afm.simulation.config import load_sim_config
from afm.simulation.probe import load_probe
from afm_shared.schemas import SweepRequest
from afm_shared.sweep_csv import read_sweep_csv
from tests.aio import run_in_own_loop
from tests.service.conftest import SIM_SPEED, post_once_online, serve_cli, serve_in_thread, wait_loop

pytestmark = [pytest.mark.xdist_group("live"), pytest.mark.slow]


async def collect(url: str, seconds: float, rate_hz: float = 1000.0, action=None, until=None) -> list[dict]:
    """Every message of /ws/telemetry for ``seconds`` (optionally doing ``action()`` once connected).

    With ``until`` (a predicate on a message) it stops one second after the first message that satisfies it:
    the frames that follow it are kept, the rest of the time is not waited for.
    """
    out = []
    async with websockets.connect(
        url.replace("http", "ws") + f"/ws/telemetry?rate_hz={rate_hz}", compression=None
    ) as ws:
        out.append(json.loads(await ws.recv()))
        if action is not None:
            await asyncio.to_thread(action)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                out.append(json.loads(await asyncio.wait_for(ws.recv(), timeout=end - time.monotonic())))
            except TimeoutError:
                break
            if until is not None and until(out[-1]):
                end, until = min(end, time.monotonic() + 1.0), None
    return out


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    with serve_cli(tmp_path_factory.mktemp("live")) as svc:
        yield svc


@pytest.fixture(scope="module")
def op(service):
    with service.client("operator-1") as c:
        yield c


def _retract(op) -> dict:
    op.post("/api/loop/retract", json={"reason": "test set-up"}).raise_for_status()
    return wait_loop(op, lambda s: s["mode"] in ("retracted", "fault"), 30)


@pytest.fixture
def retracted(op) -> dict:
    """The tip retracted (retracting it if it is not)."""
    st = op.get("/api/loop").json()
    return st if st["mode"] in ("retracted", "fault") else _retract(op)


@pytest.fixture
def landed(op) -> dict:
    """The tip landed, controller 2 holding it in the force region (landing it if it is not)."""
    return _land(op)


def _land(op) -> dict:
    st = op.get("/api/loop").json()
    if st["mode"] == "in_contact_region":
        return st
    if st["mode"] == "force_control":
        op.post("/api/loop/selector", json={"position": "controller2"}).raise_for_status()
        return wait_loop(op, lambda s: s["mode"] == "in_contact_region", 10)
    if st["mode"] not in ("retracted", "fault"):
        _retract(op)
    op.post("/api/loop/land", json={}).raise_for_status()
    return wait_loop(op, lambda s: s["mode"] == "in_contact_region", 60)


_SWEEP = {"omega_rad_s": 5.0, "amplitude_m": 150e-9, "cycles": 2}


@pytest.fixture(scope="module")
def _sweeps() -> dict:
    return {}


@pytest.fixture
def recorded_sweep(request, op, _sweeps) -> tuple[str, dict]:
    """A finished sweep of this service (``_SWEEP``; recorded once, landing first if needed): its id and summary."""
    if "id" not in _sweeps:
        request.getfixturevalue("landed")
        sid, summary = _record_sweep(op)
        _sweeps.update(id=sid, summary=summary)
    return _sweeps["id"], _sweeps["summary"]


def _record_sweep(op) -> tuple[str, dict]:
    """``_SWEEP`` recorded by the landed tip: its id and its summary once done."""
    r = op.post("/api/sweeps", json=_SWEEP)
    assert r.status_code == 202, r.text
    sid = r.json()["sweep_id"]
    assert op.get(f"/api/sweeps/{sid}").json()["state"] == "running"
    deadline = time.monotonic() + 30
    while (s := op.get(f"/api/sweeps/{sid}").json())["state"] == "running":
        assert time.monotonic() < deadline
        time.sleep(0.2)
    return sid, s


def test_health_reports_the_running_simulated_loop(service):
    h = httpx.get(f"{service.url}/api/health").json()
    assert h["status"] == "ok" and h["target_kind"] == "sim" and h["target_online"]
    assert h["loop_rate_hz"] == 50000.0 and h["deadline_misses"] >= 0
    assert h["sim_speed"] == SIM_SPEED  # the suite's pace (--sim-speed), said where a client can see it
    t1 = httpx.get(f"{service.url}/api/loop").json()["time_s"]
    # the simulated clock runs on (how closely it follows real time is a benchmark, bench/bench_service.py)
    with httpx.Client(base_url=service.url) as c:
        wait_loop(c, lambda s: s["time_s"] > t1 + 0.2, 10)


def test_control_without_the_token_is_refused(service):
    with service.client("intruder", token="") as c:
        for path, body in (
            ("/api/loop/land", {}),
            ("/api/loop/selector", {"position": "force"}),
            ("/api/loop/force-setpoint", {"delta_f_hz": -0.2}),
            ("/api/sweeps", {"omega_rad_s": 1, "amplitude_m": 1e-7, "cycles": 1}),
        ):
            r = c.post(path, json=body)
            assert r.status_code == 401, (path, r.text)
            assert "operator token required" in r.json()["detail"]


def test_landing_reaches_the_contact_region_with_its_events(service, op, retracted):
    msgs = run_in_own_loop(
        collect(
            service.url,
            25.0,
            action=lambda: op.post("/api/loop/land", json={}).raise_for_status(),
            until=lambda m: m.get("type") == "event" and m.get("kind") == "contact_threshold",
        )
    )
    hello = msgs[0]
    assert hello["type"] == "hello" and hello["decimation"] == 50
    kinds = [m["kind"] for m in msgs if m["type"] == "event"]
    assert "contact_detected" in kinds and "contact_threshold" in kinds
    assert kinds.index("contact_detected") < kinds.index("contact_threshold")
    frames = [m for m in msgs if m["type"] == "samples"]
    n = sum(len(f["t_s"]) for f in frames)
    span = frames[-1]["t_s"][-1] - frames[0]["t_s"][0]
    assert n / span == pytest.approx(1000, rel=0.05)  # the rate the client asked for
    assert all(not f["overflow"] for f in frames)
    st = wait_loop(op, lambda s: s["mode"] == "in_contact_region", 30)
    assert st["contact_detected"] and st["online_controller"] == "c2"
    assert st["delta_f_hz"] > st["limits"]["crash_delta_f_hz"]


def test_a_second_operator_is_refused_while_the_first_holds_control(service, op):
    op.post("/api/lease").raise_for_status()  # operator-1 holds control (taken or renewed)
    with service.client("operator-2") as other:
        r = other.post("/api/loop/selector", json={"position": "force"})
        assert r.status_code == 409 and "operator-1" in r.json()["detail"]


@pytest.mark.parametrize(
    ("path", "body", "field"),
    [
        ("/api/loop/force-setpoint", {"delta_f_hz": "NaN"}, "delta_f_hz"),
        ("/api/loop/force-setpoint", {"delta_f_hz": -3.0}, "delta_f_hz"),  # beyond the crash limit
        ("/api/loop/force-setpoint", {"delta_f_hz": -0.5}, "delta_f_hz"),  # beyond the characterised region
        ("/api/loop/force-setpoint", {"delta_f_hz": "low"}, "delta_f_hz"),
        ("/api/loop/selector", {"position": "sideways"}, "position"),
        ("/api/sweeps", {"omega_rad_s": 0.5, "amplitude_m": 1.0, "cycles": 2}, "amplitude_m"),
        ("/api/sweeps", {"omega_rad_s": -1, "amplitude_m": 1e-7, "cycles": 2}, "omega_rad_s"),
        ("/api/sweeps", {"omega_rad_s": 1, "amplitude_m": 1e-7, "cycles": 2.5}, "cycles"),
        ("/api/loop/design", {"design_id": ""}, "design_id"),
        # JSON's true is no number (pydantic would have taken it for 1: a sweep at 1 rad/s, a setpoint of 1 Hz)
        ("/api/loop/force-setpoint", {"delta_f_hz": True}, "body.delta_f_hz: a number is expected, not true or false"),
        ("/api/sweeps", {"omega_rad_s": True, "amplitude_m": 1e-7, "cycles": 2}, "body.omega_rad_s: a number"),
        ("/api/sweeps", {"omega_rad_s": 1, "amplitude_m": 1e-7, "cycles": True}, "body.cycles: an integer"),
        # nor is a string (pydantic parsed it: a setpoint set from "-0.3")
        ("/api/loop/force-setpoint", {"delta_f_hz": "-0.3"}, "body.delta_f_hz: a number is expected, not the string"),
    ],
)
def test_invalid_bodies_are_422_naming_the_field_and_the_loop_runs_on(service, op, landed, path, body, field):
    t1 = op.get("/api/loop").json()["time_s"]
    raw = json.dumps(body).replace('"NaN"', "NaN")
    r = op.post(path, content=raw, headers={"Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    assert field in r.json()["message"]
    # the loop runs on: its clock moves past the one read before the request (the state is published at 10 Hz, so
    # an answer faster than that may see the same snapshot: wait for the next one rather than count on the timing)
    st = wait_loop(op, lambda s: s["time_s"] > t1, 10)
    assert st["mode"] == "in_contact_region"


def test_selector_to_force_control_and_back_is_bumpless(service, op, landed):
    r = op.post("/api/loop/force-setpoint", json={"delta_f_hz": -0.2})
    assert r.status_code == 200 and r.json()["delta_f_hz"] == -0.2

    # the audit log names who set it (the loop's own "setpoint" event says origin "loop"); polled: the answer
    # waits at most 2 s for the record, a loaded machine's may come later
    def recorded() -> bool:
        records = op.get("/api/events", params={"kind": "force_setpoint", "limit": 20}).json()["events"]
        return any(
            r["origin"].startswith("operator-1")
            and "-0.2 Hz" in r["message"]
            # and the machine it came from: a client name is whatever a request says
            and r["detail"]["client_address"] == "127.0.0.1"
            for r in records
        )

    deadline = time.monotonic() + 30
    while not recorded():
        assert time.monotonic() < deadline, "no force_setpoint record naming operator-1 after 30 s"
        time.sleep(0.1)
    sw = op.post("/api/loop/selector", json={"position": "force"}).json()
    assert sw["to_controller"] == "force" and sw["jump_v"] < 0.1
    st = wait_loop(op, lambda s: s["mode"] == "force_control", 5)
    assert st["online_controller"] == "force" and st["selector"] == "force"
    time.sleep(3.0)  # the PID settles in ~0.3-1 s
    dfs = [op.get("/api/loop").json()["delta_f_hz"] for _ in range(20)]
    assert abs(sum(dfs) / len(dfs) + 0.2) < 0.05
    # a sweep is controller 2's: the refusal names the remedy (the tip is landed already)
    r = op.post("/api/sweeps", json={"omega_rad_s": 5.0, "amplitude_m": 2e-8, "cycles": 1})
    assert r.status_code == 409 and r.json()["detail"].endswith("move the selector to controller 2"), r.text
    back = op.post("/api/loop/selector", json={"position": "controller2"}).json()
    assert back["to_controller"] == "c2" and back["jump_v"] < 0.1
    assert wait_loop(op, lambda s: s["mode"] == "in_contact_region", 5)["selector"] == "controller2"


def test_a_design_cannot_be_loaded_while_landed(service, op, landed):
    r = op.post("/api/loop/design", json={"design_id": "paper-default"})
    assert r.status_code == 409 and "retracted" in r.json()["detail"]
    assert op.post("/api/loop/design", json={"design_id": "nope"}).status_code == 404


@pytest.mark.parametrize("loop_process", [False, True], ids=["in-process", "loop-process"])
def test_a_design_the_loop_could_not_hold_is_refused_and_the_loop_keeps_its_own(tmp_path, loop_process):
    from afm.design import dumps_design
    from afm.service.routers.loop import LOOP_DESIGN_KEY
    from afm.store import DesignMeta
    from tests.targets.conftest import WRONG_SIGN_REFUSAL, wrong_sign_design

    doc = wrong_sign_design()
    serve = functools.partial(serve_in_thread, tmp_path / "data", live_loop=True, loop_process=loop_process)
    with serve() as svc, svc.client("operator-1") as op:
        svc.app.state.store.designs.add("wrong-sign", dumps_design(doc), DesignMeta.of(doc), "job")  # as a job would
        wait_loop(op, lambda s: s.get("mode") == "retracted", 60)
        r = post_once_online(op, "/api/loop/design", {"design_id": "wrong-sign"})
        assert r.status_code == 409, r.text
        assert re.match(WRONG_SIGN_REFUSAL, r.json()["detail"]), r.json()
        st = op.get("/api/loop").json()
        assert st["design_id"] == "paper-default" and st["mode"] == "retracted"
        # as if it had been loaded at another rate (another simulation file) before this start
        svc.app.state.store.settings.set(LOOP_DESIGN_KEY, "wrong-sign")
    with serve() as svc, svc.client("reader") as c:
        # the start checks it too (a loop process's link, at its handshake)
        st = wait_loop(c, lambda s: s.get("target_online"), 60)
        assert st["design_id"] == "paper-default" and st["mode"] == "retracted"
        (ev,) = c.get("/api/events", params={"kind": "design_refused"}).json()["events"]
        assert re.match(WRONG_SIGN_REFUSAL, ev["message"]) and ev["message"].endswith(
            "starts with design paper-default instead"
        )


def test_a_design_widening_the_stages_limits_is_neither_loaded_nor_started_with(tmp_path):
    from afm.design import dumps_design
    from afm.service.routers.loop import LOOP_DESIGN_KEY
    from afm.store import DesignMeta
    from tests.targets.conftest import WIDE_LIMITS_REFUSAL, wide_limits_design

    doc = wide_limits_design()
    with serve_in_thread(tmp_path / "data", live_loop=True) as svc, svc.client("operator-1") as op:
        svc.app.state.store.designs.add("wide", dumps_design(doc), DesignMeta.of(doc), "job")  # as a job would
        wait_loop(op, lambda s: s.get("mode") == "retracted", 60)
        r = op.post("/api/loop/design", json={"design_id": "wide"})
        assert r.status_code == 409 and re.search(WIDE_LIMITS_REFUSAL, r.json()["detail"]), r.text
        assert op.get("/api/loop").json()["limits"]["u_max_v"] == 100.0
        svc.app.state.store.settings.set(LOOP_DESIGN_KEY, "wide")  # as if an older version had loaded it
    with serve_in_thread(tmp_path / "data", live_loop=True) as svc, svc.client("reader") as c:
        st = wait_loop(c, lambda s: s.get("target_online"), 60)
        assert st["design_id"] == "paper-default" and st["limits"]["u_max_v"] == 100.0
        (ev,) = c.get("/api/events", params={"kind": "design_refused"}).json()["events"]
        assert re.search(WIDE_LIMITS_REFUSAL.removesuffix("$"), ev["message"]), ev


def test_a_sweep_is_recorded_listed_and_downloaded_with_both_branches(service, op, recorded_sweep):
    sid, s = recorded_sweep
    rate = SweepRequest.model_fields["record_rate_hz"].default  # the request left it at the default
    assert s["state"] == "done" and s["n_samples"] == pytest.approx(2 * 2 * math.pi / 5.0 * rate, rel=0.01)
    assert s["max_slope_hz_per_m"] < 0
    assert sid in [x["sweep_id"] for x in op.get("/api/sweeps").json()]
    csv = op.get(f"/api/sweeps/{sid}.csv")
    assert csv.headers["content-type"].startswith("text/csv")
    meta, cols = read_sweep_csv(csv.text)
    assert meta["design_id"] == "paper-default" and float(meta["omega_rad_s"]) == 5.0
    assert json.loads(meta["model"])["target"] == "simulator"  # JSON, not a Python repr
    # the centre the landing put it at (the request left it), as the API and the sweep_started event say
    assert meta["center_from"] == "landing" and float(meta["center_m"]) == s["center_m"]
    started = op.get("/api/events", params={"kind": "sweep_started", "limit": 200}).json()["events"]
    # (the loop's event and the audit record of the request)
    assert {e["detail"]["center_m"] for e in started if e["detail"]["sweep_id"] == sid} == {s["center_m"]}
    ref = (cols["z_ref_m"].min() + cols["z_ref_m"].max()) / 2
    assert ref == pytest.approx(s["center_m"], abs=1e-10)  # the reference's own middle
    assert float(meta["range_m"]) == 2 * float(meta["amplitude_m"])
    assert set(cols["branch"]) == {0, 1} and set(cols["cycle"]) == {0, 1}
    assert len(cols["time_s"]) == s["n_samples"]
    # the curve's figures of afm sweep's files, from the CSV's own columns and the simulated probe
    figures = curve_figures(cols, load_probe(load_sim_config().probe.file)).header()
    assert figures.keys() <= meta.keys()
    for key, value in figures.items():  # the CSV's columns are rounded (the lag's speed from them: 6e-6 apart)
        assert float(meta[key]) == pytest.approx(value, rel=1e-4, abs=1e-12), key
    assert float(meta["separation_sigma"]) > 0 and s["max_slope_hz_per_m"] == float(meta["max_slope_hz_per_m"])


def test_retract_needs_no_token_and_is_logged_with_its_origin(service, op):
    r = httpx.post(
        f"{service.url}/api/loop/retract", json={"reason": "test stop"}, headers={"X-AFM-Client": "panic-button"}
    )
    assert r.status_code == 200 and r.json()["origin"].startswith("panic-button@")
    st = wait_loop(op, lambda s: s["mode"] == "retracted", 10)
    assert st["online_controller"] == "c1"

    def logged() -> bool:  # the audit log is written by the store's writer: poll, never assume its timing
        events = op.get("/api/events", params={"kind": "retract"}).json()["events"]
        return any(e["origin"].startswith("panic-button@") and "test stop" in e["message"] for e in events)

    deadline = time.monotonic() + 30
    while not logged():
        assert time.monotonic() < deadline, "the retract is not in the audit log after 30 s"
        time.sleep(0.1)


@pytest.mark.xdist_group("live-restart")  # its own service: beside the module's, not after it
def test_the_loop_design_and_the_sweeps_survive_a_restart(tmp_path):
    with serve_cli(tmp_path) as service, service.client("operator-1") as op:
        _land(op)
        sid, _ = _record_sweep(op)
        r = httpx.post(  # an operator's stop, whose origin and reason the log must keep across the restart
            f"{service.url}/api/loop/retract", json={"reason": "test stop"}, headers={"X-AFM-Client": "panic-button"}
        )
        assert r.status_code == 200
        wait_loop(op, lambda s: s["mode"] == "retracted", 10)
        assert op.post("/api/loop/design", json={"design_id": "paper-default"}).status_code == 200
        csv_before = op.get(f"/api/sweeps/{sid}.csv").text
        service.process.terminate()
        service.process.wait(20)
    with serve_cli(tmp_path) as again, again.client("reader") as c:
        assert c.get("/api/loop").json()["design_id"] == "paper-default"
        assert c.get(f"/api/sweeps/{sid}.csv").text == csv_before
    from afm.store import Store

    store = Store.open(tmp_path / "afm.sqlite3")
    try:
        retracts = store.events.list(kind="retract")
        assert any(e.origin.startswith("panic-button@") and "test stop" in e.message for e in retracts)
    finally:
        store.close()
