"""``afm serve --target tcp://...`` against a real ``afm target-emulator``, end to end.

Every test starts the real processes (the emulator and the service, each on
a free port with its own data folder) and drives them as an operator would:
HTTP for commands and reads, ``/ws/telemetry`` for samples and events. The
link is then broken the hard way (SIGKILL of one side, SIGSTOP of either).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from websockets.sync.client import connect

from afm_shared.sweep_csv import read_sweep_csv
from tests.hidden_stage import HIDDEN_GAIN, hidden_actuator

from .conftest import RawClient, emulator, emulator_and_service, free_port, service, wait_for

pytestmark = pytest.mark.slow


class WsCollector:
    """Every message of ``/ws/telemetry``, collected by a thread while the test acts."""

    def __init__(self, url: str, rate_hz: float = 500.0):
        self.url = url.replace("http://", "ws://") + f"/ws/telemetry?rate_hz={rate_hz}"
        self.messages: list[dict] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        with connect(self.url, compression=None, max_size=None, open_timeout=30) as ws:
            while not self._stop.is_set():
                with contextlib.suppress(TimeoutError):
                    self.messages.append(json.loads(ws.recv(timeout=0.2)))

    def of(self, kind: str) -> list[dict]:
        return [m for m in self.messages if m["type"] == kind]

    def events(self, kind: str) -> list[dict]:
        return [m for m in self.messages if m["type"] == "event" and m["kind"] == kind]


@contextlib.contextmanager
def ws_collector(url: str) -> Iterator[WsCollector]:
    c = WsCollector(url)
    c._thread.start()
    wait_for("telemetry hello", lambda: c.of("hello"), 30)
    try:
        yield c
    finally:
        c._stop.set()
        c._thread.join(5)


def slow_approach_sim(folder: Path) -> Path:
    """Simulation settings with the sample 4 um away: several woodpecker cycles (seconds) of approach."""
    path = folder / "far-sample.json"
    path.write_text(json.dumps({"format": "afm-sim/1", "sample": {"initial_gap_m": 4e-6}}))
    return path


def loop_state(op: httpx.Client) -> dict:
    r = op.get("/api/loop")
    return r.json() if r.status_code == 200 else {"mode": f"http {r.status_code}"}


def wait_online(op: httpx.Client, timeout_s: float = 90) -> dict:
    return wait_for("the backend reports the target online", lambda: _health_if(op, True), timeout_s, 0.05)


def _health_if(op: httpx.Client, online: bool) -> dict | None:
    h = op.get("/api/health").json()
    return h if h["target_online"] is online else None


def land_until_approaching(op: httpx.Client) -> dict:
    """Start the landing; the loop state once the tip is on its way out (well off 0)."""
    r = op.post("/api/loop/land")
    assert r.status_code == 202, r.text
    return wait_for(
        "approaching with the fine stage extended",
        lambda: (s := loop_state(op))["mode"] == "approaching" and s["z_m"] > 5e-7 and s,
        60,
    )


def test_the_emulator_path_lands_the_tip(tmp_path):
    """The backend uploads the paper design (made for the bundled box); the emulated stage is a hidden one."""
    stage = hidden_actuator(tmp_path)  # stiffer (20 nm/V), faster (resonances x1.2), another delay
    with emulator_and_service(tmp_path / "data", actuator=stage) as (em, svc), svc.client("operator") as op:
        h = wait_online(op)
        assert (h["status"], h["target_kind"], h["target_address"]) == ("ok", "tcp", em.address)
        assert h["loop_rate_hz"] == 50000.0 and h["loop_mode"] == "retracted"
        st = loop_state(op)
        assert (st["target_kind"], st["target_online"], st["mode"]) == ("tcp", True, "retracted")
        assert st["design_id"] == "paper-default" and st["limits"]["crash_delta_f_hz"] == -1.0
        with ws_collector(svc.url) as ws:
            assert ws.of("hello")[0]["loop_rate_hz"] == 50000.0
            r = op.post("/api/loop/land")
            assert r.status_code == 202, r.text
            t0 = time.monotonic()
            st = wait_for(
                "landed",
                lambda: (s := loop_state(op))["mode"] == "in_contact_region" and s["contact_detected"] and s,
                60,
                0.05,
            )
            landing_s = time.monotonic() - t0
            time.sleep(0.2)
        frames = ws.of("samples")
        assert len(frames) > 20, f"{len(frames)} telemetry frames in {landing_s:.1f} s"
        n = sum(len(f["t_s"]) for f in frames)
        assert n > 0.8 * 500 * landing_s  # 500 entries/s asked for: the whole landing came through
        assert all(b["first_sample"] > a["first_sample"] for a, b in itertools.pairwise(frames))
        assert not any(f["overflow"] for f in frames)
        assert max(max(f["z_m"]) for f in frames) > 8e-7  # the approach, seen in the samples
        assert ws.events("contact_detected") and ws.events("contact_threshold")
        assert st["detection_z_m"] > 5e-7 and st["online_controller"] == "c2" and st["phase"] == "landed"
        # the voltage that holds the landed position is the hidden stage's: u ~ z / 20 nm/V (the hysteresis' average
        # slope from rest is the stage's gain), not z / 12.4 nm/V as on the design's nominal model
        assert st["u_v"] == pytest.approx(st["z_m"] / HIDDEN_GAIN, rel=0.15)
        assert st["u_v"] < 0.8 * st["z_m"] / 12.4e-9

        # landed: the selector and a sweep go through the target as well
        r = op.post("/api/loop/selector", json={"position": "force"})
        assert r.status_code == 200 and r.json()["jump_v"] < 0.05, r.text
        st = loop_state(op)  # the state the target sent with its ack already shows the switch
        assert (st["selector"], st["mode"], st["online_controller"]) == ("force", "force_control", "force")
        assert op.post("/api/loop/force-setpoint", json={"delta_f_hz": -0.3}).json() == {"delta_f_hz": -0.3}
        assert loop_state(op)["force_setpoint_hz"] == -0.3
        assert op.post("/api/loop/selector", json={"position": "controller2"}).status_code == 200
        assert loop_state(op)["mode"] == "in_contact_region"
        r = op.post("/api/sweeps", json={"omega_rad_s": 20.0, "amplitude_m": 100e-9, "cycles": 2})
        assert r.status_code == 202, r.text
        sid = r.json()["sweep_id"]
        s = wait_for("sweep done", lambda: (x := op.get(f"/api/sweeps/{sid}").json())["state"] != "running" and x, 30)
        assert s["state"] == "done", s
        _, cols = read_sweep_csv(op.get(f"/api/sweeps/{sid}.csv").text)
        t = cols["time_s"]
        assert len(t) == s["n_samples"] and set(cols["branch"]) == {0, 1}
        # every block came through: evenly spaced samples over the whole sweep (2 cycles at 20 rad/s)
        step = np.diff(t)
        assert np.allclose(step, step[0], rtol=1e-3) and t[-1] - t[0] == pytest.approx(2 * 2 * math.pi / 20.0, abs=0.01)

        # an offline-safe stop: retract goes through and the tip comes back
        r = op.post("/api/loop/retract", json={"reason": "end of test"})
        assert r.status_code == 200 and r.json()["delivered"] is True
        wait_for("retracted", lambda: loop_state(op)["mode"] == "retracted", 20)


def test_the_emulator_killed_mid_approach(tmp_path):
    sim = slow_approach_sim(tmp_path)
    t_start = time.monotonic()
    with contextlib.ExitStack() as stack:
        em, svc = stack.enter_context(emulator_and_service(tmp_path / "data", sim))
        print(f"processes up after {time.monotonic() - t_start:.1f} s")
        port = em.port
        op = stack.enter_context(svc.client("operator"))
        wait_online(op)
        ws = stack.enter_context(ws_collector(svc.url))
        land_until_approaching(op)

        em.proc.kill()  # the board loses power mid-approach
        t_kill = time.time()
        h = wait_for("the backend reports the target offline", lambda: _health_if(op, False), 10, 0.02)
        assert (h["status"], h["loop_mode"]) == ("degraded", "offline")
        # when the backend saw it: its event's time, not the HTTP round trip of a busy machine
        offline = wait_for("target_offline event", lambda: ws.events("target_offline"), 15)[0]
        offline_after = offline["wall_time"] - t_kill
        assert offline_after < 2.0
        r = op.get("/api/loop")
        assert r.status_code == 503 and "offline" in r.json()["detail"]
        assert op.post("/api/loop/land").status_code == 503
        # the service keeps serving reads, and the safety stop is still accepted (and logged as undelivered)
        assert op.get("/api/designs").status_code == 200
        r = op.post("/api/loop/retract", json={"reason": "target gone"})
        assert r.status_code == 200 and r.json()["delivered"] is False

        # the board comes back on the same port: the backend reconnects, re-uploads, and shows the tip retracted
        t_restart = time.monotonic()
        stack.enter_context(emulator(port, sim))
        t_listening = time.monotonic()
        h = wait_online(op)
        print(
            f"new emulator up in {t_listening - t_restart:.1f} s, online {time.monotonic() - t_listening:.1f} s later"
        )
        assert h["status"] == "ok"
        st = loop_state(op)
        assert (st["target_online"], st["mode"], st["design_id"]) == (True, "retracted", "paper-default")
        assert st["z_m"] <= 2e-8 and st["u_v"] <= 0.5
        wait_for("target_online event", lambda: ws.events("target_online"), 15)
        assert op.post("/api/loop/land").status_code == 202  # and it is usable again
        print(f"offline reported {offline_after:.3f} s after the kill")


def test_the_link_cut_mid_approach_the_emulator_retracts_by_itself(tmp_path):
    sim = slow_approach_sim(tmp_path)
    with emulator_and_service(tmp_path / "data", sim) as (em, svc):
        with svc.client("operator") as op:
            wait_online(op)
            before = land_until_approaching(op)
        svc.proc.kill()  # the backend dies: no bye, no more heartbeats
        t_kill = time.time()

        c = RawClient(em.port)  # a new "backend": what does the target say happened?
        try:
            assert c.hello["type"] == "hello", c.hello
            fault = c.recv_until(lambda m: m["type"] == "event" and m["event"]["kind"] == "fault", 10)
            assert fault["backlog"] is True and "link lost" in fault["event"]["message"]
            # within the watchdog time (the broken connection is seen at once; 0.25 s for a busy scheduler)
            assert fault["event"]["wall_time"] - t_kill < 0.5 + 0.25
            st = c.wait_retracted_after_fault()  # from more than 0.5 um out, back to (almost) 0
            assert before["z_m"] > 5e-7
            assert "link lost" in st["last_fault"] and st["protocol"] == "protocol-iii"
        finally:
            c.close()


def _messages_for(c: RawClient, seconds: float) -> list[dict]:
    out, end = [], time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        with contextlib.suppress(TimeoutError):
            if (m := c.recv(left)) is None:
                break
            out.append(m)
    return out


def test_the_link_cut_mid_force_control_the_emulator_retracts_and_a_new_service_shows_the_fault(tmp_path):
    """The backend killed while the force PID regulates: the target retracts on its own; the next service shows it.

    (The killed service cannot show anything: the one started after it, on the same data folder and target, does.)
    """
    data = tmp_path / "data"
    with emulator_and_service(data) as (em, svc):
        with svc.client("operator") as op:
            wait_online(op)
            assert op.post("/api/loop/land").status_code == 202
            wait_for("landed", lambda: loop_state(op)["mode"] == "in_contact_region", 60, 0.05)
            assert op.post("/api/loop/force-setpoint", json={"delta_f_hz": -0.3}).status_code == 200
            r = op.post("/api/loop/selector", json={"position": "force"})
            assert r.status_code == 200, r.text
            # regulating: the PID brings the tip into the force region and holds it there (from the landed
            # position, 100 nm behind the detection point, that takes about a second: waited for, not slept)
            wait_for("regulated", lambda: loop_state(op)["delta_f_hz"] < -0.2, 20, 0.05)
            before = loop_state(op)
        assert (before["mode"], before["online_controller"]) == ("force_control", "force"), before
        assert before["delta_f_hz"] < -0.1  # in contact: past the detection threshold
        svc.proc.kill()  # the backend dies mid-force-control: no bye, no more heartbeats
        t_kill = time.time()

        c = RawClient(em.port)  # a new "backend": what does the target say happened?
        try:
            fault = c.recv_until(lambda m: m["type"] == "event" and m["event"]["kind"] == "fault", 10)
            assert fault["backlog"] is True and "link lost" in fault["event"]["message"]
            assert fault["event"]["wall_time"] - t_kill < 0.5 + 0.25  # the watchdog time, and a busy scheduler
            st = c.wait_retracted_after_fault()  # the force PID is off, controller 1 took the tip back
            # off the sample: well behind the point where the force was first detected, and no force on it
            assert st["z_m"] < before["detection_z_m"] - 0.3e-6, (st["z_m"], before["detection_z_m"])
            assert st["selector"] == "controller2", st
            # and it stays off for the next second: the fine stage kept back, no attractive force on the probe
            # (Delta-f about 0 Hz averaged over its noise of a few 10 mHz, where it was -0.3 Hz regulated)
            later = [m["state"] for m in _messages_for(c, 1.0) if m["type"] == "state"]
            assert len(later) > 5 and max(x["z_m"] for x in later) < 0.2e-6
            assert np.mean([x["delta_f_hz"] for x in later]) > -0.05, [x["delta_f_hz"] for x in later]
            assert "link lost" in st["last_fault"]
        finally:
            c.close()

        # a service started again on the same data folder: online, showing what the target did, serving
        with service(data, f"tcp://{em.address}") as again:
            again.wait_ready()
            with again.client("operator") as op:
                wait_online(op)
                st = wait_for("the fault shown", lambda: (s := loop_state(op))["mode"] == "fault" and s, 15)
                assert "link lost" in st["last_fault"] and st["z_m"] < 0.2e-6 and st["phase"] == "retracted", st
                assert op.get("/api/health").json()["status"] == "ok"
                assert op.get("/api/designs").status_code == 200
                r = op.post("/api/loop/retract", json={"reason": "after the link cut"})
                assert r.status_code == 200 and r.json()["delivered"] is True


def test_a_stalled_backend_trips_the_watchdog_then_reconnects_and_shows_the_fault(tmp_path):
    """SIGSTOP: the connection stays open but nothing arrives; only the watchdog can tell."""
    sim = slow_approach_sim(tmp_path)
    with emulator_and_service(tmp_path / "data", sim) as (em, svc), svc.client("operator") as op:
        wait_online(op)
        land_until_approaching(op)
        svc.proc.process.send_signal(signal.SIGSTOP)
        try:
            em.proc.wait_line(r"link lost \(nothing received from the backend for 0\.\d+ s\): tip retracted", 10)
        finally:
            svc.proc.process.send_signal(signal.SIGCONT)
        # the backend wakes up to a closed link, reconnects, and shows what the target did meanwhile
        st = wait_for(
            "the fault, once back online, with the tip back",
            lambda: (s := loop_state(op))["mode"] == "fault" and s["z_m"] < 0.2e-6 and s,
            30,
        )
        assert st["target_online"] is True and "link lost" in st["last_fault"] and st["phase"] == "retracted"
        assert op.get("/api/health").json()["status"] == "ok"


def test_an_unreachable_target_leaves_the_service_up_and_degraded(tmp_path):
    port = free_port()  # nobody listens there
    with service(tmp_path / "data", f"tcp://127.0.0.1:{port}") as svc:
        svc.wait_ready()
        with svc.client("operator") as op:
            h = op.get("/api/health").json()
            assert (h["status"], h["target_online"], h["target_kind"], h["loop_mode"]) == (
                "degraded", False, "tcp", "offline"
            )  # fmt: skip
            assert h["target_address"] == f"127.0.0.1:{port}" and h["loop_rate_hz"] > 0
            assert op.get("/api/loop").status_code == 503
            assert op.post("/api/loop/land").status_code == 503
            r = op.post("/api/loop/retract")
            assert r.status_code == 200 and r.json()["delivered"] is False
            assert op.get("/api/designs").status_code == 200
            with ws_collector(svc.url) as ws:  # telemetry still opens and says the loop is offline
                assert ws.of("hello")[0]["state"]["mode"] == "offline"
                wait_for("a state message", lambda: ws.of("state"), 5)
            assert ws.of("state")[0]["state"]["target_online"] is False


def test_a_stalled_target_is_shown_offline_and_retracts_when_it_resumes(tmp_path):
    """The board hangs mid-approach (SIGSTOP: no telemetry, no answers), then runs again (SIGCONT).

    The backend cannot move a hung target: it must say at once that the
    target is gone and keep serving; when the target runs again, its watchdog
    has heard nothing for seconds and retracts the tip before anything else.
    """
    sim = slow_approach_sim(tmp_path)
    with emulator_and_service(tmp_path / "data", sim) as (em, svc), svc.client("operator") as op:
        wait_online(op)
        with ws_collector(svc.url) as ws:
            before = land_until_approaching(op)
            em.proc.process.send_signal(signal.SIGSTOP)
            try:
                h = wait_for("the backend reports the target offline", lambda: _health_if(op, False), 10, 0.02)
                assert (h["status"], h["loop_mode"]) == ("degraded", "offline")
                wait_for("target_offline event", lambda: ws.events("target_offline"), 10)
                # the service keeps serving reads, and the safety stop is accepted (and logged as undelivered)
                assert op.get("/api/designs").status_code == 200
                r = op.post("/api/loop/retract", json={"reason": "target hung"})
                assert r.status_code == 200 and r.json()["delivered"] is False
                time.sleep(1.0)  # hung for a while
            finally:
                em.proc.process.send_signal(signal.SIGCONT)
            wait_online(op, 30)
            st = wait_for(
                "the resumed target shows the tip retracted after its watchdog fault",
                lambda: (s := loop_state(op))["mode"] == "fault" and s["phase"] == "retracted" and s,
                30,
                0.05,
            )
        assert before["z_m"] > 5e-7 and st["z_m"] < 0.2e-6, (before["z_m"], st["z_m"])
        assert st["online_controller"] == "c1" and "link lost" in st["last_fault"], st
