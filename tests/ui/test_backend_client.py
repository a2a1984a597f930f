"""The UI's backend client: headers per tab, refusals in words, telemetry that reconnects by itself."""

from __future__ import annotations

import asyncio
import json

import httpx
import pytest
from websockets.asyncio.server import serve

from afm_shared.schemas import EventMsg, StateMsg, SweepRequest, TelemetryFrame, TelemetryHello
from afm_ui.backend_client import (
    LEASE_HEADER,
    BackendClient,
    BackendError,
    Backoff,
    Session,
    parse_message,
    stream_telemetry,
)
from afm_ui.state import SampleRows
from tests.aio import run_in_own_loop

from .test_state import frame, loop_state

TOKEN = "t" * 32


def client_with(handler) -> BackendClient:
    return BackendClient("http://backend:8000", transport=httpx.MockTransport(handler))


def tab(name: str = "ui-h:1-tab-0", token: str | None = TOKEN) -> Session:
    return Session(name, token)


def run(coro):
    return run_in_own_loop(coro)


def test_control_requests_carry_the_tabs_name_and_the_token():
    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        if request.url.path == "/api/sweeps":
            return httpx.Response(202, json={"sweep_id": "sw-1"})
        return httpx.Response(200, json={"delta_f_hz": -0.3})

    async def go():
        c = client_with(handler)
        accepted = await c.set_force_setpoint(tab(), -0.3)
        sweep = await c.start_sweep(tab(), SweepRequest(omega_rad_s=5, amplitude_m=4e-8, cycles=1))
        await c.aclose()
        return accepted, sweep

    accepted, sweep = run(go())
    assert accepted == -0.3 and sweep == "sw-1"
    assert all(r.headers["X-AFM-Client"] == "ui-h:1-tab-0" for r in seen)
    assert all(r.headers["Authorization"] == f"Bearer {TOKEN}" for r in seen)
    assert json.loads(seen[0].content) == {"delta_f_hz": -0.3}
    assert json.loads(seen[1].content)["amplitude_m"] == 4e-8  # SI on the wire


def test_a_tab_that_is_not_logged_in_sends_no_control_request():
    seen: list[httpx.Request] = []

    async def go():
        c = client_with(lambda request: seen.append(request) or httpx.Response(200, json={}))
        try:
            await c.land(tab(token=None))
        finally:
            await c.aclose()

    with pytest.raises(BackendError, match="not logged in") as info:
        run(go())
    assert info.value.status == 401 and seen == []


def lease_json(holder: str | None, **extra) -> dict:
    return {"held": holder is not None, "holder": holder, "duration_s": 30.0, **extra}


def test_the_lease_id_is_kept_per_tab_sent_back_and_forgotten_on_release():
    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        name = request.headers["X-AFM-Client"]
        if request.url.path == "/api/lease" and request.method == "POST":
            return httpx.Response(200, json=lease_json(name, lease_id=f"secret-of-{name}"))
        if request.url.path == "/api/lease":
            return httpx.Response(200, json=lease_json(None))
        return httpx.Response(200, json={"delta_f_hz": -0.2}, headers={LEASE_HEADER: f"renewed-{name}"})

    a, b = tab("tab-a"), tab("tab-b")

    async def go():
        c = client_with(handler)
        info = await c.take_control(a)  # the lease_id field is not part of LeaseInfo: taken out first
        assert info.holder == "tab-a" and a.lease_id == "secret-of-tab-a" and b.lease_id is None
        await c.set_force_setpoint(a, -0.2)  # sends it; the response's header replaces it
        assert a.lease_id == "renewed-tab-a"
        await c.set_force_setpoint(b, -0.2)  # the other tab sent none (it had none)
        await c.release_control(a)
        await c.aclose()

    run(go())
    sent = [(r.method, r.url.path, r.headers["X-AFM-Client"], r.headers.get(LEASE_HEADER)) for r in seen]
    assert sent == [
        ("POST", "/api/lease", "tab-a", None),
        ("POST", "/api/loop/force-setpoint", "tab-a", "secret-of-tab-a"),
        ("POST", "/api/loop/force-setpoint", "tab-b", None),
        ("DELETE", "/api/lease", "tab-a", "renewed-tab-a"),
    ]
    assert a.lease_id is None and b.lease_id == "renewed-tab-b"


def test_without_lease_ids_from_the_backend_none_are_sent():
    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return httpx.Response(200, json=lease_json(request.headers["X-AFM-Client"]))

    s = tab()

    async def go():
        c = client_with(handler)
        await c.take_control(s)
        await c.take_control(s)
        await c.aclose()

    run(go())
    assert s.lease_id is None and all(LEASE_HEADER not in r.headers for r in seen)


@pytest.mark.parametrize(
    ("status", "detail", "logged_out"),
    [
        (409, "control is held by 'ui-h:1-tab-7' until 2026-01-01T00:00:00Z (20 s left)", False),
        (401, "invalid operator token", True),
    ],
)
def test_a_refused_lease_or_token_forgets_the_lease_id(status, detail, logged_out):
    s = Session("tab", TOKEN, lease_id="old-secret")

    async def go():
        c = client_with(lambda request: httpx.Response(status, json={"detail": detail}))
        try:
            await c.land(s)
        finally:
            await c.aclose()

    with pytest.raises(BackendError):
        run(go())
    assert s.lease_id is None and s.logged_in is not logged_out


