"""Misbehaving ``/ws/telemetry`` clients against the real ``afm serve`` (uvicorn, simulated AFM).

What ``afm.service.routers.telemetry`` promises, checked from the outside:

* a malformed message (not JSON, wrong type, unknown field, binary frame,
  more than ``MAX_CLIENT_MESSAGE`` characters) gets an error message naming
  the problem, the connection stays up; more than ``MAX_CLIENT_ERRORS`` of
  them close it with 1008; invalid UTF-8 is closed by the server (1007);
* a message beyond the server's frame limit (64 KiB) is refused: closed 1009;
* more messages than the rate limit allows: closed with 1008;
* a client that stops reading is dropped once a frame waits more than
  ``CLIENT_SEND_TIMEOUT_S`` for its socket: it gets nothing newer, and meanwhile
  the loop, the service's memory and another client's stream go on as before.

Throughout, a second client (:class:`Watcher`) keeps receiving frames: it
gets every sample the loop produced, and after each misbehaviour catches up
with the loop. Measured in the loop's own time, waited for, not timed: on a
loaded machine the loop and the clients slow down together.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import json
import math
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest
import websockets
from websockets.client import ClientProtocol
from websockets.frames import Frame, Opcode
from websockets.uri import parse_uri

from afm.service.routers import telemetry
from afm.targets.sim import SimTarget
from tests.aio import run_in_own_loop
from tests.service.conftest import serve_cli, wait_loop

pytestmark = [pytest.mark.xdist_group("ws-faults"), pytest.mark.slow]

#: what the healthy clients ask for (samples per second)
RATE_HZ = 1000.0
#: how long the healthy client may take to catch up with the loop after a misbehaviour (s): a bound for a stuck
#: stream, not a speed (it catches up within a frame's age, some 30 ms, on a quiet machine)
CATCH_UP_S = 60.0


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    # real time: the rates and the memory bounds below are per wall-clock second
    with serve_cli(tmp_path_factory.mktemp("ws-faults"), "--sim-speed", "1") as svc:
        yield svc


def connect(url: str, **kwargs):
    """A websockets client without compression (as the UI) and without a bound on its receive queue.

    A bounded queue that fills while a test does something else pauses the
    client's reading, and with it the server's answer to its close frame
    (the close then waits ``close_timeout`` and ends 1006).
    """
    return websockets.connect(url, compression=None, max_queue=None, **kwargs)


def ws_url(service, rate_hz: float = RATE_HZ) -> str:
    return service.url.replace("http", "ws", 1) + f"/ws/telemetry?rate_hz={rate_hz:g}"


def loop_time(service) -> float:
    return httpx.get(f"{service.url}/api/loop", timeout=10).json()["time_s"]


@dataclass
class Watcher:
    """A well-behaved client reading every message; counts the samples it gets and when."""

    url: str
    # (receive time (monotonic), loop time of the frame's first sample, of its last)
    frames: list[tuple[float, float, float]] = field(default_factory=list)
    seqs: list[int] = field(default_factory=list)
    overflow: bool = False
    closed: str | None = None

    async def run(self) -> None:
        try:
            async with connect(self.url) as ws:
                hello = json.loads(await ws.recv())
                assert hello["type"] == "hello"
                async for raw in ws:
                    msg = json.loads(raw)
                    if msg["type"] == "samples":
                        if msg["t_s"]:
                            self.frames.append((time.monotonic(), msg["t_s"][0], msg["t_s"][-1]))
                        self.seqs.append(msg["seq"])
                        self.overflow |= msg["overflow"]
        except websockets.ConnectionClosed as exc:
            self.closed = repr(exc)

    def served_s(self, t0: float, t1: float) -> float:
        """Loop time (s) of the samples received between ``t0`` and ``t1`` (monotonic)."""
        got = [(first, last) for t, first, last in self.frames if t0 <= t < t1]
        return max(last for _, last in got) - min(first for first, _ in got) if got else 0.0

    def newest_s(self) -> float:
        return self.frames[-1][2] if self.frames else -math.inf


@contextlib.asynccontextmanager
async def watching(service):
    """A :class:`Watcher` running while the block runs; after it: it got every sample up to the loop's time then."""
    w = Watcher(ws_url(service))
    task = asyncio.create_task(w.run())
    while not w.frames:  # streaming before the misbehaviour starts
        assert not task.done(), w.closed
        await asyncio.sleep(0.05)
    yield w
    t_end = await asyncio.to_thread(loop_time, service)
    deadline = time.monotonic() + CATCH_UP_S
    while w.newest_s() < t_end:  # the stream goes on past the misbehaviour
        assert not task.done(), f"the healthy client was disconnected: {w.closed}"
        assert time.monotonic() < deadline, f"the healthy client stuck at {w.newest_s():.3f} s, the loop at {t_end:.3f}"
        await asyncio.sleep(0.05)
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
    assert w.seqs == list(range(w.seqs[0], w.seqs[0] + len(w.seqs))) and not w.overflow  # nothing lost


