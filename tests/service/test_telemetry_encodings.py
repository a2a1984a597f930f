"""``/ws/telemetry`` in its two encodings against the real ``afm serve`` (uvicorn, the simulated loop running)."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest
import websockets

from afm_shared.schemas import TelemetryFrame, TelemetryHello, split_binary_frame
from afm_shared.schemas.loop import TELEMETRY_COLUMNS
from tests.aio import run_in_own_loop
from tests.service.conftest import serve_cli

pytestmark = pytest.mark.slow

#: samples both clients must have in common (2 s of telemetry at the rate asked)
WANTED = 2000


async def _collect(url: str, firsts: dict[str, int], clients: int) -> tuple[dict, dict[int, list[float]], list]:
    """The hello, every sample by its loop index, and the non-sample messages of one client.

    It reads until it holds ``WANTED`` samples from the point where the last of
    the ``clients`` (their first samples in ``firsts``) started: however late
    one connects on a loaded machine, they end up with that many in common.
    """
    samples: dict[int, list[float]] = {}
    other = []

    def enough() -> bool:
        if len(firsts) < clients:
            return False
        start = max(firsts.values())
        return sum(i >= start for i in samples) >= WANTED

    async with websockets.connect(url, compression=None, max_size=2**24) as ws:
        hello = json.loads(await ws.recv())
        while not enough():
            data = await asyncio.wait_for(ws.recv(), 30)
            if isinstance(data, bytes):
                header, body = split_binary_frame(data)
                cols = np.frombuffer(body, dtype="<f8").reshape(len(header.columns), header.n)
                order = [header.columns.index(c) for c in TELEMETRY_COLUMNS]
                dec = round(header.dt_s * hello["loop_rate_hz"])
                for k in range(header.n):
                    samples[header.first_sample + dec * k] = cols[order, k].tolist()
            elif (msg := json.loads(data))["type"] == "samples":
                f = TelemetryFrame.model_validate(msg)
                dec = round(f.dt_s * hello["loop_rate_hz"])
                for k in range(len(f.t_s)):
                    samples[f.first_sample + dec * k] = [float(getattr(f, c)[k]) for c in TELEMETRY_COLUMNS]
            else:
                other.append(msg)
            if samples:
                firsts.setdefault(url, min(samples))
    return hello, samples, other


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    with serve_cli(tmp_path_factory.mktemp("telemetry")) as svc:
        yield svc


def test_json_and_binary_clients_read_the_same_samples_from_the_live_loop(service):
    base = service.url.replace("http", "ws", 1) + "/ws/telemetry?rate_hz=1000"

    async def both():
        firsts: dict[str, int] = {}
        return await asyncio.gather(_collect(base, firsts, 2), _collect(base + "&encoding=binary", firsts, 2))

    (hello_t, text, other_t), (hello_b, binary, other_b) = run_in_own_loop(both())
    assert TelemetryHello.model_validate(hello_t).encoding == "json"
    assert TelemetryHello.model_validate(hello_b).encoding == "binary"
    common = sorted(set(text) & set(binary))
    assert len(common) > WANTED // 2  # they ran side by side
    assert all(text[i] == binary[i] for i in common)  # every column, bit for bit
    t = np.array([binary[i][0] for i in common])
    assert np.all(np.diff(t) > 0)  # the loop's clock, in order, as the samples' indices
    # the state comes as JSON text to both
    assert "state" in {m["type"] for m in other_t} and "state" in {m["type"] for m in other_b}


@pytest.mark.parametrize(
    ("query", "detail"),
    [
        ("rate_hz=1000&encoding=xml", "encoding must be one of json, binary, got 'xml'"),
        # a bare 403 with an empty body before: the query's own validation, which a WebSocket route cannot explain
        ("rate_hz=abc", "rate_hz must be a number of samples per second from 0.001 to 50000, got 'abc'"),
        ("rate_hz=0", "rate_hz must be a number of samples per second from 0.001 to 50000, got '0'"),
        ("rate_hz=nan", "rate_hz must be a number of samples per second from 0.001 to 50000, got 'nan'"),
        ("rate_hz=50001", "rate_hz must be a number of samples per second from 0.001 to 50000, got '50001'"),
        ("rate_hz=1e-300", "rate_hz must be a number of samples per second from 0.001 to 50000, got '1e-300'"),
    ],
)
def test_a_bad_query_is_refused_before_the_upgrade_naming_the_problem(service, query, detail):
    url = service.url.replace("http", "ws", 1) + "/ws/telemetry?" + query

    async def attempt():
        try:
            async with websockets.connect(url, compression=None) as ws:
                return await ws.recv()
        except websockets.InvalidStatus as exc:
            return exc

    refused = run_in_own_loop(attempt())
    assert isinstance(refused, websockets.InvalidStatus), refused
    assert refused.response.status_code == 422
    assert json.loads(refused.response.body) == {"detail": detail}
