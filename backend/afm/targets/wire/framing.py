"""Framing of ``afm-target/1``: frames, msgpack maps, arrays, the wire's limits and errors.

Every message is a *frame*: a 4-byte big-endian unsigned length followed by
that many bytes of one msgpack map with a ``"type"`` key. Arrays are msgpack
``bin`` of little-endian IEEE-754 float64 (row-major for matrices).
``docs/target-protocol.md`` is the reference.

Nothing here does I/O on its own except :func:`recv_payloads`, the blocking
read used during the handshake; a running connection
(:class:`afm.targets.wire.connection.Connection`) feeds received bytes to a
:class:`FrameDecoder` so that a slow or hostile peer can never make it wait
inside a half-read frame.

>>> frame = encode({"type": "ping", "id": 1, "t": 0.0})
>>> FrameDecoder().feed(frame[:3]), len(FrameDecoder().feed(frame))
([], 1)
"""

from __future__ import annotations

import socket
import struct
import time
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np
from pydantic import BaseModel

from afm.errors import AFMError

#: the protocol this module speaks; a peer announcing another one is refused
PROTOCOL_VERSION = "afm-target/1"
#: the frame header: payload length, 4 bytes, big-endian unsigned
HEADER = struct.Struct(">I")
#: largest payload either side accepts (an upload with the design document is ~0.5 MB)
MAX_FRAME_BYTES = 16 * 1024 * 1024
#: dtype of every array on the wire
WIRE_DTYPE = np.dtype("<f8")
#: the backend sends at least one message (a ping) every HEARTBEAT_S
HEARTBEAT_S = 0.1
#: the target retracts the tip when nothing arrived from the backend for WATCHDOG_S
WATCHDOG_S = 0.5
#: the backend declares the link lost when nothing arrived from the target for LINK_TIMEOUT_S
LINK_TIMEOUT_S = 1.0
#: either side: the peer's hello must arrive within this time of the connection
HANDSHAKE_TIMEOUT_S = 5.0
#: either side: a send that has not completed after this long means a dead or stalled peer (the link is dropped)
SEND_TIMEOUT_S = 2.0
#: either side: invalid messages tolerated on one connection before it is closed
MAX_BAD_MESSAGES = 100
#: largest number of samples in one telemetry or sweep block
MAX_BLOCK_SAMPLES = 100_000
#: largest controller order a target must accept
MAX_ORDER = 32
#: what the reference target (the emulator) can do; a board lists what it implements
CAPABILITIES = ("land", "retract", "selector", "force_setpoint", "upload", "start_sweep", "ping", "watchdog")


class WireError(AFMError):
    """A frame or message that breaks ``afm-target/1``; ``code`` is the wire error code."""

    def __init__(self, message: str, code: str = "invalid", request_id: int | None = None):
        super().__init__(message)
        self.code = code
        self.request_id = request_id


class FrameTooLarge(WireError):
    """A frame header announcing more than the receiver's limit: the stream cannot be trusted any more."""

    def __init__(self, size: int, limit: int):
        super().__init__(f"frame of {size} bytes exceeds the limit of {limit} bytes", "too_large")


class VersionMismatch(WireError):
    """The peer speaks another protocol version."""

    def __init__(self, theirs: object):
        super().__init__(
            f"protocol version mismatch: the peer speaks {theirs!r}, this side speaks {PROTOCOL_VERSION!r}",
            "version_mismatch",
        )


# --- framing -----------------------------------------------------------------------------------


