"""Telemetry fan-out: each frame read from the loop's ring and encoded once, for every client of its rate.

Encoding the sample columns as JSON is what a telemetry frame costs (float
formatting of eight columns); with one encoder per client that cost grows
with the clients, on the event loop that also serves the operator's
commands. Here one producer per decimation (the rate a client chose) reads
the ring every frame period and encodes the columns once; each client gets
the same encoded body behind its own small header (``seq``, ``overflow``,
``dropped``, ``send_time``: per client, as :class:`TelemetryFrame` says).
A client that asked for binary frames gets the columns as the one
little-endian float64 block of the rate behind its own JSON header
(:class:`afm_shared.schemas.TelemetryBinaryHeader`); each encoding is made
only when a client of the rate uses it.

A client that does not keep up (its socket slow to take frames) keeps at
most ``MAX_QUEUED_FRAMES`` frames; beyond, its oldest frame is dropped and
its next frame says how many samples it lost (``overflow``, ``dropped``),
exactly as when a client fell behind the ring itself. The loop and the other
clients never wait for it.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from afm_shared.schemas import BINARY_DTYPE, BINARY_PREFIX
from afm_shared.schemas.loop import TELEMETRY_COLUMNS

Encoding = Literal["json", "binary"]

#: how often a producer reads the ring (s): 40 frames per second
FRAME_PERIOD_S = 0.025
#: the most samples one frame carries (a client at the loop's full rate gets 1250 per frame)
MAX_ROWS_PER_FRAME = 20000
#: frames a client may have waiting (s of telemetry: 80 x 25 ms = 2 s, the send timeout's worth)
MAX_QUEUED_FRAMES = 80


@dataclass
class _Frame:
    rows: int
    json_tail: str | None  # the encoded columns and what every client of the rate shares, a JSON object's tail
    binary_tail: str | None  # the binary header's shared fields, a JSON object's tail
    columns: bytes | None  # the binary frame's columns, one float64 block each

    def for_client(self, head: str, encoding: Encoding) -> str | bytes:
        if encoding == "json":
            return head + self.json_tail
        header = (head + self.binary_tail).encode()
        return BINARY_PREFIX.pack(len(header)) + header + self.columns


@dataclass(eq=False)
class Subscription:
    """One client's place in a rate group: its waiting frames and what it lost since its last frame."""

    decimation: int
    encoding: Encoding = "json"
    frames: deque = field(default_factory=deque)
    dropped: int = 0
    seq: int = 0
    ready: asyncio.Event = field(default_factory=asyncio.Event)

    def push(self, frame: _Frame) -> None:
        if len(self.frames) >= MAX_QUEUED_FRAMES:
            self.dropped += self.frames.popleft().rows
        self.frames.append(frame)
        self.ready.set()

    async def take(self, timeout_s: float) -> Iterator[str | bytes]:
        """The frames waiting (at most ``timeout_s`` for one), each as this client is sent it (text or bytes).

        Each frame is made for this client when the iterator reaches it, and leaves the queue only then: a client
        holds one message of its own at a time however many frames wait for it (those are its rate's, shared).
        Made all at once, a slow client's 80 waiting frames were 80 copies of its own: 100 slow clients of 200 kHz
        telemetry (the simulated loop at 4x its pace) took the service to 906 MB, 334 MB since
        (``python bench/bench_service.py --slow-clients``).
        """
        if not self.frames:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.ready.wait(), timeout_s)
        self.ready.clear()
        return self._messages(len(self.frames))

    def _messages(self, n: int) -> Iterator[str | bytes]:
        """The next ``n`` frames at most (those waiting at the take: frames arriving meanwhile wait for the next)."""
        for _ in range(n):
            if not self.frames:
                return
            f = self.frames.popleft()
            self.seq += 1
            head = (
                f'{{"type":"samples","seq":{self.seq},"overflow":{"true" if self.dropped else "false"},'
                f'"dropped":{self.dropped},"send_time":{time.time()!r},'
            )
            self.dropped = 0
            yield f.for_client(head, self.encoding)


