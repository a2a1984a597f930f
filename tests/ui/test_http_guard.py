"""The UI's front door: Host allow-list, Origin check, frame protection, one-time login links.

Against a real viser server (the guard is installed around its construction),
through plain HTTP and WebSocket clients.
"""

from __future__ import annotations

import contextlib

import httpx
import pytest
import viser
import websockets
from websockets.asyncio.client import connect

from afm_ui.app import UIConfig, make_guard, start_viser
from afm_ui.http_guard import Guard, LoginLinks, default_allowed_hosts
from tests.aio import run_in_own_loop

from ..e2e.conftest import free_port

SUBPROTOCOL = f"viser-v{viser.__version__}"


@pytest.fixture(scope="module")
def served():
    port = free_port()
    config = UIConfig(port=port, token="t" * 32, login_links=True, allowed_hosts=("afm.lab",))
    guard = make_guard(config)
    server = start_viser(config, guard)
    try:
        yield f"http://127.0.0.1:{port}", port, guard
    finally:
        server.stop()


def test_the_page_is_served_with_frame_protection(served):
    url, _, _ = served
    r = httpx.get(url + "/", timeout=10)
    assert r.status_code == 200 and "<html" in r.text.lower()
    assert r.headers["X-Frame-Options"] == "DENY"
    assert r.headers["Content-Security-Policy"] == "frame-ancestors 'none'"


@pytest.mark.parametrize("host", ["evil.example", "evil.example:{port}", "127.0.0.1:1", "localhost.evil:{port}"])
def test_an_unknown_host_is_refused(served, host):
    url, port, _ = served
    r = httpx.get(url + "/", headers={"Host": host.format(port=port)}, timeout=10)
    assert r.status_code == 421
    assert r.headers["X-Frame-Options"] == "DENY"


@pytest.mark.parametrize("host", ["localhost:{port}", "127.0.0.1:{port}", "afm.lab:{port}", "LOCALHOST.:{port}"])
def test_the_uis_own_names_are_served(served, host):
    url, port, _ = served
    assert httpx.get(url + "/", headers={"Host": host.format(port=port)}, timeout=10).status_code == 200


def _ws(url: str, origin: str | None):
    async def go():
        headers = {"Origin": origin} if origin is not None else {}
        async with connect(
            url.replace("http://", "ws://"),
            subprotocols=[SUBPROTOCOL],
            additional_headers=headers,
            origin=None,
            open_timeout=10,
        ) as ws:
            return ws.subprotocol

    return run_in_own_loop(go())


@pytest.mark.parametrize("origin", ["http://evil.example", "http://127.0.0.1:1", "null", None])
def test_a_websocket_from_another_origin_is_refused(served, origin):
    url, _, _ = served
    with pytest.raises(websockets.InvalidStatus) as info:
        _ws(url, origin)
    assert info.value.response.status_code == 403


def test_a_websocket_from_the_uis_own_page_is_accepted(served):
    url, port, _ = served
    assert _ws(url, f"http://localhost:{port}") == SUBPROTOCOL


def test_a_login_link_sets_a_one_time_binding_once(served):
    url, _, guard = served
    nonce = guard.links.issue()
    first = httpx.get(f"{url}/?login={nonce}", timeout=10)
    assert first.status_code == 303 and first.headers["Location"] == "/"
    cookie = first.headers["Set-Cookie"]
    assert cookie.startswith(guard.cookie + "=") and "HttpOnly" in cookie and "SameSite=Strict" in cookie
    binding = cookie.split(";")[0].split("=", 1)[1]
    assert binding != "used" and nonce not in cookie
    again = httpx.get(f"{url}/?login={nonce}", timeout=10)
    assert again.headers["Set-Cookie"].startswith(guard.cookie + "=used;")
    assert guard.links.claim(binding) and not guard.links.claim(binding)  # the first tab only


def test_links_expire_and_are_single_use():
    now = [0.0]
    links = LoginLinks(nonce_ttl_s=10, binding_ttl_s=5, clock=lambda: now[0])
    old, fresh = links.issue(), links.issue()
    now[0] = 11
    assert links.redeem(old) is None
    assert links.redeem("made-up") is None
    fresh2 = links.issue()
    binding = links.redeem(fresh2)
    assert binding is not None and links.redeem(fresh2) is None
    now[0] = 17
    assert not links.claim(binding)  # not claimed in time
    assert links.redeem(fresh) is None


def test_the_default_hosts_follow_the_listening_address():
    local = default_allowed_hosts("127.0.0.1", 8080)
    assert {("localhost", 8080), ("127.0.0.1", 8080), ("[::1]", 8080)} <= local
    assert ("localhost", 8081) not in local
    lan = default_allowed_hosts("192.168.1.5", 8080, ["proxy.lab:443"])
    assert ("192.168.1.5", 8080) in lan and ("proxy.lab", 443) in lan
    guard = Guard(lan, 8080)
    assert guard.host_ok("192.168.1.5:8080") and not guard.host_ok("192.168.1.5:80") and not guard.host_ok(None)
    assert guard.origin_ok("https://proxy.lab") and not guard.origin_ok("http://proxy.lab")
    assert guard.origin_ok("http://[::1]:8080")


def test_an_unhooked_viser_is_refused(monkeypatch):
    """If viser stopped calling websockets' serve as today, the UI must not run unguarded."""
    import afm_ui.app as app

    monkeypatch.setattr(app, "guarded_serve", lambda guard: contextlib.nullcontext())
    with pytest.raises(app.UIError, match="did not take the UI's request checks"):
        start_viser(UIConfig(port=free_port()))
