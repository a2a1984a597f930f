"""``/ws/telemetry``: the live loop's samples, state and events, streamed.

Per rate (the client chooses it: one sample in ``decimation``), one
producer reads the loop's telemetry ring every frame period and encodes the
columnar frame once for every client of that rate
(:mod:`afm.service.fanout`): as JSON text (:class:`TelemetryFrame`, the
default, what a simple script reads) or, with ``?encoding=binary``, as a
binary message of little-endian float64 columns behind a JSON header
(:class:`TelemetryBinaryHeader`, what the UI reads). State, events and
errors are JSON text either way. The loop never waits for a client: one that
falls behind loses its oldest frames and its next frame says so
(``overflow``, ``dropped``); one whose socket does not take a frame within
``CLIENT_SEND_TIMEOUT_S`` is dropped: it is sent nothing more, its place in
the client cap is free at once, and its close frame (1008, saying why) follows
what its socket still holds, should it read again within ``CLOSE_TIMEOUT_S``.

A client only ever sends small telemetry configs. Anything else (a binary
frame, a message over ``MAX_CLIENT_MESSAGE``, invalid JSON, a wrong field)
gets an error message naming the problem; more than ``MAX_CLIENT_ERRORS``
of them, or more messages than ``CLIENT_MESSAGES_PER_S`` allows (burst
``CLIENT_MESSAGE_BURST``), close the connection (1008, policy violation).
The server refuses messages beyond its frame limit itself (``afm serve``:
64 KiB, close code 1009).

At most ``max_telemetry_clients`` (a setting) connections are served at once:
one more is refused with HTTP 503 and ``Retry-After`` before the upgrade
(the WebSocket denial response, which uvicorn supports); a server without it
would accept and close at once with code 1013 (try again later).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections.abc import Callable
from typing import Literal

from fastapi import APIRouter, Query, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse
from pydantic import ValidationError

from afm.service.fanout import FRAME_PERIOD_S, fanout_for
from afm_shared.schemas import StateMsg, TelemetryConfig, TelemetryHello
from afm_shared.schemas.loop import TELEMETRY_RATE_MAX_HZ, TELEMETRY_RATE_MIN_HZ

router = APIRouter(tags=["telemetry"])

STATE_PERIOD_S = 0.1
#: how long a dropped client's close frame (its reason) waits for the client to read it, s
CLOSE_TIMEOUT_S = 30.0
#: a WebSocket client whose socket takes no frame for this long is dropped (the wire to a target has its own)
CLIENT_SEND_TIMEOUT_S = 2.0
MAX_CLIENT_MESSAGE = 4096
MAX_CLIENT_ERRORS = 20
CLIENT_MESSAGES_PER_S = 20.0
CLIENT_MESSAGE_BURST = 50.0
POLICY_VIOLATION = 1008
TRY_AGAIN_LATER = 1013
#: seconds a client refused for the client cap is told to wait
RETRY_AFTER_S = 5
#: how samples frames can be encoded (``?encoding=``)
ENCODINGS = ("json", "binary")


def _decimation(loop_rate: float, rate_hz: float) -> int:
    return max(1, round(loop_rate / rate_hz))  # rate_hz validated: >= TELEMETRY_RATE_MIN_HZ


@router.websocket("/ws/telemetry")
async def telemetry(
    ws: WebSocket,
    rate_hz: str = Query(
        "1000",
        description=f"samples per second to send, {TELEMETRY_RATE_MIN_HZ:g} to {TELEMETRY_RATE_MAX_HZ:g} (the loop's)",
    ),
    encoding: str = Query("json", description="samples frames as JSON text (`json`) or binary (`binary`)"),
) -> None:
    # both refused here, not by the query's validation: a WebSocket route's says 403 and nothing else
    if encoding not in ENCODINGS:
        await _refuse(ws, f"encoding must be one of {', '.join(ENCODINGS)}, got {encoding[:40]!r}", 422)
        return
    rate = _rate(rate_hz)
    if rate is None:
        await _refuse(ws, f"rate_hz must be a number of samples per second from {TELEMETRY_RATE_MIN_HZ:g} to "
                          f"{TELEMETRY_RATE_MAX_HZ:g}, got {rate_hz[:40]!r}", 422)  # fmt: skip
        return
    state = ws.app.state
    cap = state.settings.max_telemetry_clients
    serving = getattr(state, "telemetry_clients", 0)  # counted on the event loop: no lock needed
    if serving >= cap:
        await _refuse(ws, f"{serving} telemetry clients are connected, the most this service serves "
                          f"(setting max_telemetry_clients = {cap}): try again later")  # fmt: skip
        return
    state.telemetry_clients = serving + 1
    counted = True

    def release() -> None:  # once: when the stream ends, before its close frame is waited for
        nonlocal counted
        if counted:
            counted = False
            state.telemetry_clients -= 1

    try:
        await _stream(ws, rate, encoding, release)
    finally:
        release()


def _rate(text: str) -> float | None:
    try:
        rate = float(text)
    except ValueError:
        return None
    # below the least rate, a client asking 1e-300 was served 0.001 without a word; NaN fails both
    return rate if TELEMETRY_RATE_MIN_HZ <= rate <= TELEMETRY_RATE_MAX_HZ else None


async def _refuse(ws: WebSocket, reason: str, status: int = 503) -> None:
    """An HTTP answer before the upgrade (503 with ``Retry-After``: the client cap; 422: a bad query);
    where the server cannot refuse an upgrade, close code 1013 (try again later) or 1008 after it."""
    headers = {"Retry-After": str(RETRY_AFTER_S)} if status == 503 else {}
    try:
        await ws.send_denial_response(JSONResponse({"detail": reason}, status_code=status, headers=headers))
    except RuntimeError:  # no WebSocket denial response extension
        await ws.accept()
        await ws.close(TRY_AGAIN_LATER if status == 503 else POLICY_VIOLATION, reason[:120])


async def _stream(
    ws: WebSocket, rate_hz: float, encoding: Literal["json", "binary"], release: Callable[[], None]
) -> None:
    app = ws.app
    target = app.state.target
    await ws.accept()
    if target is None:
        await ws.close(code=1011, reason="this service runs without a live loop")
        return
    hub = app.state.events
    events = hub.subscribe()
    fanout = fanout_for(app.state, target)
    loop_rate = fanout.loop_rate_hz
    sub = fanout.subscribe(_decimation(loop_rate, rate_hz), encoding)

    async def send_frame(frame: str | bytes) -> None:
        sending = ws.send_bytes(frame) if isinstance(frame, bytes) else ws.send_text(frame)
        await asyncio.wait_for(sending, CLIENT_SEND_TIMEOUT_S)

    async def send(obj: dict) -> None:
        await send_frame(json.dumps(obj, allow_nan=False))

    async def receive() -> None:
        errors, tokens, last = 0, CLIENT_MESSAGE_BURST, time.monotonic()
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                return
            now = time.monotonic()
            tokens = min(CLIENT_MESSAGE_BURST, tokens + (now - last) * CLIENT_MESSAGES_PER_S) - 1.0
            last = now
            if tokens < 0:
                await ws.close(POLICY_VIOLATION, f"more than {CLIENT_MESSAGES_PER_S:g} messages per second")
                return
            text = msg.get("text")
            if text is None:
                problem = "binary frames are not accepted: send a telemetry config as JSON text"
            elif len(text) > MAX_CLIENT_MESSAGE:
                problem = f"message of {len(text)} characters refused (max {MAX_CLIENT_MESSAGE})"
            else:
                try:
                    cfg = TelemetryConfig.model_validate_json(text)
                except ValidationError as exc:
                    e = exc.errors()[0]
                    where = ".".join(str(x) for x in e["loc"]) or "message"
                    problem = f"not a telemetry config: {where}: {e['msg']}"
                else:
                    fanout.move(sub, _decimation(loop_rate, cfg.rate_hz))
                    continue
            errors += 1
            if errors > MAX_CLIENT_ERRORS:
                await ws.close(POLICY_VIOLATION, f"more than {MAX_CLIENT_ERRORS} invalid messages")
                return
            await send({"type": "error", "message": problem})

    def state_msg() -> dict:
        st = target.state().model_copy(update={"lease_holder": app.state.lease.info().holder})
        return StateMsg(state=st).model_dump(mode="json")

    reader = asyncio.create_task(receive())
    close_code, close_reason = 1000, ""
    try:
        dec = sub.decimation
        hello = TelemetryHello(
            loop_rate_hz=loop_rate, rate_hz=loop_rate / dec, decimation=dec, encoding=encoding, state=target.state()
        )
        await send(hello.model_dump(mode="json"))
        next_state = 0.0
        while not reader.done():
            for frame in await sub.take(FRAME_PERIOD_S):
                await send_frame(frame)
            while not events.empty():
                await send(events.get_nowait())
            now = time.monotonic()
            if now >= next_state:
                next_state = now + STATE_PERIOD_S
                await send(state_msg())
    except TimeoutError:
        # stalled: drop it, the loop and the others go on. Say why: a plain close (1000, no reason)
        # reached a client that read again as if the stream had ended normally
        close_code = POLICY_VIOLATION
        close_reason = f"dropped: a frame waited more than {CLIENT_SEND_TIMEOUT_S:g} s for this client to read"
    except (WebSocketDisconnect, RuntimeError):
        pass  # the client left
    finally:
        fanout.unsubscribe(sub)
        hub.unsubscribe(events)
        reader.cancel()
        with contextlib.suppress(BaseException):
            await reader
        # a client that reads nothing takes no close frame either: its place in the client cap is given back
        # now (sixteen such sockets kept everyone else out while they stayed open), and the frame that says why
        # waits for it a while, not for ever
        release()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(ws.close(close_code, close_reason), CLOSE_TIMEOUT_S)