def _default(obj: object) -> object:
    """msgpack fallback for numpy scalars and arrays a caller left in a message."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"cannot encode {type(obj).__name__} in an {PROTOCOL_VERSION} message")


def encode(msg: BaseModel | Mapping[str, Any], max_frame_bytes: int = MAX_FRAME_BYTES) -> bytes:
    """One frame (header + msgpack map) for ``msg``.

    Raises
    ------
    WireError
        The encoded message is larger than ``max_frame_bytes`` (code ``too_large``).
    """
    body = msg.model_dump() if isinstance(msg, BaseModel) else msg
    payload = msgpack.packb(body, use_bin_type=True, default=_default)
    if len(payload) > max_frame_bytes:
        raise WireError(f"message of {len(payload)} bytes exceeds the frame limit {max_frame_bytes}", "too_large")
    return HEADER.pack(len(payload)) + payload


class FrameDecoder:
    """Splits a byte stream into frame payloads, whatever the chunking of the reads.

    Parameters
    ----------
    max_frame_bytes : int
        Larger frames raise :class:`FrameTooLarge` as soon as their header is
        seen: the bytes are never buffered.
    """

    def __init__(self, max_frame_bytes: int = MAX_FRAME_BYTES):
        self.max_frame_bytes = max_frame_bytes
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        """Append received bytes; returns the payloads completed by them (possibly none)."""
        self._buf += data
        out = []
        while len(self._buf) >= HEADER.size:
            (size,) = HEADER.unpack_from(self._buf)
            if size > self.max_frame_bytes:
                raise FrameTooLarge(size, self.max_frame_bytes)
            end = HEADER.size + size
            if len(self._buf) < end:
                break
            out.append(bytes(self._buf[HEADER.size : end]))
            del self._buf[:end]
        return out

    @property
    def pending(self) -> int:
        """Bytes received but not yet part of a complete frame."""
        return len(self._buf)


def _no_ext(code: int, data: bytes) -> object:
    raise ValueError(f"msgpack extension type {code} is not part of {PROTOCOL_VERSION}")


def decode(payload: bytes) -> dict[str, Any]:
    """The msgpack map of one frame payload, checked to be a map with a string ``type``.

    Raises
    ------
    WireError
        Not msgpack, trailing bytes, not a map, or no ``type`` (code ``malformed``).
    """
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True, ext_hook=_no_ext, use_list=True)
    except Exception as exc:  # msgpack raises several unrelated types (ExtraData, FormatError, StackError, ...)
        raise WireError(f"frame is not one msgpack map: {type(exc).__name__}: {exc}", "malformed") from None
    if not isinstance(obj, dict):
        raise WireError(f"a message must be a msgpack map, got {type(obj).__name__}", "malformed")
    if not isinstance(obj.get("type"), str):
        raise WireError("a message needs a string 'type'", "malformed", request_id(obj))
    return obj


def request_id(obj: Mapping[str, Any]) -> int | None:
    rid = obj.get("id")
    return rid if isinstance(rid, int) and not isinstance(rid, bool) and 1 <= rid <= 2**53 else None


def recv_payloads(sock: socket.socket, decoder: FrameDecoder, timeout_s: float) -> list[bytes]:
    """Block until at least one whole frame arrived (handshakes only), at most ``timeout_s``.

    Returns every payload the reads completed: a peer may pipeline messages
    right after its hello, and none of them may be lost.

    Raises
    ------
    TimeoutError
        Nothing complete arrived in time.
    ConnectionError
        The peer closed the connection.
    FrameTooLarge
        A frame larger than the decoder's limit.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError(f"no complete message within {timeout_s:g} s")
        sock.settimeout(left)
        try:
            data = sock.recv(65536)
        except TimeoutError:
            continue
        if not data:
            raise ConnectionError("the peer closed the connection")
        payloads = decoder.feed(data)
        if payloads:
            return payloads


# --- arrays ------------------------------------------------------------------------------------


def pack_array(a: np.ndarray) -> bytes:
    """Array -> msgpack ``bin`` content: little-endian float64, row-major."""
    return np.ascontiguousarray(a, dtype=WIRE_DTYPE).tobytes()


def unpack_array(data: bytes) -> np.ndarray:
    """``bin`` content -> 1-D float64 array (a copy, in native byte order)."""
    if len(data) % WIRE_DTYPE.itemsize:
        raise ValueError(f"array of {len(data)} bytes is not a whole number of float64")
    return np.frombuffer(data, dtype=WIRE_DTYPE).astype(float)


def unpack_columns(data: Mapping[str, bytes], names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Check a columnar block (exactly ``names``, same length, finite) and unpack it."""
    if set(data) != set(names):
        missing = [c for c in names if c not in data]
        extra = sorted(set(data) - set(names))
        raise ValueError(f"columns must be exactly {', '.join(names)} (missing {missing}, unexpected {extra})")
    cols = {c: unpack_array(data[c]) for c in names}
    lengths = {a.size for a in cols.values()}
    if len(lengths) != 1:
        raise ValueError(f"columns of different lengths {sorted(lengths)}")
    n = lengths.pop()
    if n > MAX_BLOCK_SAMPLES:
        raise ValueError(f"{n} samples in one block (at most {MAX_BLOCK_SAMPLES})")
    if not all(np.isfinite(a).all() for a in cols.values()):
        raise ValueError("non-finite sample values")
    return cols
