"""``afm-target/1``: framing and validation, then the same rules against a real emulator's socket."""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from pydantic import ValidationError

from afm.design import load_design
from afm.plans.plan import preset_plan_documents
from afm.simulation.engine import Simulator
from afm.targets.remote import build_upload
from afm.targets.target import TELEMETRY_COLUMNS
from afm.targets.wire import (
    HEADER,
    MAX_FRAME_BYTES,
    PROTOCOL_VERSION,
    TO_BACKEND,
    TO_TARGET,
    BackendHello,
    ForceSetpoint,
    FrameDecoder,
    FrameTooLarge,
    Land,
    Matrix,
    Ping,
    Retract,
    Telemetry,
    WireError,
    decode,
    encode,
    parse,
)

from .conftest import emulator


@pytest.fixture(scope="module")
def design():
    return load_design()


@pytest.fixture(scope="module")
def upload(design):
    return build_upload(design, "paper-default", 50000.0)


# --- framing and validation, no process ------------------------------------------------------------


def test_frames_survive_any_chunking_of_the_stream():
    msgs = [{"type": "ping", "id": i, "t": i / 3} for i in range(1, 6)] + [{"type": "bye"}]
    stream = b"".join(encode(m) for m in msgs)
    assert HEADER.unpack_from(stream)[0] == len(msgpack.packb(msgs[0]))  # 4-byte big-endian length, then the map
    for chunk in (1, 3, 7, len(stream)):
        dec = FrameDecoder()
        got = [decode(p) for i in range(0, len(stream), chunk) for p in dec.feed(stream[i : i + chunk])]
        assert got == msgs and dec.pending == 0


def test_an_oversized_frame_is_refused_from_its_header():
    dec = FrameDecoder(max_frame_bytes=1024)
    with pytest.raises(FrameTooLarge, match="2000 bytes exceeds the limit of 1024") as e:
        dec.feed(HEADER.pack(2000) + b"x" * 10)
    assert e.value.code == "too_large"
    with pytest.raises(WireError, match="exceeds the frame limit"):
        encode({"type": "x", "blob": b"\0" * 2048}, max_frame_bytes=1024)


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        (b"\xc1", "not one msgpack map"),  # a reserved msgpack byte
        (msgpack.packb({"type": "ping"}) + b"\x01", "not one msgpack map"),  # trailing bytes
        (msgpack.packb([1, 2]), "must be a msgpack map"),
        (msgpack.packb({"id": 3}), "needs a string 'type'"),
        (msgpack.packb({1: 2}), "not one msgpack map"),  # map keys are strings
        (b"", "not one msgpack map"),
    ],
    ids=["reserved-byte", "trailing", "array", "no-type", "int-key", "empty"],
)
def test_malformed_payloads_are_protocol_errors(payload, match):
    with pytest.raises(WireError, match=match) as e:
        decode(payload)
    assert e.value.code == "malformed"


@pytest.mark.parametrize(
    ("msg", "code", "match"),
    [
        ({"type": "fly", "id": 4}, "unknown_type", "unknown message type 'fly'"),
        ({"type": "force_setpoint", "id": 5, "delta_f_hz": math.nan}, "invalid", "delta_f_hz"),
        ({"type": "force_setpoint", "id": 5, "delta_f_hz": "0.1"}, "invalid", "delta_f_hz"),
        ({"type": "land", "id": 6, "protocol": "../etc/passwd"}, "invalid", "protocol"),
        ({"type": "land", "id": 6, "extra": 1}, "invalid", "extra"),
        ({"type": "selector", "id": 7, "position": "c1"}, "invalid", "position"),
        ({"type": "ping", "id": 0, "t": 0.0}, "invalid", "id"),
        ({"type": "start_sweep", "id": 8, "sweep_id": "s", "request": {"omega_rad_s": -1}}, "invalid", "request"),
    ],
    ids=["unknown", "nan", "string-number", "bad-name", "extra-field", "bad-selector", "zero-id", "bad-sweep"],
)
def test_invalid_messages_name_the_field_and_keep_the_id(msg, code, match):
    with pytest.raises(WireError, match=match) as e:
        parse(msg, TO_TARGET)
    assert e.value.code == code
    assert e.value.request_id == (msg["id"] or None)


