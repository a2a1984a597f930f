"""Issue 10, points 1-3 (backend): what a hostile or careless client can no longer do to the service.

Each test reproduces one finding against a real ``afm serve`` (a separate
process, simulated AFM) and asserts the new behaviour:

1. an unauthenticated 20-30 MB body delayed the retract by seconds: bodies
   are now refused from their headers (413) or while they stream, and a
   control route checks the token before reading a byte;
2. the retract was refused (422) for a client name with a slash, a
   non-ASCII name, a long name or reason, ``reason: null`` or an extra field:
   it now executes for any request to its URL;
3. any ``Host`` was answered (DNS rebinding), and the lease was bound to
   the public client name: both are closed.

The retract latency under a body flood and 200 WebSocket clients is
measured and printed, not asserted (a figure of the machine it ran on;
``make bench`` reports it): what is asserted is that every retract was
answered, executed and recorded.
"""

from __future__ import annotations

import json
import socket
import time
from urllib.parse import urlsplit

import httpx
import numpy as np
import pytest
import websockets
from websockets.sync.client import connect as ws_connect

from tests.security.attack import retract_latency_under_attack
from tests.service.conftest import serve_cli, wait_loop

pytestmark = pytest.mark.xdist_group("hostile")


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    with serve_cli(tmp_path_factory.mktemp("hostile")) as svc:
        yield svc


@pytest.fixture(autouse=True)
def release_leases(service):
    """Give control back after each test (every lease this suite took is in ``service.lease_ids``)."""
    yield
    for name in list(service.lease_ids):
        with service.client(name) as c:
            c.delete("/api/lease")


def _raw(url: str, head: str, body: bytes = b"", timeout_s: float = 20.0) -> tuple[int, bytes]:
    """Send a request head (and the start of a body) on a raw socket; the status and what came back.

    The socket is not closed for writing: a server that waited for the rest
    of the announced body would never answer, and the test would fail on
    the timeout rather than pass by luck.
    """
    parts = urlsplit(url)
    with socket.create_connection((parts.hostname, parts.port), timeout=timeout_s) as s:
        s.sendall(head.replace("\n", "\r\n").encode() + b"\r\n" + body)
        data = b""
        while b"\r\n\r\n" not in data:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
        head_end = data.find(b"\r\n\r\n")
        length = next(
            (
                int(line.split(b":")[1])
                for line in data[:head_end].split(b"\r\n")
                if line.lower().startswith(b"content-length")
            ),
            0,
        )
        while len(data) < head_end + 4 + length:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    return int(data.split(b" ")[1]), data[head_end + 4 :]


def _host(url: str) -> str:
    return urlsplit(url).netloc


def wait_mode(client: httpx.Client, modes: set[str], timeout_s: float = 60.0) -> dict:
    return wait_loop(client, lambda st: st["mode"] in modes, timeout_s)


# --- 1. bounded before parsing ------------------------------------------------------------------------


def test_a_large_body_is_refused_from_its_headers_before_a_byte_is_read(service):
    head = f"POST /api/loop/land HTTP/1.1\nHost: {_host(service.url)}\nContent-Type: application/json\n"
    status, body = _raw(service.url, head + "Content-Length: 30000000\n")  # announced, never sent
    assert status == 413
    assert "larger than this route's limit of 16384 bytes" in json.loads(body)["detail"]


def test_a_streamed_body_without_a_length_is_refused_once_it_passes_the_limit(service):
    # 17 KiB of a chunked body, then nothing more (not even its last chunk): only a server that counts the
    # body as it streams answers; one that waited for the end would never answer (the test fails on its timeout)
    head = (
        f"POST /api/loop/land HTTP/1.1\nHost: {_host(service.url)}\nContent-Type: application/json\n"
        f"Authorization: Bearer {service.token}\nX-AFM-Client: streamer\nTransfer-Encoding: chunked\n"
    )
    status, body = _raw(service.url, head, b"%x\r\n%s\r\n" % (1024, b" " * 1024) * 17)
    assert status == 413
    assert "larger than this route's limit of 16384 bytes" in json.loads(body)["detail"]