async def next_of(ws, kind: str, timeout: float = 10.0) -> dict:
    """The next message of type ``kind`` (samples and state messages keep arriving in between)."""
    deadline = time.monotonic() + timeout
    while True:
        msg = json.loads(await asyncio.wait_for(ws.recv(), deadline - time.monotonic()))
        if msg["type"] == kind:
            return msg


async def closed_by_server(ws, timeout: float = 10.0) -> websockets.ConnectionClosed:
    """Read until the server closes; the close exception (its ``rcvd`` holds the code and reason)."""
    deadline = time.monotonic() + timeout
    with pytest.raises(websockets.ConnectionClosed) as info:
        while True:
            await asyncio.wait_for(ws.recv(), deadline - time.monotonic())
    return info.value


# -- (a) malformed messages --------------------------------------------------------------------------------------

MALFORMED = [
    pytest.param("this is not json", "not a telemetry config", id="not-json"),
    pytest.param('{"rate_hz": "fast"}', "rate_hz", id="wrong-type"),
    pytest.param('{"rate_hz": 100, "colour": "red"}', "colour", id="unknown-field"),
    pytest.param('{"rate_hz": -5}', "rate_hz", id="out-of-range"),
    pytest.param('{"rate_hz": 1e-300}', "rate_hz", id="below-the-least-rate"),
    pytest.param('{"rate_hz": NaN}', "rate_hz", id="nan"),
    pytest.param('{"type": "land"}', "type", id="wrong-message-type"),
    pytest.param("[1, 2, 3]", "not a telemetry config", id="json-array"),
    pytest.param("", "not a telemetry config", id="empty"),
    pytest.param(b"\x00\x01\x02binary", "binary frames are not accepted", id="binary-frame"),
    pytest.param("x" * 5000, "max 4096", id="too-long-for-a-config"),
]


@pytest.mark.parametrize(("message", "expected"), MALFORMED)
def test_a_malformed_message_gets_an_error_naming_it_and_the_stream_goes_on(service, message, expected):
    async def scenario():
        async with watching(service), connect(ws_url(service)) as ws:
            await next_of(ws, "hello")
            await ws.send(message)
            err = await next_of(ws, "error")
            assert expected in err["message"], err
            frame = await next_of(ws, "samples")  # still streaming, on the same connection
            assert frame["t_s"]
            # and it still takes a valid config: 100 samples per second from now on
            await ws.send(json.dumps({"type": "config", "rate_hz": 100}))
            await asyncio.sleep(0.3)
            await next_of(ws, "samples")
            dts = [(await next_of(ws, "samples"))["dt_s"] for _ in range(3)]
            assert dts == [pytest.approx(0.01)] * 3

    t1 = loop_time(service)
    run_in_own_loop(scenario())
    assert loop_time(service) > t1


def test_too_many_malformed_messages_close_the_connection_with_1008(service):
    async def scenario():
        async with watching(service), connect(ws_url(service)) as ws:
            await next_of(ws, "hello")
            for i in range(telemetry.MAX_CLIENT_ERRORS):
                await ws.send(f"junk {i}")
                await next_of(ws, "error")  # one at a time: below the rate limit's burst
            await ws.send("one too many")
            exc = await closed_by_server(ws)
            assert exc.rcvd is not None and exc.rcvd.code == 1008, exc
            assert f"more than {telemetry.MAX_CLIENT_ERRORS} invalid messages" in exc.rcvd.reason

    run_in_own_loop(scenario())


