"""Telemetry fan-out: one encoding per rate for every client, each client's own count of what it lost."""

from __future__ import annotations

import asyncio
import json
import tracemalloc

import numpy as np
import pytest

from afm.service.fanout import FRAME_PERIOD_S, MAX_QUEUED_FRAMES, Subscription, TelemetryFanout, _Frame
from afm.targets.target import TelemetryRing
from afm_shared.schemas import BINARY_PREFIX, split_binary_frame
from afm_shared.schemas.loop import TELEMETRY_COLUMNS, TelemetryFrame
from tests.aio import run_in_own_loop


def _rows(first: int, n: int) -> np.ndarray:
    rows = np.zeros((n, len(TELEMETRY_COLUMNS)))
    rows[:, 0] = (first + np.arange(n)) * 2e-5  # t_s
    rows[:, 3] = -0.1  # delta_f_hz
    return rows


def test_clients_of_one_rate_get_the_same_samples_and_their_own_sequence():
    async def until(sub: Subscription, frames: list, samples: int) -> None:
        # as long as the producer needs, whatever the machine's load: frames arrive every period
        for _ in range(2000):
            if sum(len(f["t_s"]) for f in frames) >= samples:
                return
            frames += [json.loads(t) for t in await sub.take(FRAME_PERIOD_S)]
        raise AssertionError(f"{samples} samples not delivered: {sum(len(f['t_s']) for f in frames)}")

    async def run():
        ring = TelemetryRing(1 << 14)
        fan = TelemetryFanout(ring, 50_000.0)
        a, b, slow = fan.subscribe(1), fan.subscribe(1), fan.subscribe(10)
        await asyncio.sleep(0)  # the producers start, their cursors at the ring's head
        for k in range(8):  # 997 rows a block: not a multiple of the decimation, frames must still line up
            ring.append(_rows(997 * k, 997))
            await asyncio.sleep(FRAME_PERIOD_S)
        fa, fslow = [], []
        await until(a, fa, 8 * 997)
        await until(slow, fslow, len(range(0, 8 * 997, 10)))
        # the producer hands each frame to every client of its rate at once: b holds what a was given
        fb = [json.loads(t) for t in await b.take(0.0)]
        for s in (a, b, slow):
            fan.unsubscribe(s)
        return fa, fb, fslow

    fa, fb, fslow = run_in_own_loop(run())
    assert len(fa) == len(fb) > 0
    for x, y in zip(fa, fb, strict=True):
        TelemetryFrame.model_validate(x)  # the schema the clients read
        assert {k: v for k, v in x.items() if k != "send_time"} == {k: v for k, v in y.items() if k != "send_time"}
    assert [f["seq"] for f in fa] == list(range(1, len(fa) + 1))
    assert [i for f in fa for i in range(f["first_sample"], f["first_sample"] + len(f["t_s"]))] == list(range(8 * 997))
    # the other rate: one sample in ten, at global indices that are multiples of ten, none lost
    assert all(f["first_sample"] % 10 == 0 for f in fslow)
    samples = [i for f in fslow for i in range(f["first_sample"], f["first_sample"] + 10 * len(f["t_s"]), 10)]
    assert samples == list(range(0, 8 * 997, 10))
    assert not any(f["overflow"] for f in fa + fslow)


def test_a_client_that_falls_behind_loses_its_oldest_frames_and_is_told_how_many_samples():
    async def run():
        sub = Subscription(1)
        for i in range(MAX_QUEUED_FRAMES + 3):
            sub.push(_Frame(100, json.dumps({"first_sample": 100 * i, "t_s": [0.0] * 100})[1:], None, None))
        return [json.loads(t) for t in await sub.take(0.0)]

    frames = run_in_own_loop(run())
    assert len(frames) == MAX_QUEUED_FRAMES
    assert frames[0]["first_sample"] == 300 and frames[0]["overflow"] and frames[0]["dropped"] == 300
    assert not frames[1]["overflow"] and frames[1]["dropped"] == 0


