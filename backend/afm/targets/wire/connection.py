"""One ``afm-target/1`` connection, whichever end holds it.

The backend's link to a target (:mod:`afm.targets.remote`) and the
emulator's session with a backend (:mod:`afm.targets.emulator`) are the same
connection seen from two sides: whole frames sent under one lock (so that a
watchdog sees a send that stalls), received bytes framed without ever
blocking inside a half-read frame, invalid messages counted, silence and
stalled sends reported with the same words. :class:`Connection` is that
part; what a message means, and what a lost link does to the tip, stays with
the side that subclasses it.
"""

from __future__ import annotations

import logging
import select
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from pydantic import BaseModel

from afm.targets.wire import framing

log = logging.getLogger(__name__)

#: how often a receiving connection wakes up when nothing arrives (to check its exits)
POLL_S = 0.1


class Connection:
    """The framed half of one TCP connection: sending, receiving, the counts a watchdog reads.

    Parameters
    ----------
    sock : socket.socket
        Connected, handshake done or about to be (blocking mode is set by :meth:`receive`'s caller).
    peer : str
        How messages name the other end ("the backend", "the target").
    decoder : FrameDecoder, optional
        The decoder the handshake already fed (bytes pipelined after a hello stay in it).

    Notes
    -----
    Subclasses implement :meth:`close` (idempotent: mark the connection down
    and wake whatever waits on it); :meth:`send` calls it when a send fails.
    """

    #: the reason given when the peer closes the stream (a subclass names what that means on its side)
    peer_closed = "the peer closed the connection"

    def __init__(self, sock: socket.socket, peer: str, decoder: framing.FrameDecoder | None = None):
        self.sock, self.peer = sock, peer
        self.decoder = decoder if decoder is not None else framing.FrameDecoder(framing.MAX_FRAME_BYTES)
        self.alive = True
        self.last_rx = time.monotonic()
        #: monotonic time of the send in progress, None between sends (the watchdogs read it)
        self.send_started: float | None = None
        self.bad_messages = 0
        self._send_lock = threading.Lock()

    def close(self, reason: str) -> None:  # pragma: no cover - every side defines what closing means
        raise NotImplementedError

    # --- sending -------------------------------------------------------------------------------
    def send(self, msg: BaseModel | Callable[[], BaseModel]) -> bool:
        """Build (when given a callable), encode and send one message whole.

        Returns False, with the connection closed, when the link failed; a
        message this side cannot encode is a bug of this side: logged, the
        link kept.
        """
        try:
            if callable(msg) and not isinstance(msg, BaseModel):
                msg = msg()
            frame = framing.encode(msg)
        except (framing.WireError, TypeError, ValueError) as exc:
            log.error("cannot send to %s: %s", self.peer, exc)
            return True
        return self.send_frame(frame)

    def send_frame(self, frame: bytes) -> bool:
        """Send one encoded frame whole; False (and the connection closed) when the link failed."""
        failure = None
        with self._send_lock:
            if not self.alive:
                return False
            self.send_started = time.monotonic()
            try:
                self.sock.sendall(frame)
            except OSError as exc:
                failure = exc
            finally:
                self.send_started = None
        if failure is not None:
            self.close(f"cannot send to {self.peer}: {failure}")
            return False
        return True

    def free_socket(self) -> None:
        """Close the descriptor once no thread is inside a send (after :meth:`close`)."""
        with self._send_lock:
            self.sock.close()

    # --- receiving -----------------------------------------------------------------------------
    def receive(
        self,
        on_payload: Callable[[bytes], Any],
        *,
        on_idle: Callable[[float], str | None] | None = None,
        on_frame_too_large: Callable[[framing.FrameTooLarge], Any] | None = None,
        stop: threading.Event | None = None,
    ) -> str | None:
        """Read and frame until the connection ends; returns why, or None when it was closed elsewhere.

        Parameters
        ----------
        on_payload : callable
            Called with each complete frame payload, in order.
        on_idle : callable, optional
            Called with the monotonic time when nothing arrived for
            :data:`POLL_S`; a string it returns ends the connection with that
            reason (silence, a stalled send, an unanswered upload).
        on_frame_too_large : callable, optional
            Called before the connection ends on a frame over the limit (the
            rest of the stream cannot be framed any more), e.g. to tell the peer.
        stop : threading.Event, optional
            This side is shutting down: return None.
        """
        while self.alive and not (stop is not None and stop.is_set()):
            ready, _, _ = select.select([self.sock], [], [], POLL_S)
            if not ready:
                reason = on_idle(time.monotonic()) if on_idle is not None else None
                if reason is not None:
                    return reason
                continue
            try:
                data = self.sock.recv(1 << 16)
            except OSError as exc:
                return f"connection error: {exc}"
            if not data:
                return self.peer_closed
            self.last_rx = time.monotonic()
            try:
                payloads = self.decoder.feed(data)
            except framing.FrameTooLarge as exc:
                if on_frame_too_large is not None:
                    on_frame_too_large(exc)
                return f"protocol error: {exc}"
            for p in payloads:
                on_payload(p)
                if not self.alive:
                    return None
                if self.bad_messages > framing.MAX_BAD_MESSAGES:
                    return f"more than {framing.MAX_BAD_MESSAGES} invalid messages from {self.peer}"
        return None

    # --- what a watchdog sees ------------------------------------------------------------------
    def silence(self, now: float, limit_s: float) -> str | None:
        """The reason to drop a link that sent nothing for more than ``limit_s``, else None."""
        quiet = now - self.last_rx
        return f"nothing received from {self.peer} for {quiet:.2f} s" if quiet > limit_s else None

    def stalled_send(self, now: float) -> str | None:
        """The reason to drop a link whose send has not completed for :data:`SEND_TIMEOUT_S`, else None."""
        started = self.send_started
        if started is not None and now - started > framing.SEND_TIMEOUT_S:
            return f"{self.peer} has not taken data for {framing.SEND_TIMEOUT_S:g} s"
        return None


def read_hello(sock: socket.socket, decoder: framing.FrameDecoder, peer: str) -> tuple[dict[str, Any], list[bytes]]:
    """Wait for the peer's first message, check it is a hello of this protocol version.

    Returns
    -------
    hello : dict
        The decoded hello (the caller validates it with its message model).
    rest : list of bytes
        Whatever the peer pipelined after it: none of it may be lost.

    Raises
    ------
    WireError
        The peer answered with an error (it refused the connection: busy, wrong version), or
        with something else than a hello; :class:`VersionMismatch` for another protocol version.
    TimeoutError, OSError
        Nothing whole within :data:`HANDSHAKE_TIMEOUT_S`, or the peer went away.
    """
    payloads = framing.recv_payloads(sock, decoder, framing.HANDSHAKE_TIMEOUT_S)
    obj = framing.decode(payloads[0])
    if obj["type"] == "error":
        raise framing.WireError(f"{peer} refused the connection: {obj.get('message')}", str(obj.get("code")))
    if obj["type"] != "hello":
        raise framing.WireError(f"the first message from {peer} must be 'hello', got {obj['type']!r}", "handshake")
    if obj.get("protocol") != framing.PROTOCOL_VERSION:
        raise framing.VersionMismatch(obj.get("protocol"))
    return obj, payloads[1:]