def test_invalid_utf8_text_is_closed_with_1007(service):
    async def scenario():
        async with watching(service), connect(ws_url(service)) as ws:
            await next_of(ws, "hello")
            await ws.send(b'{"rate_hz": "\xff\xfe"}', text=True)  # a text frame that is not UTF-8
            exc = await closed_by_server(ws)
            assert exc.rcvd is not None and exc.rcvd.code == 1007, exc

    run_in_own_loop(scenario())


# -- (b) oversized message ---------------------------------------------------------------------------------------


def test_a_2mb_message_is_refused_with_1009_and_the_service_is_fine(service):
    async def scenario():
        async with watching(service):
            async with connect(ws_url(service), close_timeout=5) as ws:
                await next_of(ws, "hello")
                with contextlib.suppress(websockets.ConnectionClosed):
                    await ws.send(json.dumps({"rate_hz": 10, "padding": "x" * (2 << 20)}))
                exc = await closed_by_server(ws)
            # the server refuses it from the frame header on (uvicorn's ws_max_size): it never reads 2 MB
            assert exc.rcvd is not None, exc
            assert exc.rcvd.code == 1009, exc
            # a new connection is served normally
            async with connect(ws_url(service)) as ws:
                await next_of(ws, "hello")
                assert (await next_of(ws, "samples"))["t_s"]

    run_in_own_loop(scenario())
    assert httpx.get(f"{service.url}/api/health").json()["status"] == "ok"


# -- (c) flood ---------------------------------------------------------------------------------------------------


def test_a_flood_of_messages_is_closed_with_1008(service):
    config = json.dumps({"type": "config", "rate_hz": 500})  # valid: the limit is on the rate, not on content

    async def scenario():
        async with watching(service), connect(ws_url(service)) as ws:
            await next_of(ws, "hello")
            sent = 0
            with contextlib.suppress(websockets.ConnectionClosed):
                for _ in range(int(telemetry.CLIENT_MESSAGE_BURST) * 4):
                    await ws.send(config)
                    sent += 1
            exc = await closed_by_server(ws)
            assert exc.rcvd is not None and exc.rcvd.code == telemetry.POLICY_VIOLATION, exc
            assert "messages per second" in exc.rcvd.reason
            assert sent > telemetry.CLIENT_MESSAGE_BURST  # the burst itself was taken

    run_in_own_loop(scenario())


def test_messages_within_the_rate_limit_are_all_served(service):
    async def scenario():
        async with connect(ws_url(service)) as ws:
            await next_of(ws, "hello")
            for _ in range(int(telemetry.CLIENT_MESSAGE_BURST) - 5):  # a burst, under its size
                await ws.send(json.dumps({"type": "config", "rate_hz": 200}))
            await asyncio.sleep(0.5)
            await next_of(ws, "samples")
            assert (await next_of(ws, "samples"))["dt_s"] == pytest.approx(0.005)

    run_in_own_loop(scenario())


# -- (d) a client that stops reading -----------------------------------------------------------------------------


class StalledClient:
    """A WebSocket client on a raw socket with a tiny receive buffer that reads nothing until :meth:`drain`.

    It asks for the full loop rate (50 kHz, a few MB/s of JSON), so the
    server's buffers for it fill within a second or two; a service that
    buffered without bound would show it in its memory.
    """

    def __init__(self, url: str):
        uri = parse_uri(url)
        self.proto = ClientProtocol(uri, max_size=None)
        host, port = uri.host, uri.port
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # before connect: a small window
        self.sock.settimeout(10)
        self.sock.connect((host, port))
        self.proto.send_request(self.proto.connect())
        self.sock.sendall(b"".join(self.proto.data_to_send()))
        head = b""
        while b"\r\n\r\n" not in head:  # the handshake answer only: byte by byte, nothing of the stream
            chunk = self.sock.recv(1)
            assert chunk, "closed during the handshake"
            head += chunk
        self.proto.receive_data(head)
        assert self.proto.handshake_exc is None, self.proto.handshake_exc

    def drain(self, timeout: float) -> tuple[list[dict], str]:
        """Read everything the server sent until it ends the connection: (messages, how it ended).

        How it ended: ``"close <code> (<name>) <reason>"``, ``"eof"``, ``"reset"`` or ``"still open"``.
        """
        messages, deadline = [], time.monotonic() + timeout
        while True:
            self.sock.settimeout(max(deadline - time.monotonic(), 0.01))
            try:
                data = self.sock.recv(1 << 16)
            except TimeoutError:
                return messages, "still open"
            except ConnectionResetError:
                return messages, "reset"
            if not data:
                return messages, "eof"
            self.proto.receive_data(data)
            for ev in self.proto.events_received():
                if isinstance(ev, Frame) and ev.opcode == Opcode.TEXT:
                    messages.append(json.loads(ev.data))
                elif isinstance(ev, Frame) and ev.opcode == Opcode.CLOSE:
                    return messages, f"close {self.proto.close_rcvd}"

    def close(self) -> None:
        self.sock.close()


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def ring_filled(service) -> None:
    """Wait until the loop has written its whole telemetry ring once: its pages are resident from then on.

    (The ring is allocated zeroed, so the kernel maps its pages as the loop
    first writes them: 32 MiB over the first ~10 s, which would pass for a
    leak in the memory check below.)
    """
    capacity = inspect.signature(SimTarget).parameters["ring_capacity"].default
    fill_s = capacity / httpx.get(f"{service.url}/api/health").json()["loop_rate_hz"]
    deadline = time.monotonic() + 2 * fill_s + 30
    while loop_time(service) < fill_s + 0.5:
        assert time.monotonic() < deadline, "the loop does not advance"
        time.sleep(0.2)