def test_a_control_route_checks_the_token_before_reading_the_body(service):
    # a body of 10 kB is announced (under the limit) but never sent: only a check before the body can answer
    head = (
        f"POST /api/loop/land HTTP/1.1\nHost: {_host(service.url)}\nContent-Type: application/json\n"
        "Authorization: Bearer not-the-operator-token\nContent-Length: 10000\n"
    )
    status, body = _raw(service.url, head)
    assert status == 401 and json.loads(body)["detail"] == "invalid operator token"
    # and a stranger's invalid JSON is a 401 too, never a 422 that says it was parsed
    r = httpx.post(
        f"{service.url}/api/loop/selector", content=b"{not json", headers={"Content-Type": "application/json"}
    )
    assert r.status_code == 401


# --- 2. the retract path is sacred --------------------------------------------------------------------

COSMETIC = {
    "client name with a slash": (
        {"X-AFM-Client": "lab-pc/alice"},
        {"reason": "operator"},
        "sanitised to 'lab-pc_alice'",
    ),
    # quoted as sent (UTF-8), not as the server's Latin-1 decoding of its bytes ('JosÃ©'), one '_' a character
    "non-ASCII client name": ({"X-AFM-Client": "José".encode()}, None, "X-AFM-Client 'José' sanitised to 'Jos_'"),
    "client name over 64 characters": ({"X-AFM-Client": "a" * 80}, None, "sanitised"),
    "reason over 200 characters": ({}, {"reason": "r" * 300}, "cut to 200"),
    "reason null": ({}, {"reason": None}, "'reason' is not a string"),
    "extra field": ({}, {"reason": "x", "force": True}, "unknown field(s) ignored: 'force'"),
    "body not JSON": ({"Content-Type": "application/json"}, b"\xff\xfe retract!", "is not JSON"),
    "a JSON array": ({}, [1, 2, 3], "not an object"),
}


@pytest.mark.parametrize(("headers", "body", "warning"), COSMETIC.values(), ids=COSMETIC.keys())
def test_the_retract_executes_whatever_the_request_carries(service, headers, body, warning):
    with service.client("lander") as op:
        wait_mode(op, {"retracted", "fault"})
        assert op.post("/api/loop/land", json={"protocol": "protocol-ii"}).status_code == 202
        wait_mode(op, {"approaching", "in_contact_region"}, 30)
        kwargs = {"content": body} if isinstance(body, bytes) else {} if body is None else {"json": body}
        r = httpx.post(f"{service.url}/api/loop/retract", headers=headers, timeout=30, **kwargs)
        assert r.status_code == 200, r.text
        out = r.json()
        assert out["accepted"] and out["delivered"] and out["audit"] in ("written", "pending")
        assert any(warning in w for w in out["warnings"]), out["warnings"]
        assert wait_mode(op, {"retracting", "retracted"}, 10)["mode"] in ("retracting", "retracted")
        wait_mode(op, {"retracted"})
        deadline = time.monotonic() + 30  # a "pending" record reaches the disk after the answer
        while not any(
            e["origin"] == out["origin"] and warning in " ".join(e["detail"]["warnings"])
            for e in op.get("/api/events", params={"kind": "retract", "limit": 5}).json()["events"]
        ):
            assert time.monotonic() < deadline, "the retract's audit record is missing"
            time.sleep(0.05)


def test_the_retract_answers_a_30_mb_body_without_reading_it(service):
    head = (
        f"POST /api/loop/retract HTTP/1.1\nHost: {_host(service.url)}\nContent-Type: application/json\n"
        "Content-Length: 30000000\n"
    )
    status, body = _raw(service.url, head, b'{"reason": "' + b"x" * 8000)  # the rest never comes
    out = json.loads(body)
    assert status == 200 and out["accepted"] and out["delivered"]
    assert any("larger than 4096: not read" in w for w in out["warnings"])


def test_the_retract_answers_any_host_and_origin(service):
    r = httpx.post(
        f"{service.url}/api/loop/retract",
        headers={"Host": "evil.example", "Origin": "http://evil.example"},
    )
    assert r.status_code == 200 and r.json()["delivered"]