def test_a_mode_refusal_keeps_the_lease_id():
    s = Session("tab", TOKEN, lease_id="secret")

    async def go():
        c = client_with(lambda request: httpx.Response(409, json={"detail": "the tip is not retracted"}))
        try:
            await c.land(s)
        finally:
            await c.aclose()

    with pytest.raises(BackendError):
        run(go())
    assert s.lease_id == "secret" and s.logged_in


@pytest.mark.parametrize(("status", "accepted"), [(200, True), (409, True), (401, False)])
def test_a_token_is_checked_without_taking_control(status, accepted):
    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        body = lease_json(None) if status == 200 else {"detail": "control is held by 'x'" if status == 409 else "no"}
        return httpx.Response(status, json=body)

    s = tab(token=None)

    async def go():
        c = client_with(handler)
        try:
            await c.verify_token(s, "typed-token")
        finally:
            await c.aclose()

    if accepted:
        run(go())
    else:
        with pytest.raises(BackendError) as info:
            run(go())
        assert info.value.status == 401
    assert [(r.method, r.url.path) for r in seen] == [("DELETE", "/api/lease")]
    assert seen[0].headers["Authorization"] == "Bearer typed-token"
    assert s.token is None  # checking is not logging in: the login panel stores it


def test_retract_never_depends_on_the_token():
    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return httpx.Response(200, json={"accepted": True})

    async def go():
        c = client_with(handler)
        await c.retract(tab("ui-h:1-tab-3"), "operator")
        await c.aclose()

    run(go())
    assert seen[0].url.path == "/api/loop/retract" and "Authorization" not in seen[0].headers
    assert seen[0].headers["X-AFM-Client"] == "ui-h:1-tab-3"


@pytest.mark.parametrize(
    ("status", "body", "words"),
    [
        (409, {"detail": "the tip is not landed: land it first"}, "Refused: the tip is not landed"),
        (
            422,
            {"detail": [{"loc": ["body", "delta_f_hz"], "msg": "outside the safe range", "type": "value_error"}]},
            "Delta-f setpoint: outside the safe range",
        ),
        (401, {"detail": "invalid operator token"}, "operator token"),
    ],
)
def test_refusals_raise_backend_errors_an_operator_can_read(status, body, words):
    async def go():
        c = client_with(lambda request: httpx.Response(status, json=body))
        try:
            await c.set_selector(tab("tab"), "force")
        finally:
            await c.aclose()

    with pytest.raises(BackendError) as info:
        run(go())
    assert info.value.status == status and words in str(info.value)


def test_an_unreachable_backend_is_said_so():
    def handler(request):
        raise httpx.ConnectError("connection refused")

    async def go():
        c = client_with(handler)
        try:
            await c.loop_state()
        finally:
            await c.aclose()

    with pytest.raises(BackendError, match="cannot be reached") as info:
        run(go())
    assert info.value.status is None


def test_telemetry_url_follows_the_backend_url():
    assert BackendClient("https://afm.lab:9000/base").telemetry_url == "wss://afm.lab:9000/base/ws/telemetry"
    assert BackendClient("http://127.0.0.1:8000/").telemetry_url == "ws://127.0.0.1:8000/ws/telemetry"


def hello_text() -> str:
    return TelemetryHello(loop_rate_hz=50_000, rate_hz=1000, decimation=50, state=loop_state()).model_dump_json()


def test_parse_message_knows_every_telemetry_type():
    import numpy as np

    assert isinstance(parse_message(hello_text()), TelemetryHello)
    assert isinstance(parse_message(frame(np.arange(3.0)).model_dump_json()), TelemetryFrame)
    assert isinstance(parse_message(StateMsg(state=loop_state()).model_dump_json()), StateMsg)
    ev = EventMsg(kind="contact_detected", time_s=1, wall_time=2, message="m").model_dump_json()
    assert isinstance(parse_message(ev), EventMsg)
    assert parse_message(json.dumps({"type": "error", "message": "too big"})) is None
    assert parse_message("{not json") is None


def test_binary_frames_decode_to_the_rows_the_service_encoded(caplog):
    import numpy as np

    from afm.service.fanout import _encode
    from afm_shared.schemas.loop import TELEMETRY_COLUMNS

    rng = np.random.default_rng(3)
    rows = rng.normal(size=(37, len(TELEMETRY_COLUMNS)))
    rows[:, 5:] = rng.integers(0, 8, size=(37, 3))  # controller, phase, flags: codes
    head = '{"type":"samples","seq":4,"overflow":true,"dropped":12,"send_time":1.0,'
    both = _encode(rows, 500, 2e-5, 1.0, {"json", "binary"})
    decoded = parse_message(both.for_client(head, "binary"))
    assert isinstance(decoded, SampleRows) and decoded.dropped == 12
    assert np.array_equal(decoded.rows, rows)  # bit for bit
    from_json = SampleRows.of_frame(TelemetryFrame.model_validate_json(both.for_client(head, "json")))
    assert np.array_equal(from_json.rows, rows) and from_json.dropped == 12
    # a frame whose layout is broken, or that lacks a column the UI draws, is logged and skipped
    assert parse_message(both.for_client(head, "binary")[:-8]) is None
    short = _encode(rows[:, :7], 500, 2e-5, 1.0, {"binary"})
    short.binary_tail = short.binary_tail.replace(', "flags"', "")
    assert parse_message(short.for_client(head, "binary")) is None
    assert "unreadable binary frame" in caplog.text and "no column flags" in caplog.text