def test_matrices_and_blocks_are_checked():
    good = Matrix.of(np.arange(6.0).reshape(2, 3))
    assert np.array_equal(good.array(), np.arange(6.0).reshape(2, 3))
    assert good.data == np.arange(6.0).astype("<f8").tobytes()  # little-endian float64, row-major
    with pytest.raises(ValidationError, match="needs 48 bytes"):
        Matrix.model_validate({"shape": [2, 3], "data": b"\0" * 40})
    with pytest.raises(ValidationError, match="non-finite"):
        Matrix.of(np.array([[np.inf]]))
    rows = np.random.default_rng(0).standard_normal((50, len(TELEMETRY_COLUMNS)))
    block = parse(decode(encode(Telemetry.of(rows, first_sample=1234, dropped=7))[4:]), TO_BACKEND)
    assert (block.first_sample, block.dropped, block.n) == (1234, 7, 50)
    assert np.array_equal(block.rows(), rows)
    bad = Telemetry.of(rows, 0).model_dump()
    bad["columns"]["z_m"] = np.full(50, np.nan).tobytes()
    with pytest.raises(WireError, match="non-finite"):
        parse(bad, TO_BACKEND)
    del bad["columns"]["z_m"]
    with pytest.raises(WireError, match="missing"):
        parse(bad, TO_BACKEND)


def test_the_upload_is_the_simulators_own_discretisation(design, upload):
    """What the backend uploads is what the simulator would run at that rate (no mismatch to report)."""
    sim = Simulator(design)
    for mine in sim.discrete:
        assert mine.relative_difference(upload.controllers[mine.name].discrete()) == 0.0
    frame = encode(upload)
    assert len(frame) < MAX_FRAME_BYTES
    back = parse(decode(frame[4:]), TO_TARGET)
    assert back == upload
    assert set(back.supervisor.protocols) == {"protocol-i", "protocol-ii", "protocol-iii", "identification"}
    assert back.safety.crash_delta_f_hz == -1.0 and back.safety.fine_travel_m == 1.5e-6
    wrong = upload.model_dump()
    wrong["controllers"]["c1"]["Phi_on"]["shape"] = [4, 4]
    with pytest.raises(WireError, match="Phi_on"):
        parse(wrong, TO_TARGET)