def test_a_slow_client_holds_one_message_of_its_own_however_many_frames_wait_for_it():
    # 80 frames of 1 MB wait for a slow client: the rate group's, shared. Its messages are its own copies (its header
    # in front); made all at once they were 80 MB a client (16 slow clients took the service to 1.6 GB)
    tail = json.dumps({"first_sample": 0, "t_s": [0.125] * 100_000})[1:]  # about 1 MB of JSON
    late = _Frame(1, tail, None, None)

    async def run():
        sub = Subscription(1)
        for _ in range(MAX_QUEUED_FRAMES):
            sub.push(_Frame(100_000, tail, None, None))
        tracemalloc.start()
        messages = await sub.take(0.0)
        waiting, sizes = [], []
        for k, message in enumerate(messages):  # what the stream does: send it, then the next
            waiting.append(len(sub.frames))
            sizes.append(len(message))
            if k == 0:
                sub.push(late)  # a frame that comes meanwhile waits for the next take
            del message
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        return peak, waiting, sizes, list(sub.frames)

    peak, waiting, sizes, left = run_in_own_loop(run())
    # each frame leaves the queue as its message is made (the late one took the place of the first)
    assert waiting == [MAX_QUEUED_FRAMES - 1, *range(MAX_QUEUED_FRAMES - 1, 0, -1)]
    assert len(sizes) == MAX_QUEUED_FRAMES and min(sizes) > len(tail)
    assert peak < 3 * len(tail), f"{peak / 1e6:.1f} MB held at once for one client"
    assert left == [late]


def test_json_and_binary_clients_of_one_rate_get_the_same_samples():
    async def run():
        ring = TelemetryRing(1 << 14)
        fan = TelemetryFanout(ring, 50_000.0)
        text, binary = fan.subscribe(4, "json"), fan.subscribe(4, "binary")
        await asyncio.sleep(0)
        rows = _rows(0, 3001)
        rows[:, 1] = np.linspace(0.0, 1e-6, 3001) + 1e-12 / 3  # z_m: digits that a careless encoding would round
        rows[:, 5], rows[:, 7] = 2, 1 + 4  # controller c2; saturated + contact
        ring.append(rows)
        got_text, got_binary = [], []
        for _ in range(2000):  # as long as the producer needs, whatever the load
            got_text += await text.take(FRAME_PERIOD_S)
            got_binary += await binary.take(0.0)
            if sum(len(json.loads(t)["t_s"]) for t in got_text) >= 751:
                break
        for s in (text, binary):
            fan.unsubscribe(s)
        return rows, got_text, got_binary

    rows, got_text, got_binary = run_in_own_loop(run())
    assert all(isinstance(t, str) for t in got_text) and all(isinstance(b, bytes) for b in got_binary)
    from_text = {}
    for t in got_text:
        f = TelemetryFrame.model_validate_json(t)
        for k in range(len(f.t_s)):
            from_text[f.first_sample + 4 * k] = [getattr(f, c)[k] for c in TELEMETRY_COLUMNS]
    from_binary = {}
    for b in got_binary:
        header, body = split_binary_frame(b)
        assert header.columns == list(TELEMETRY_COLUMNS) and header.dt_s == 4 / 50_000.0
        cols = np.frombuffer(body, dtype="<f8").reshape(len(header.columns), header.n)
        for k in range(header.n):
            from_binary[header.first_sample + 4 * k] = cols[:, k].tolist()
    assert sorted(from_text) == sorted(from_binary) == list(range(0, 3001, 4))
    assert from_text == from_binary  # every column, bit for bit (JSON floats round-trip exactly)
    assert [from_binary[i] for i in (0, 3000)] == [rows[0].tolist(), rows[3000].tolist()]
    assert [split_binary_frame(b)[0].seq for b in got_binary] == list(range(1, len(got_binary) + 1))


def test_binary_frames_that_break_the_layout_are_refused_naming_the_problem():
    frame = _Frame(2, None, json.dumps({"first_sample": 0, "dt_s": 1e-3, "sample_wall_time": 0.0, "n": 2,
                                        "columns": ["t_s", "z_m"]})[1:], np.arange(4.0).tobytes())  # fmt: skip
    head = '{"type":"samples","seq":1,"overflow":false,"dropped":0,"send_time":0.0,'
    good = frame.for_client(head, "binary")
    header, body = split_binary_frame(good)
    assert header.n == 2 and np.frombuffer(body, "<f8").tolist() == [0.0, 1.0, 2.0, 3.0]
    for data, problem in (
        (good[:3], "has no header length"),
        (good[:20], "the header announces"),
        (good[:-8], "2 columns of 2 float64 need 32 bytes after the header, got 24"),
        (good + b"\0" * 8, "got 40"),
        (BINARY_PREFIX.pack(5) + b"nope!", "not a binary telemetry header"),
        (BINARY_PREFIX.pack(2) + b"{}", "not a binary telemetry header"),
    ):
        with pytest.raises(ValueError, match=problem):
            split_binary_frame(data)