def test_backoff_grows_to_a_cap_and_resets():
    b = Backoff(first_s=0.25, cap_s=5.0, rng=lambda: 0.5)
    assert [b.next_delay() for _ in range(7)] == [0.25, 0.5, 1.0, 2.0, 4.0, 5.0, 5.0]
    b.reset()
    assert b.next_delay() == 0.25


class Sink:
    def __init__(self):
        self.messages: list = []
        self.losses: list[str] = []

    def on_message(self, msg) -> None:
        self.messages.append(msg)

    def on_disconnected(self, reason: str, attempts: int, retry_in_s: float) -> None:
        self.losses.append(reason)


def test_telemetry_reconnects_after_the_backend_drops_the_stream():
    import numpy as np

    connections = 0

    async def handler(ws):
        nonlocal connections
        connections += 1
        assert "rate_hz=1000" in ws.request.path
        await ws.send(hello_text())
        await ws.send(frame(np.arange(5) * 1e-3).model_dump_json())
        if connections == 1:
            return  # closes: a backend restart, as the UI sees it
        await ws.wait_closed()  # the second stays open until the test closes the server

    async def go() -> Sink:
        sink = Sink()
        async with serve(handler, "127.0.0.1", 0) as server:
            port = server.sockets[0].getsockname()[1]
            task = asyncio.create_task(
                stream_telemetry(f"ws://127.0.0.1:{port}/ws/telemetry", 1000, sink, backoff=Backoff(first_s=0.01))
            )
            for _ in range(200):
                if sum(isinstance(m, TelemetryHello) for m in sink.messages) >= 2:
                    break
                await asyncio.sleep(0.02)
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task
        return sink

    sink = run(go())
    assert [type(m).__name__ for m in sink.messages] == ["TelemetryHello", "TelemetryFrame"] * 2
    assert sink.losses == ["the backend closed the telemetry stream"]


def test_a_silent_backend_counts_as_lost():
    async def handler(ws):
        await ws.send(hello_text())
        await ws.wait_closed()  # frozen: TCP is up, nothing comes until the test closes the server

    async def go() -> Sink:
        sink = Sink()
        async with serve(handler, "127.0.0.1", 0) as server:
            port = server.sockets[0].getsockname()[1]
            task = asyncio.create_task(
                stream_telemetry(f"ws://127.0.0.1:{port}/ws/telemetry", 1000, sink, stale_s=0.2, backoff=Backoff(1.0))
            )
            for _ in range(100):
                if sink.losses:
                    break
                await asyncio.sleep(0.02)
            task.cancel()
        return sink

    sink = run(go())
    assert sink.losses and "no telemetry for 0.2 s" in sink.losses[0]


def test_a_refused_connection_is_reported_and_retried():
    async def go() -> Sink:
        sink = Sink()
        task = asyncio.create_task(
            stream_telemetry("ws://127.0.0.1:9/ws/telemetry", 1000, sink, backoff=Backoff(first_s=0.01))
        )
        for _ in range(100):
            if len(sink.losses) >= 2:
                break
            await asyncio.sleep(0.02)
        task.cancel()
        return sink

    sink = run(go())
    assert len(sink.losses) >= 2 and "refuses connections" in sink.losses[0]


def test_a_cancellation_turned_into_a_timeout_still_stops_the_telemetry_task(monkeypatch):
    """Python 3.11: a task cancelled just as a timeout expires sees TimeoutError, not CancelledError."""
    import afm_ui.backend_client as bc

    entered = asyncio.Event()
    attempts = []

    class TimesOutWhenCancelled:
        async def __aenter__(self):
            attempts.append(1)
            entered.set()
            try:
                await asyncio.Event().wait()
            except asyncio.CancelledError:
                if len(attempts) > 1:
                    raise
                raise TimeoutError from None  # what asyncio.timeout() does when both happen at once

        async def __aexit__(self, *exc):
            return False

    monkeypatch.setattr(bc, "connect", lambda *a, **k: TimesOutWhenCancelled())

    class Sink:
        def on_message(self, msg): ...

        def on_disconnected(self, reason, attempts, retry_in_s): ...

    async def go():
        task = asyncio.create_task(stream_telemetry("ws://backend/ws/telemetry", 1000, Sink()))
        await asyncio.wait_for(entered.wait(), 5)
        task.cancel()
        done, _ = await asyncio.wait({task}, timeout=5)
        assert done, "the cancelled telemetry task went on reconnecting"
        assert task.cancelled() and len(attempts) == 1

    run(go())
