"""``afm serve --loop-process``: the simulated instrument in a process of its own, reached over loopback.

The loop's real time itself is a benchmark (``python bench/bench_service.py --scaling-process``: deadline
misses with 1 to 200 telemetry clients), not a test: a test may not depend on the machine's load.
"""

from __future__ import annotations

import os
import signal
import socket
import time

import httpx
import pytest

from afm.service.settings import Settings, SettingsError
from tests.processes import alive, children

from .conftest import SIM_SPEED, serve_cli, wait_loop


def test_a_loop_process_lands_retracts_and_ends_with_the_service(tmp_path):
    with serve_cli(tmp_path, "--loop-process") as svc:
        deadline = time.monotonic() + 60
        while not (h := httpx.get(f"{svc.url}/api/health").json())["target_online"]:
            assert time.monotonic() < deadline, h
            time.sleep(0.1)
        emulators = [pid for pid, cmd in children(svc.process.pid) if "target-emulator" in cmd]
        assert len(emulators) == 1, children(svc.process.pid)
        assert h["loop_process"] and h["target_kind"] == "sim"
        assert h["sim_speed"] == SIM_SPEED  # the child's pace (it was null: the link does not carry it)
        assert h["target_address"].startswith("127.0.0.1:")
        op = svc.client()
        op.post("/api/loop/land", json={}).raise_for_status()
        st = wait_loop(op, lambda s: s["mode"] == "in_contact_region", 90)
        # the loop's own state, over the wire, saying what it runs on as the health does
        assert st["target_kind"] == "sim" and st["contact_detected"]
        op.post("/api/loop/retract", json={"reason": "test"}).raise_for_status()
        wait_loop(op, lambda s: s["mode"] == "retracted", 30)
        svc.process.kill()  # SIGKILL: the service cannot stop its child itself
        svc.process.wait()
    deadline = time.monotonic() + 20
    while alive(emulators[0]):  # the kernel ends it with its parent (PR_SET_PDEATHSIG)
        assert time.monotonic() < deadline, "the loop's process outlived the service"
        time.sleep(0.1)


def test_a_loop_process_that_dies_is_started_again_and_the_instrument_comes_back_retracted(tmp_path):
    with serve_cli(tmp_path, "--loop-process") as svc:
        op = svc.client()
        wait_loop(op, lambda s: s.get("target_online") and s["mode"] == "retracted", 60)  # 503 while offline
        op.post("/api/loop/land", json={}).raise_for_status()
        wait_loop(op, lambda s: s["mode"] == "in_contact_region", 90)
        (first,) = [pid for pid, cmd in children(svc.process.pid) if "target-emulator" in cmd]
        os.kill(first, signal.SIGKILL)  # the instrument's process crashes, the tip in the force region
        deadline = time.monotonic() + 20
        while alive(first):
            assert time.monotonic() < deadline, "the killed loop process is still there"
            time.sleep(0.05)
        r = op.post("/api/loop/retract", json={"reason": "test: the instrument went away"})
        assert r.status_code == 200 and r.json()["accepted"], r.text  # the retract answers, even now
        deadline = time.monotonic() + 20
        while not ended_events(op):
            assert time.monotonic() < deadline, op.get("/api/events", params={"limit": 50}).json()
            time.sleep(0.05)
        # said after the link was closed: from then on the loop is not the dead process's last state (offline: 503,
        # or already the new process's: retracted)
        r = op.get("/api/loop")
        assert r.status_code == 503 or (r.status_code == 200 and r.json()["mode"] == "retracted"), r.text
        # back: the event log says the process ended, then online again
        deadline = time.monotonic() + 60
        while not online_again_after_the_kill(op):
            assert time.monotonic() < deadline, op.get("/api/events", params={"limit": 50}).json()
            time.sleep(0.1)
        st = op.get("/api/loop").json()
        assert st["target_online"] and st["mode"] == "retracted" and not st["contact_detected"], st  # started over
        (second,) = [pid for pid, cmd in children(svc.process.pid) if "target-emulator" in cmd]
        assert second != first
        op.post("/api/loop/land", json={}).raise_for_status()  # the design was installed on the new one
        wait_loop(op, lambda s: s["mode"] == "in_contact_region", 90)
        op.post("/api/loop/retract", json={"reason": "test: end"}).raise_for_status()
        wait_loop(op, lambda s: s["mode"] == "retracted", 30)