# --- 3. host names and the lease ----------------------------------------------------------------------


@pytest.mark.parametrize("path", ["/api/health", "/api/loop", "/api/events", "/openapi.json"])
def test_a_request_under_an_unknown_host_name_is_refused(service, path):
    r = httpx.get(f"{service.url}{path}", headers={"Host": "rebound.evil.example:8000"})
    assert r.status_code == 400 and "unknown Host" in r.json()["detail"]
    assert httpx.get(f"{service.url}{path}", headers={"Host": "localhost"}).status_code == 200


def test_a_websocket_under_an_unknown_host_name_is_refused(service):
    url = service.url.replace("http://", "ws://") + "/ws/telemetry?rate_hz=10"
    with pytest.raises(websockets.InvalidStatus) as refused:
        ws_connect(url, additional_headers={"Host": "rebound.evil.example"}, open_timeout=20).close()
    assert refused.value.response.status_code == 403
    with ws_connect(url, open_timeout=20) as ws:  # the real name is served
        assert json.loads(ws.recv(timeout=20))["type"] == "hello"


def test_the_lease_is_bound_to_a_secret_not_to_the_public_name(service):
    with service.client("alice-bench") as alice:
        r = alice.post("/api/lease")
        assert r.status_code == 200
        lease_id = r.json()["lease_id"]
        assert r.headers["X-AFM-Lease"] == lease_id
        public = httpx.get(f"{service.url}/api/lease").json()
        assert public["holder"] == "alice-bench" and lease_id not in json.dumps(public)
        # mallory has the token too, and reads the holder's name from GET /api/lease
        headers = {"Authorization": f"Bearer {service.token}", "X-AFM-Client": public["holder"]}
        with httpx.Client(base_url=service.url, headers=headers, timeout=30) as mallory:
            for method, path, body in [
                ("POST", "/api/loop/land", {}),
                ("POST", "/api/lease", None),
                ("DELETE", "/api/lease", None),
            ]:
                r = mallory.request(method, path, json=body)
                assert r.status_code == 409 and "does not carry that lease's id" in r.json()["detail"], r.text
                assert "X-AFM-Lease" not in r.headers
        assert alice.post("/api/lease").json()["holder"] == "alice-bench"  # alice still holds it
        assert alice.delete("/api/lease").status_code == 200


def test_a_failed_control_request_still_gives_its_client_the_lease_id(service):
    with service.client("careless") as c:
        r = c.delete("/api/jobs/no-such-job")  # takes the lease, then 404
        assert r.status_code == 404 and r.headers.get("X-AFM-Lease")
        assert c.delete("/api/lease").status_code == 200  # so it can give control back


def all_events(client: httpx.Client, kind: str) -> list[dict]:
    """Every event of ``kind`` in the audit log, page by page (the loop logs its own retracts too)."""
    events, before = [], None
    while True:
        params = {"kind": kind, "limit": 1000} | ({"before_id": before} if before else {})
        page = client.get("/api/events", params=params).json()
        events += page["events"]
        if (before := page["next_before_id"]) is None:
            return events


# --- the retract under attack --------------------------------------------------------------------------


