"""A hostile client, run as its own process: ``python -m tests.security.attack URL --seconds S``.

It does what issue 10 measured against the service, all at once, until
``--seconds`` have passed:

* ``--bodies`` connections each POST an unauthenticated ``--body-mb`` body
  (``Content-Length`` announced, then streamed), over and over, half of them to
  ``/api/loop/land`` and half to ``/api/loop/retract``; as many again stream
  chunked bodies without a length (counted by the server while they arrive);
* ``--ws`` WebSocket clients ask ``/ws/telemetry`` for 1 kHz frames and read
  them without decoding (a client refused by the cap tries again every
  second);
* ``--slow`` slow readers open connections and send one header byte per
  second (slowloris).

It prints one JSON line with what it saw (status codes, WebSocket clients
served and refused). The measurements of the victim (the retract latency)
are taken by whoever started it, from another process: the attacker's own
CPU load must not be counted as the service's latency.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import json
import time
from pathlib import Path
from urllib.parse import urlsplit

import websockets

CHUNK = b"x" * 65536


async def _post_big(host: str, port: int, path: str, size: int, chunked: bool, stop: float, seen: collections.Counter):
    while time.monotonic() < stop:
        try:
            reader, writer = await asyncio.open_connection(host, port)
        except OSError:
            seen["connect_error"] += 1
            await asyncio.sleep(0.1)
            continue
        head = f"POST {path} HTTP/1.1\r\nHost: {host}:{port}\r\nContent-Type: application/json\r\n"
        head += "Transfer-Encoding: chunked\r\n\r\n" if chunked else f"Content-Length: {size}\r\n\r\n"
        try:
            writer.write(head.encode())
            sent = 0
            while sent < size and time.monotonic() < stop and not reader.at_eof():
                part = CHUNK[: min(len(CHUNK), size - sent)]
                writer.write(b"%x\r\n%s\r\n" % (len(part), part) if chunked else part)
                await writer.drain()
                sent += len(part)
                if reader._buffer:
                    break
            status = await asyncio.wait_for(reader.readline(), 5)
            seen[f"{path} {status.split(b' ')[1].decode() if status else 'closed'}"] += 1
        except (OSError, TimeoutError, IndexError):
            seen[f"{path} connection reset"] += 1
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()


async def _ws_client(url: str, stop: float, seen: collections.Counter) -> None:
    while time.monotonic() < stop:
        try:
            async with websockets.connect(url, max_size=None, open_timeout=5) as ws:
                seen["ws_served"] += 1
                while time.monotonic() < stop:
                    await asyncio.wait_for(ws.recv(decode=False), 5)
                    seen["ws_frames"] += 1
        except websockets.InvalidStatus as exc:
            seen[f"ws_refused_{exc.response.status_code}"] += 1
        except (OSError, TimeoutError, websockets.WebSocketException):
            seen["ws_closed"] += 1
        await asyncio.sleep(1.0)


async def _slowloris(host: str, port: int, stop: float, seen: collections.Counter) -> None:
    with contextlib.suppress(OSError):
        reader, writer = await asyncio.open_connection(host, port)
        seen["slow_open"] += 1
        writer.write(b"GET /api/health HTTP/1.1\r\n")
        while time.monotonic() < stop and not reader.at_eof():
            writer.write(b"X")
            await writer.drain()
            await asyncio.sleep(1.0)
        writer.close()


async def attack(url: str, seconds: float, bodies: int, body_mb: float, ws: int, slow: int) -> dict:
    parts = urlsplit(url)
    host, port = parts.hostname, parts.port
    stop = time.monotonic() + seconds
    seen: collections.Counter = collections.Counter()
    size = int(body_mb * 1e6)
    ws_url = f"ws://{host}:{port}/ws/telemetry?rate_hz=1000"
    tasks = [
        *(_post_big(host, port, ("/api/loop/land", "/api/loop/retract")[i % 2], size, False, stop, seen)
          for i in range(bodies)),
        *(_post_big(host, port, "/api/loop/land", size, True, stop, seen) for _ in range(bodies)),
        *(_ws_client(ws_url, stop, seen) for _ in range(ws)),
        *(_slowloris(host, port, stop, seen) for _ in range(slow)),
    ]  # fmt: skip
    await asyncio.gather(*tasks)
    return dict(seen)


def retract_latency_under_attack(
    url: str, seconds: float = 10.0, *, rate_hz: float = 20.0, **attack_args: float
) -> dict:
    """Retract the tip at ``rate_hz`` from this process while :func:`attack` runs in another one.

    Returns the latencies (s) of the retracts, their answers, the loop's
    deadline misses during the attack (``GET /api/health``) and what the
    attacker saw.
    """
    import subprocess
    import sys

    import httpx

    args = [f"--{k.replace('_', '-')}={v}" for k, v in attack_args.items()]
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.security.attack", url, f"--seconds={seconds + 2}", *args],
        stdout=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[2],  # the repository: ``tests`` is importable from there
    )
    try:
        assert proc.stdout.readline().strip() == "attack started", "the attacker did not start"
        time.sleep(1.0)  # let the connections pile up before measuring
        latencies, answers = [], []
        with httpx.Client(base_url=url, timeout=30) as c:
            before = c.get("/api/health").json()
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                t0 = time.perf_counter()
                r = c.post("/api/loop/retract", json={"reason": "under attack"}, headers={"X-AFM-Client": "victim"})
                latencies.append(time.perf_counter() - t0)
                answers.append((r.status_code, r.json()))
                time.sleep(max(0.0, 1 / rate_hz - latencies[-1]))
            after = c.get("/api/health").json()
        seen = json.loads(proc.stdout.read().strip().splitlines()[-1])  # the attacker ends after its seconds
        proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return {
        "latencies_s": latencies,
        "answers": answers,
        "deadline_misses": after["deadline_misses"] - before["deadline_misses"],
        "worst_lateness_s": after["worst_lateness_s"],
        "attacker": seen,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("url")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--bodies", type=int, default=4, help="connections posting large bodies (and as many chunked)")
    ap.add_argument("--body-mb", type=float, default=30.0)
    ap.add_argument("--ws", type=int, default=200, help="telemetry WebSocket clients")
    ap.add_argument("--slow", type=int, default=50, help="slowloris connections")
    args = ap.parse_args()
    print("attack started", flush=True)
    seen = asyncio.run(attack(args.url, args.seconds, args.bodies, args.body_mb, args.ws, args.slow))
    print(json.dumps(seen), flush=True)


if __name__ == "__main__":
    main()