def test_a_client_that_stops_reading_is_dropped_and_blocks_nobody(service):
    stall_s = 5 * telemetry.CLIENT_SEND_TIMEOUT_S  # 10 s: ~30 MB of frames at 50 kHz, were they all buffered
    pid = service.process.pid
    ring_filled(service)

    async def scenario():
        async with watching(service) as w:
            rss0 = rss_kib(pid)
            slow = await asyncio.to_thread(StalledClient, ws_url(service, 50000))
            t_stall = time.time()
            m_stall, loop_stall = time.monotonic(), await asyncio.to_thread(loop_time, service)
            await asyncio.sleep(stall_s)  # it reads nothing meanwhile
            m_end, loop_end = time.monotonic(), await asyncio.to_thread(loop_time, service)
            grown_mib = (rss_kib(pid) - rss0) / 1024
            messages, ended = await asyncio.to_thread(slow.drain, 15.0)
            slow.close()
        # the healthy client was served during the stall, not only once the stalled one was dropped: most of the
        # loop's time meanwhile (a fanout waiting for the stalled socket serves nobody while it waits; a frame's age
        # on a quiet machine is some 30 ms of the 10 s); that nothing was lost, watching checks
        served, advanced = w.served_s(m_stall, m_end), loop_end - loop_stall
        assert served >= 0.5 * advanced, f"served {served:.2f} s of the loop's {advanced:.2f} s during the stall"
        # at 50 kHz the stalled client would have been sent ~3 MB/s; the service kept at most its socket buffers
        assert grown_mib < 12, f"the service grew by {grown_mib:.0f} MiB while a client did not read"
        # it was dropped: nothing newer than the send timeout after its buffers filled, then the reason
        assert ended.startswith("close 1008") and "dropped" in ended, ended
        frames = [m for m in messages if m["type"] == "samples"]
        assert frames, "it got the beginning of the stream"
        newest = max(f["send_time"] for f in frames) - t_stall
        assert newest < stall_s - telemetry.CLIENT_SEND_TIMEOUT_S, f"a frame {newest:.1f} s into the stall"

    t1 = loop_time(service)
    run_in_own_loop(scenario())
    # the loop went on meanwhile: a tenth of the stall at least (a loaded machine may hold it back a while, which
    # its deadline misses count; a loop waiting for the stalled client would stand still)
    assert loop_time(service) > t1 + 0.1 * stall_s


def test_the_service_is_healthy_after_all_that(service):
    h = httpx.get(f"{service.url}/api/health").json()
    assert h["status"] == "ok" and h["target_online"], h
    t1 = loop_time(service)
    with httpx.Client(base_url=service.url) as c:  # the simulated time moves on: waited for, not timed
        wait_loop(c, lambda s: s["time_s"] > t1 + 0.1, 60)

    async def one_stream():
        async with connect(ws_url(service)) as ws:
            hello = await next_of(ws, "hello")
            assert hello["rate_hz"] == RATE_HZ
            return await next_of(ws, "samples")

    assert run_in_own_loop(one_stream())["t_s"]