class TelemetryFanout:
    """The producers of one loop's telemetry ring, one per decimation in use."""

    def __init__(self, ring, loop_rate_hz: float):
        self.ring = ring
        self.loop_rate_hz = loop_rate_hz
        self._groups: dict[int, set[Subscription]] = {}
        self._tasks: set[asyncio.Task] = set()  # strong references: the event loop keeps only weak ones

    def subscribe(self, decimation: int, encoding: Encoding = "json") -> Subscription:
        sub = Subscription(decimation, encoding)
        self._join(sub)
        return sub

    def move(self, sub: Subscription, decimation: int) -> None:
        """A client chose another rate: it gets that rate's frames from the next one on."""
        if decimation != sub.decimation:
            self.unsubscribe(sub)
            sub.decimation = decimation
            self._join(sub)

    def unsubscribe(self, sub: Subscription) -> None:
        group = self._groups.get(sub.decimation)
        if group is not None:
            group.discard(sub)
            if not group:  # the producer sees it and ends
                del self._groups[sub.decimation]

    def _join(self, sub: Subscription) -> None:
        dec = sub.decimation
        group = self._groups.get(dec)
        if group is None:  # a new group, a new producer (one of a group that emptied ends by itself)
            group = self._groups[dec] = set()
            task = asyncio.get_running_loop().create_task(self._produce(dec, group))
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)
        group.add(sub)

    async def _produce(self, dec: int, group: set[Subscription]) -> None:
        ring = self.ring
        cursor = ring.head
        dt_s = dec / self.loop_rate_hz
        while self._groups.get(dec) is group:
            head_wall = ring.head_wall_time
            rows, cursor, dropped = ring.read(cursor, MAX_ROWS_PER_FRAME)
            if dropped:  # the producer itself fell behind the ring: every client of the rate lost these
                for sub in group:
                    sub.dropped += dropped
            if rows.shape[0]:
                first = cursor - rows.shape[0]
                # keep the samples whose global index is a multiple of the decimation: consistent frames
                offset = (-first) % dec
                keep = rows[offset::dec]
                if keep.shape[0]:
                    frame = _encode(keep, first + offset, dt_s, head_wall, {s.encoding for s in group})
                    for sub in group:
                        sub.push(frame)
            await asyncio.sleep(FRAME_PERIOD_S)


def _encode(keep: np.ndarray, first: int, dt_s: float, head_wall: float, encodings: set[str]) -> _Frame:
    """One frame of the rows kept, in the encodings its clients use."""
    shared = {"first_sample": first, "dt_s": dt_s, "sample_wall_time": head_wall}
    json_tail = binary_tail = columns = None
    if "json" in encodings:
        body = {
            **shared,
            "t_s": keep[:, 0].tolist(), "z_m": keep[:, 1].tolist(), "z_ref_m": keep[:, 2].tolist(),
            "delta_f_hz": keep[:, 3].tolist(), "u_v": keep[:, 4].tolist(),
            "controller": keep[:, 5].astype(int).tolist(), "phase": keep[:, 6].astype(int).tolist(),
            "flags": keep[:, 7].astype(int).tolist(),
        }  # fmt: skip
        json_tail = json.dumps(body, allow_nan=False)[1:]
    if "binary" in encodings:
        binary_tail = json.dumps({**shared, "n": keep.shape[0], "columns": list(TELEMETRY_COLUMNS)})[1:]
        columns = np.ascontiguousarray(keep.T, dtype=BINARY_DTYPE).tobytes()  # column after column
    return _Frame(keep.shape[0], json_tail, binary_tail, columns)


def fanout_for(app_state, target) -> TelemetryFanout:
    """The fan-out of the app's live loop (made with the first client; a new one if the target changed)."""
    fan = getattr(app_state, "telemetry_fanout", None)
    if fan is None or fan.ring is not target.telemetry:
        fan = TelemetryFanout(target.telemetry, target.stats().loop_rate_hz)
        app_state.telemetry_fanout = fan
    return fan