# --- the command line ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--port", "70000"], "must be in 0..65535"),
        (["--port", "x"], "must be an integer"),
        ([], "--port"),
        (["--port", "0", "--sim", "/nonexistent/sim.json"], "does not exist"),
        (["--port", "0", "--host", "no-such-host.invalid"], "cannot listen on"),
        (["--port", "0", "--sim-speed", "0"], "sim_speed (simulated seconds per second) must be a number between 1"),
    ],
    ids=["port-range", "port-text", "no-port", "bad-sim", "bad-host", "bad-speed"],
)
def test_bad_options_exit_2_with_a_message(args, message):
    r = subprocess.run(
        [sys.executable, "-m", "afm.cli", "target-emulator", *args], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_a_busy_port_exits_2_naming_it():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        r = subprocess.run(
            [sys.executable, "-m", "afm.cli", "target-emulator", "--port", str(port)],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    assert r.returncode == 2 and f"cannot listen on 127.0.0.1:{port}" in r.stderr, r.stderr


# --- against a real emulator ------------------------------------------------------------------------


#: the tests sharing ``emu``: one worker runs them all under ``--dist loadgroup`` (one emulator start, not two)
on_emu = pytest.mark.xdist_group("targets-emu")


@pytest.fixture(scope="module")
def emu():
    """One emulator for the module; these tests never upload, so its tip stays at power-on."""
    with emulator() as em:
        yield em


@on_emu
def test_handshake_announces_version_rate_and_watchdog(emu, raw_clients):
    c = raw_clients(emu.port)
    h = c.hello
    assert h["type"] == "hello" and h["protocol"] == PROTOCOL_VERSION
    assert h["sample_rate_hz"] == 50000.0 and h["watchdog_s"] == 0.5 and h["heartbeat_s"] == 0.1
    assert h["telemetry_columns"] == list(TELEMETRY_COLUMNS)
    assert {"land", "retract", "upload", "start_sweep", "watchdog"} <= set(h["capabilities"])
    assert h["design_id"] is None  # power-on: nothing uploaded
    assert c.request(lambda i: Ping(id=i, t=12.5))["result"]["t"] == 12.5


@on_emu
def test_a_version_mismatch_is_a_clear_error_then_the_connection_closes(emu, raw_clients):
    c = raw_clients(emu.port, hello=False, heartbeat=False)
    c.send(BackendHello(protocol="afm-target/2"))
    err = c.recv(10)
    assert err["type"] == "error" and err["code"] == "version_mismatch"
    assert "afm-target/2" in err["message"] and PROTOCOL_VERSION in err["message"]
    assert c.recv(10) is None


@on_emu
def test_the_first_message_must_be_hello(emu, raw_clients):
    c = raw_clients(emu.port, hello=False, heartbeat=False)
    c.send(Land(id=1))
    err = c.recv(10)
    assert (err["type"], err["code"]) == ("error", "handshake") and "'hello'" in err["message"]
    assert c.recv(10) is None


@on_emu
def test_malformed_messages_get_an_error_and_the_connection_stays(emu, raw_clients):
    c = raw_clients(emu.port)
    c.send_raw(HEADER.pack(3) + b"\xc1\xc1\xc1")
    assert c.recv_until(lambda m: m["type"] == "error", 10)["code"] == "malformed"
    c.send({"type": "warp", "id": 77})
    err = c.recv_until(lambda m: m["type"] == "error", 10)
    assert (err["code"], err["id"]) == ("unknown_type", 77)
    c.send({"type": "force_setpoint", "id": 78, "delta_f_hz": float("inf")})
    err = c.recv_until(lambda m: m["type"] == "error", 10)
    assert (err["code"], err["id"]) == ("invalid", 78) and "delta_f_hz" in err["message"]
    assert c.request(lambda i: Ping(id=i, t=1.0))["type"] == "ack"  # still served


@on_emu
def test_an_oversized_frame_closes_the_connection_and_the_target_serves_the_next(emu, raw_clients):
    c = raw_clients(emu.port)
    c.send_raw(HEADER.pack(MAX_FRAME_BYTES + 1))
    err = c.recv_until(lambda m: m["type"] == "error", 10)
    assert err["code"] == "too_large" and str(MAX_FRAME_BYTES) in err["message"]
    assert c.wait_closed(10) < 10
    c.close()
    again = raw_clients(emu.port)  # the emulator goes on (its session ended, not the process)
    assert again.hello["type"] == "hello"


@on_emu
def test_one_backend_at_a_time(emu, raw_clients):
    first = raw_clients(emu.port)
    assert first.hello["type"] == "hello", first.hello  # the previous test's client has left: not busy
    second = raw_clients(emu.port, hello=False, heartbeat=False)
    err = second.recv(10)
    # the emulator's log says what it did with each connection, should the answer not be "busy"
    assert err is not None and (err["type"], err["code"]) == ("error", "busy"), (err, emu.proc.output())
    assert first.request(lambda i: Ping(id=i, t=0.0))["type"] == "ack"


@on_emu
def test_before_any_upload_the_tip_is_held_retracted(emu, raw_clients, design):
    # built before connecting: discretising takes a while on a loaded machine, and a connection that stays silent
    # past the target's watchdog (0.5 s) is dropped (a fresh-clone run lost its link so, with a broken pipe)
    wrong_rate = build_upload(design, "paper-default", 40000.0)
    protocols = preset_plan_documents()
    force = next(p for p in protocols["protocol-iii"]["phases"] if p["controller"] == "force")
    force["setpoint_hz"] = -3.0  # three times the crash limit
    deep_force = build_upload(design, "paper-default", 50000.0, protocols=protocols)
    c = raw_clients(emu.port)
    r = c.request(lambda i: Land(id=i))
    assert r["type"] == "refused" and "no design uploaded" in r["message"]
    r = c.request(lambda i: ForceSetpoint(id=i, delta_f_hz=-0.3))
    assert r["type"] == "refused"
    r = c.request(lambda i: Retract(id=i, origin="tests"))
    assert r["type"] == "ack" and r["result"]["retracted"] is True
    # an upload discretised at another rate than the hello's is refused, naming both rates
    r = c.request(lambda i: wrong_rate.model_copy(update={"id": i}))
    assert r["type"] == "refused" and "40000 Hz" in r["message"] and "50000 Hz" in r["message"]
    # so is one whose protocol would regulate the force beyond the probe's safe range
    r = c.request(lambda i: deep_force.model_copy(update={"id": i}))
    assert r["type"] == "refused" and "force setpoint -3 Hz is outside the probe's safe range" in r["message"], r
    assert not any(m["type"] in ("state", "telemetry") for m in c.seen)  # no loop, nothing streamed


# --- with an uploaded loop: watchdog, reconnection, a slow backend ---------------------------------


def _land_and_wait_approaching(c, upload, timeout_s: float = 30) -> dict:
    r = c.request(lambda i: upload.model_copy(update={"id": i}))
    assert r["type"] == "ack", r
    assert r["result"]["installed"] is True and r["result"]["mismatch_detected"] is False
    assert r["result"]["mismatch"] == {"c1": 0.0, "c2": 0.0}
    st = c.recv_until(lambda m: m["type"] == "state", 10)["state"]
    assert (st["target_kind"], st["mode"], st["design_id"]) == ("tcp", "retracted", "paper-default")
    assert c.request(lambda i: Land(id=i))["type"] == "ack"
    return c.recv_until(
        lambda m: m["type"] == "state" and m["state"]["mode"] == "approaching" and m["state"]["z_m"] > 5e-7, timeout_s
    )["state"]


@pytest.mark.slow
def test_a_silent_backend_trips_the_watchdog_and_the_next_one_is_told(raw_clients, upload):
    with emulator() as em:
        c = raw_clients(em.port)
        _land_and_wait_approaching(c, upload)
        c.send_raw(HEADER.pack(3) + b"\xc1\xc1\xc1")  # a malformed frame mid-run: refused, the loop unaffected
        assert c.recv_until(lambda m: m["type"] == "error", 5)["code"] == "malformed"
        c.recv_until(lambda m: m["type"] == "telemetry", 5)
        blocks = [m for m in c.seen if m["type"] == "telemetry"]
        assert len(blocks) > 3
        for a, b in itertools.pairwise(blocks):  # contiguous: each block starts where the previous one ended
            assert b["first_sample"] == a["first_sample"] + len(a["columns"]["t_s"]) // 8
        last_sample = blocks[-1]["first_sample"]
        c.stop_heartbeat()
        t_silent = time.time()
        closed_after = c.wait_closed(5)
        assert 0.3 < closed_after < 3.0  # the 0.5 s watchdog (the last ping left up to 0.1 s before)
        c.close()

        n = raw_clients(em.port)
        assert "link lost" in (n.hello["last_fault"] or "")
        fault = n.recv_until(lambda m: m["type"] == "event" and m["event"]["kind"] == "fault", 10)
        assert fault["backlog"] is True and "link lost" in fault["event"]["message"]
        assert fault["event"]["wall_time"] - t_silent < 0.5 + 0.5  # the watchdog time, plus a busy scheduler
        st = n.wait_retracted_after_fault()
        assert "link lost" in st["last_fault"]
        tel = n.recv_until(lambda m: m["type"] == "telemetry", 5)
        assert tel["first_sample"] > last_sample  # the loop ran on all along
        # a reconnecting backend's sync upload keeps the loop (and its fault) as it is
        r = n.request(lambda i: upload.model_copy(update={"id": i}))
        assert r["type"] == "ack" and r["result"]["installed"] is False
        # a tampered upload runs, and the difference is reported
        d = upload.model_dump()
        phi = np.frombuffer(d["controllers"]["c2"]["Phi_on"]["data"], dtype="<f8").copy()
        phi[0] *= 1.001
        d["controllers"]["c2"]["Phi_on"]["data"] = phi.tobytes()
        d["mode"] = "install"
        r = n.request(lambda i: d | {"id": i})
        assert r["type"] == "ack" and r["result"]["installed"] is True and r["result"]["mismatch_detected"] is True
        assert r["result"]["mismatch"]["c1"] == 0.0 and r["result"]["mismatch"]["c2"] > 1e-6


@pytest.mark.slow
def test_every_thread_of_the_emulator_runs_with_its_loops_scheduling(raw_clients, upload):
    # a thread at a lower priority than the loop's, descheduled while it holds the GIL, would stall the loop
    with emulator() as em:
        c = raw_clients(em.port)
        assert c.request(lambda i: upload.model_copy(update={"id": i}))["type"] == "ack"  # the loop runs
        tasks = Path(f"/proc/{em.proc.process.pid}/task")

        def policies() -> dict[int, int]:
            out = {}
            for t in tasks.iterdir():
                with contextlib.suppress(ProcessLookupError):  # a thread that ended meanwhile
                    out[int(t.name)] = os.sched_getscheduler(int(t.name))
            return out

        # the warm-up thread (normal scheduling: it starts before the connection threads ask for real time) is
        # joined before the upload's ack, but its OS thread may linger in /proc for a moment after the join: a
        # thread whose policy differs must still be there after a while to count (a fresh run met the lingering one)
        seen, deadline = policies(), time.monotonic() + 10.0
        while len(set(seen.values())) > 1 and time.monotonic() < deadline:
            time.sleep(0.1)
            seen = policies()
        # the main thread, the watchdog, the connection's reader, writer and commands threads and the loop's
        assert len(seen) >= 6, seen
        # real-time where the system grants it (this machine: root), normal for all where it does not
        assert len(set(seen.values())) == 1, seen
        assert c.request(lambda i: Ping(id=i, t=0.0))["type"] == "ack"


def test_a_backend_that_does_not_read_loses_telemetry_not_the_loop(raw_clients, upload):
    with emulator() as em:
        c = raw_clients(em.port, rcvbuf=4096)
        r = c.request(lambda i: upload.model_copy(update={"id": i}))
        assert r["type"] == "ack"
        st0 = c.recv_until(lambda m: m["type"] == "state", 10)
        # pinging, never reading: the target's sends back up until its send buffer is full, and it then drops what
        # lags. How soon that happens depends on the loop's pace on this machine (a fresh run met a loaded one whose
        # 1 s pause still fit the buffers): each round pauses twice as long, until the target has had to drop
        dropped = 0
        for pause_s in (1.0, 2.0, 4.0, 8.0, 16.0):
            n_seen = len(c.seen)
            time.sleep(pause_s)
            # the loop ran on meanwhile: its clock advanced with the wall clock (some slack for a busy machine)
            later = st0["state"]["time_s"] + 0.6 * pause_s
            c.recv_until(lambda m, t=later: m["type"] == "state" and m["state"]["time_s"] > t, 30)
            dropped = sum(m["dropped"] for m in c.seen[n_seen:] if m["type"] == "telemetry")
            if dropped:
                break
            st0 = c.recv_until(lambda m: m["type"] == "state", 10)
        blocks = [m for m in c.seen if m["type"] == "telemetry"]
        seen = [(b["first_sample"], len(b["columns"]["t_s"]) // 8, b["dropped"]) for b in blocks]
        assert dropped > 0, f"a backend this slow must be told it lost samples: {seen}"
        for (f0, n0, _), (f1, _, d1) in itertools.pairwise(seen):
            assert f1 - (f0 + n0) == d1  # every gap is announced
        assert c.request(lambda i: Ping(id=i, t=0.0))["type"] == "ack"  # and the link is still up
