"""Drive the AFM service from a script with plain HTTP and WebSocket clients.

Start the service first (``afm serve``, simulated AFM), then::

    python examples/script_client.py [--url http://127.0.0.1:8000] [--token-file ~/.local/share/afm/operator-token]

It takes control, lands the tip while printing the telemetry and events,
records a force-distance sweep, downloads its CSV and retracts. Everything
is SI; only the printing converts to nm.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import struct
import time
from pathlib import Path

import httpx
import websockets

from afm_shared.paths import operator_token_file
from afm_shared.schemas import split_binary_frame


def token_of(path: Path | None) -> str:
    if os.environ.get("AFM_OPERATOR_TOKEN"):
        return os.environ["AFM_OPERATOR_TOKEN"]
    p = path or operator_token_file(os.environ)  # where the service keeps it
    return p.read_text().strip()


def newest(data: bytes) -> dict[str, float] | None:
    """The newest sample of a binary telemetry frame, by column name (None for an empty frame).

    A binary frame is a JSON header (which columns, how many samples) and then
    each column as little-endian float64: read the value you need, parse nothing else.
    """
    header, body = split_binary_frame(data)
    n = header.n
    if n == 0:
        return None
    return {c: struct.unpack_from("<d", body, 8 * (i * n + n - 1))[0] for i, c in enumerate(header.columns)}


async def watch(url: str, stop: asyncio.Event) -> None:
    """Print a line per second of telemetry (100 samples/s asked, binary frames) and every event."""
    stream = url.replace("http", "ws", 1) + "/ws/telemetry?rate_hz=100&encoding=binary"
    async with websockets.connect(stream, compression=None) as ws:
        last = 0.0
        while not stop.is_set():
            try:
                data = await asyncio.wait_for(ws.recv(), 0.5)
            except TimeoutError:
                continue
            if isinstance(data, bytes):  # samples
                s = newest(data)
                if s is not None and time.monotonic() - last > 1.0:
                    last = time.monotonic()
                    print(
                        f"  t={s['t_s']:8.3f} s  z={s['z_m'] * 1e9:7.1f} nm  "
                        f"df={s['delta_f_hz']:+.3f} Hz  U={s['u_v']:6.2f} V"
                    )
                continue
            msg = json.loads(data)  # hello, state, event, error: JSON text
            if msg["type"] == "event":
                print(f"  event {msg['kind']}: {msg['message']}")


def wait_mode(api: httpx.Client, modes: set[str], timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    while (st := api.get("/api/loop").json())["mode"] not in modes:
        if time.monotonic() > deadline:
            raise SystemExit(f"the loop is still {st['mode']} after {timeout_s} s")
        time.sleep(0.2)
    return st


async def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--token-file", type=Path)
    args = ap.parse_args()
    headers = {"Authorization": f"Bearer {token_of(args.token_file)}", "X-AFM-Client": "example-script"}
    stop = asyncio.Event()
    watcher = asyncio.create_task(watch(args.url, stop))
    with httpx.Client(base_url=args.url, headers=headers, timeout=30) as api:
        print("health:", api.get("/api/health").json()["status"])
        lease = api.post("/api/lease")
        lease.raise_for_status()
        api.headers["X-AFM-Lease"] = lease.json()["lease_id"]  # binds the next commands to this lease
        print("landing ...")
        api.post("/api/loop/land", json={"protocol": "protocol-iii"}).raise_for_status()
        st = await asyncio.to_thread(wait_mode, api, {"in_contact_region", "fault"}, 120)
        print(f"mode {st['mode']}, detection at z = {st['detection_z_m'] * 1e9:.0f} nm")
        r = api.post("/api/sweeps", json={"omega_rad_s": 5.0, "amplitude_m": 150e-9, "cycles": 2})
        r.raise_for_status()
        sweep_id = r.json()["sweep_id"]
        while api.get(f"/api/sweeps/{sweep_id}").json()["state"] == "running":
            await asyncio.sleep(0.5)
        csv = api.get(f"/api/sweeps/{sweep_id}.csv").text
        Path(f"{sweep_id}.csv").write_text(csv)
        print(f"sweep {sweep_id}: {csv.count(chr(10))} lines written to {sweep_id}.csv")
        api.post("/api/loop/retract", json={"reason": "example done"}).raise_for_status()
        await asyncio.to_thread(wait_mode, api, {"retracted"}, 30)
        api.delete("/api/lease")
        print("retracted")
    stop.set()
    await watcher


if __name__ == "__main__":
    asyncio.run(main())