def test_the_retract_answers_under_a_body_flood_and_200_websocket_clients(service):
    with service.client("lander") as op:
        wait_mode(op, {"retracted", "fault"})
    res = retract_latency_under_attack(service.url, 8.0, bodies=4, body_mb=30, ws=200, slow=50)
    lat_ms = np.array(res["latencies_s"]) * 1e3
    print(
        f"\nretract under attack (4+4 x 30 MB bodies, 200 WebSocket clients, 50 slow readers): {len(lat_ms)} retracts, "
        f"p50 {np.percentile(lat_ms, 50):.1f} ms, p99 {np.percentile(lat_ms, 99):.1f} ms, max {lat_ms.max():.1f} ms; "
        f"loop deadline misses {res['deadline_misses']}; attacker saw {res['attacker']}"
    )
    assert len(lat_ms) > 0
    for status, out in res["answers"]:
        assert status == 200 and out["accepted"], out
        # taken by the loop; a loop stalled by the load past RETRACT_CONFIRM_S says so (it still runs the command)
        assert out["delivered"] or any("did not confirm" in w for w in out["warnings"]), out
        assert out["audit"] in ("written", "pending"), out
    a = res["attacker"]
    assert a.get("ws_served", 0) > 0 and a.get("/api/loop/retract 200", 0) > 0  # the attack did run
    assert not any(k.endswith((" 500", " 200")) and "land" in k for k in a), a  # no big body got through
    with httpx.Client(base_url=service.url) as c:
        assert c.get("/api/health").json()["status"] == "ok"  # the loop runs on
        deadline = time.monotonic() + 30  # "pending" records reach the disk after their answer
        while True:
            logged = sum(e["origin"].startswith("victim@") for e in all_events(c, "retract"))
            if logged == len(lat_ms) or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        assert logged == len(lat_ms)  # every acknowledged retract is in the audit log


def test_clients_that_read_nothing_give_their_places_back_once_dropped(tmp_path):
    """Two sockets that upgrade and never read, the client cap at two: once dropped (a frame waited 2 s for each),
    their close frames wait no longer than that either. Before, the close waited on the sockets forever and held
    their places: sixteen such sockets kept every other client, the UI's included, out."""
    from tests.service.conftest import serve_in_thread

    with serve_in_thread(tmp_path / "data", live_loop=True, max_telemetry_clients=2) as svc:
        url = urlsplit(svc.url)
        stalled = []
        for _ in range(2):
            s = socket.socket()
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # full after a few frames
            s.connect((url.hostname, url.port))
            s.sendall(
                f"GET /ws/telemetry?rate_hz=50000 HTTP/1.1\r\nHost: {url.netloc}\r\nUpgrade: websocket\r\n"
                "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                "Sec-WebSocket-Version: 13\r\n\r\n".encode()
            )
            stalled.append(s)
        try:
            ws_url = svc.url.replace("http", "ws", 1) + "/ws/telemetry?rate_hz=10"
            deadline = time.monotonic() + 90
            while True:
                try:
                    with ws_connect(ws_url, open_timeout=10) as ws:
                        assert json.loads(ws.recv(timeout=10))["type"] == "hello"
                        break
                except websockets.InvalidStatus as exc:
                    assert exc.response.status_code == 503
                assert time.monotonic() < deadline, "the stalled sockets still hold the client cap after 90 s"
                time.sleep(0.5)
        finally:
            for s in stalled:
                s.close()


def test_pages_of_events_are_built_one_at_a_time_whatever_the_readers(tmp_path):
    """Anyone may read the audit log, 1000 events (230 KB) a page: ten clients reading it in a loop took the retract
    from 5 ms to 77-95 ms (median), each page built on a thread of its own. On the service's one reads thread they
    take one thread's share of the GIL; every page is still answered in full."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from tests.service.conftest import serve_in_thread

    with serve_in_thread(tmp_path / "data", live_loop=False) as svc:
        events = svc.app.state.store.events
        for i in range(300):
            events.log("test", f"event {i}", origin="tests")
        real_page, inside, most = events.page, [0], [0]
        lock = threading.Lock()

        def watched(*args, **kwargs):  # the store's own query, counted while it runs
            with lock:
                inside[0] += 1
                most[0] = max(most[0], inside[0])
            try:
                time.sleep(0.05)  # long enough for the others to be asked meanwhile
                return real_page(*args, **kwargs)
            finally:
                with lock:
                    inside[0] -= 1

        events.page = watched
        with ThreadPoolExecutor(8) as pool:
            pages = list(pool.map(lambda _: httpx.get(f"{svc.url}/api/events?limit=1000", timeout=60), range(8)))
        assert [r.status_code for r in pages] == [200] * 8
        assert all(len(r.json()["events"]) >= 300 for r in pages)
        assert most[0] == 1, f"{most[0]} pages were built at once"