def test_a_loop_process_whose_port_was_taken_meanwhile_comes_back_on_another(tmp_path):
    with serve_cli(tmp_path, "--loop-process") as svc:
        op = svc.client()
        wait_loop(op, lambda s: s.get("target_online") and s["mode"] == "retracted", 60)
        old = httpx.get(f"{svc.url}/api/health").json()["target_address"]
        host, port = old.rsplit(":", 1)
        squatter = _take_the_port_of_a_killed_loop_process(svc, (host, int(port)))
        with squatter:
            deadline = time.monotonic() + 120
            while not (
                (h := httpx.get(f"{svc.url}/api/health").json())["target_online"] and h["target_address"] != old
            ):
                assert time.monotonic() < deadline, (h, op.get("/api/events", params={"limit": 50}).json())
                time.sleep(0.2)
            assert h["target_address"].startswith(f"{host}:"), h
            events = op.get("/api/events", params={"limit": 50}).json()["events"]
            assert any(e["kind"] == "target_online" and h["target_address"] in e["message"] for e in events), events
            assert op.get("/api/loop").json()["mode"] == "retracted"  # started over
            op.post("/api/loop/land", json={}).raise_for_status()  # the design was installed on the new one
            wait_loop(op, lambda s: s["mode"] == "in_contact_region", 90)
            op.post("/api/loop/retract", json={"reason": "test: end"}).raise_for_status()
            wait_loop(op, lambda s: s["mode"] == "retracted", 30)


def _take_the_port_of_a_killed_loop_process(svc, address: tuple[str, int]) -> socket.socket:
    """Kill the loop's process and listen on its port before the service starts it again there.

    The port is free once the service has closed its side of the link (until then the dead process's side holds
    it) and the service waits a second before a restart, and the new process takes a second or more to start: a
    race this process wins in practice. When the new process takes the port first, it is killed again: each quick
    end makes the service wait longer before the next start (1 s, 5 s, 30 s).
    """
    for _ in range(3):
        (pid,) = [p for p, cmd in children(svc.process.pid) if "target-emulator" in cmd]
        os.kill(pid, signal.SIGKILL)
        deadline = time.monotonic() + 60
        while True:
            squatter = socket.socket()
            squatter.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # past the dead link's TIME_WAIT
            try:
                squatter.bind(address)
                squatter.listen()  # accepts nothing: the link's attempts there time out in their handshake
                return squatter
            except OSError:
                squatter.close()
            if [p for p, cmd in children(svc.process.pid) if "target-emulator" in cmd and p != pid]:
                break  # a new process started: on this port if it is online there
            assert time.monotonic() < deadline, "the port of the killed loop process was never free"
            time.sleep(0.01)
        wait_loop(svc.client(), lambda s: s.get("target_online") and s["mode"] == "retracted", 120)
    raise AssertionError("the service started the loop's process again on its port before the test could take it")


def ended_events(op: httpx.Client, events: list[dict] | None = None) -> list[int]:
    """Ids of the events saying the loop's process was killed, newest first."""
    events = events if events is not None else op.get("/api/events", params={"limit": 50}).json()["events"]
    said = "the simulated loop's process ended (killed by SIGKILL)"
    return [e["event_id"] for e in events if e["kind"] == "target_offline" and said in e["message"]]


def online_again_after_the_kill(op: httpx.Client) -> bool:
    events = op.get("/api/events", params={"limit": 50}).json()["events"]  # newest first
    ended = ended_events(op, events)
    return bool(ended) and any(e["kind"] == "target_online" and e["event_id"] > ended[0] for e in events)


def test_a_loop_process_is_for_the_simulated_target_only(tmp_path):
    with pytest.raises(SettingsError, match="simulated target only"):
        Settings(data_dir=tmp_path, target="tcp://127.0.0.1:5020", loop_process=True)
