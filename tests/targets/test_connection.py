"""The one ``afm-target/1`` connection both ends use: framing on a real socket pair, exits, watchdog reasons."""

from __future__ import annotations

import socket
import threading

import pytest

from afm.targets.wire import (
    MAX_BAD_MESSAGES,
    PROTOCOL_VERSION,
    SEND_TIMEOUT_S,
    Connection,
    FrameDecoder,
    VersionMismatch,
    WireError,
    decode,
    encode,
    read_hello,
)


class _Recorder(Connection):
    """A connection that keeps what it received and why it was closed."""

    peer_closed = "the other end hung up"

    def __init__(self, sock: socket.socket):
        super().__init__(sock, "the peer")
        self.payloads: list[dict] = []
        self.closed: list[str] = []

    def close(self, reason: str) -> None:
        self.alive = False
        self.closed.append(reason)

    def keep(self, payload: bytes) -> None:
        self.payloads.append(decode(payload))


@pytest.fixture
def pair():
    a, b = socket.socketpair()
    yield a, b
    for s in (a, b):
        s.close()


def test_frames_cut_anywhere_arrive_whole_in_order_and_the_peer_closing_is_the_reason(pair):
    mine, theirs = pair
    conn = _Recorder(mine)
    stream = b"".join(encode({"type": "ping", "id": i, "t": float(i)}) for i in range(1, 51))
    for k in range(0, len(stream), 7):  # 7-byte pieces: every header and body is split somewhere
        theirs.sendall(stream[k : k + 7])
    theirs.shutdown(socket.SHUT_WR)
    assert conn.receive(conn.keep) == "the other end hung up"
    assert [p["id"] for p in conn.payloads] == list(range(1, 51))
    assert conn.decoder.pending == 0


def test_invalid_messages_past_the_limit_end_the_connection(pair):
    mine, theirs = pair
    conn = _Recorder(mine)

    def count_bad(payload: bytes) -> None:
        conn.bad_messages += 1

    theirs.sendall(encode({"type": "nonsense"}) * (MAX_BAD_MESSAGES + 5))
    reason = conn.receive(count_bad)
    assert reason == f"more than {MAX_BAD_MESSAGES} invalid messages from the peer"
    assert conn.bad_messages == MAX_BAD_MESSAGES + 1  # it stopped at the first one over, not at the end of the read


def test_a_frame_over_the_limit_is_reported_to_the_caller_and_ends_the_connection(pair):
    mine, theirs = pair
    conn = _Recorder(mine)
    conn.decoder = FrameDecoder(max_frame_bytes=64)
    told = []
    theirs.sendall(encode({"type": "ping", "id": 1, "t": 0.0, "pad": b"x" * 100}))
    reason = conn.receive(conn.keep, on_frame_too_large=told.append)
    assert reason.startswith("protocol error: frame of ") and "exceeds the limit of 64 bytes" in reason
    assert len(told) == 1 and told[0].code == "too_large" and conn.payloads == []


def test_the_idle_check_and_the_stop_event_end_the_reading(pair):
    mine, _theirs = pair
    conn = _Recorder(mine)
    calls = []

    def idle(now: float) -> str | None:
        calls.append(now)
        return "too quiet" if len(calls) == 2 else None

    assert conn.receive(conn.keep, on_idle=idle) == "too quiet" and len(calls) == 2
    stop = threading.Event()
    stop.set()
    assert conn.receive(conn.keep, stop=stop) is None


def test_a_payload_handler_that_closes_the_connection_ends_the_reading_at_once(pair):
    mine, theirs = pair
    conn = _Recorder(mine)

    def close_on_first(payload: bytes) -> None:
        conn.keep(payload)
        conn.close("handler said so")

    theirs.sendall(encode({"type": "ping", "id": 1, "t": 0.0}) * 3)
    assert conn.receive(close_on_first) is None
    assert len(conn.payloads) == 1 and conn.closed == ["handler said so"]


def test_silence_and_a_stalled_send_are_named_with_the_peer(pair):
    conn = _Recorder(pair[0])
    t0 = conn.last_rx
    assert conn.silence(t0 + 0.4, 0.5) is None
    assert conn.silence(t0 + 0.75, 0.5) == "nothing received from the peer for 0.75 s"
    assert conn.stalled_send(t0 + 100.0) is None  # no send in progress
    conn.send_started = t0
    assert conn.stalled_send(t0 + SEND_TIMEOUT_S / 2) is None
    assert conn.stalled_send(t0 + SEND_TIMEOUT_S + 0.1) == f"the peer has not taken data for {SEND_TIMEOUT_S:g} s"


def test_send_delivers_whole_frames_and_a_failed_send_closes_with_the_reason(pair):
    mine, theirs = pair
    conn = _Recorder(mine)
    assert conn.send({"type": "ping", "id": 7, "t": 1.5})
    assert conn.send(lambda: {"type": "ping", "id": 8, "t": 2.5})  # built when sent
    assert conn.send({"type": "ping", "bad": object()})  # this side's bug: logged, the link kept
    decoder, got = FrameDecoder(), []
    while len(got) < 2:  # the two frames, however the socket hands them over
        got += decoder.feed(theirs.recv(1 << 16))
    assert [decode(p)["id"] for p in got] == [7, 8] and decoder.pending == 0
    theirs.close()
    mine.shutdown(socket.SHUT_WR)
    assert not conn.send({"type": "ping", "id": 9, "t": 0.0})
    assert len(conn.closed) == 1 and conn.closed[0].startswith("cannot send to the peer: ")
    assert not conn.send({"type": "ping", "id": 10, "t": 0.0})  # closed: nothing more goes out


def test_read_hello_keeps_what_was_pipelined_and_refuses_everything_else(pair):
    mine, theirs = pair
    hello = {"type": "hello", "protocol": PROTOCOL_VERSION, "client": "test"}
    theirs.sendall(encode(hello) + encode({"type": "ping", "id": 1, "t": 0.0}))
    obj, rest = read_hello(mine, FrameDecoder(), "the peer")
    assert obj == hello and [decode(p)["type"] for p in rest] == ["ping"]

    for first, error, match in (
        ({"type": "error", "code": "busy", "message": "busy"}, WireError, "the peer refused the connection: busy"),
        ({"type": "ping", "id": 1, "t": 0.0}, WireError, "the first message from the peer must be 'hello', got 'ping'"),
        ({"type": "hello", "protocol": "afm-target/0"}, VersionMismatch, "the peer speaks 'afm-target/0'"),
    ):  # fmt: skip
        theirs.sendall(encode(first))
        with pytest.raises(error, match=match):
            read_hello(mine, FrameDecoder(), "the peer")
