"""Whoever reaches the UI is a viewer; operating needs the operator token (typed, or a one-time link).

Real processes (``afm serve``, ``afm ui``, ``afm dashboard``) and Debian's
Chromium; the backend's own API confirms what the instrument did. The
front-door checks (Host, Origin, frame protection) are asked of the real
UI process with plain HTTP and WebSocket clients, as an attacker would.
"""

from __future__ import annotations

import httpx
import pytest
import websockets
from playwright.sync_api import expect
from websockets.sync.client import connect

from .conftest import BIN, Proc, Stack, clean_env, free_port
from .operator_page import OperatorPage, wait_until

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("e2e")]
UI_MS = 30_000  # the page follows the backend within a second; a loaded 2-core machine may take longer


def _delta_f_window(ui: OperatorPage) -> tuple | None:
    """The Delta-f samples the chart draws now (the simulated PLL is noisy: each window differs)."""
    chart = ui.uplot("Delta-f")
    return tuple(chart["data"][1]) if chart is not None and len(chart["data"][1]) > 10 else None


def test_a_fresh_tab_watches_and_operates_only_after_logging_in(safe_stack: Stack, browser):
    ui = OperatorPage.open(browser, safe_stack.ui_url)
    ui.expect_logged_in(False)
    # it watches: the live plots follow the loop, the status follows the lease
    first = wait_until("a Delta-f window plotted", lambda: _delta_f_window(ui))
    wait_until("the Delta-f plot moves on", lambda: _delta_f_window(ui) not in (None, first))
    with safe_stack.api() as api:
        assert api.post("/api/lease").status_code == 200
        expect(ui.hook("lease")).to_have_attribute("data-holder", "e2e-harness", timeout=UI_MS)
        assert api.delete("/api/lease").status_code == 200
    expect(ui.hook("lease")).to_have_attribute("data-holder", "", timeout=UI_MS)
    # it cannot operate: every control is off, and the backend's lease stays free
    for name in ("Take control", "Land tip", "Apply setpoint"):
        expect(ui.button(name)).to_be_disabled()
    expect(ui.field("Selector")).to_be_disabled()
    ui.show("Sweeps")
    expect(ui.button("Start sweep")).to_be_disabled()
    ui.show("Designs")
    expect(ui.button("Synthesise paper preset")).to_be_disabled()
    ui.show("Live")
    assert httpx.get(f"{safe_stack.backend_url}/api/lease", timeout=10).json()["holder"] is None
    assert safe_stack.loop()["mode"] == "retracted"
    # Retract is nobody's privilege
    ui.click("Retract")
    ui.expect_notification("Retract sent")

    # a wrong token: said so, the field emptied, nothing enabled
    box = ui.text_field("Operator token")
    box.fill("not-the-operator-token-0123456789")
    ui.page.wait_for_timeout(400)  # the typed value reaches the UI before the click (viser's 50 ms sender)
    ui.click("Log in")
    expect(ui.page.get_by_text("the backend refused this operator token", exact=False).first).to_be_visible(
        timeout=UI_MS
    )
    expect(box).to_have_value("")
    ui.expect_logged_in(False)
    expect(ui.button("Take control")).to_be_disabled()

    # the right token: this tab may take control; the token is nowhere in the page
    ui.log_in(safe_stack.token)
    assert safe_stack.token not in ui.page.content()
    ui.take_control()
    lease = httpx.get(f"{safe_stack.backend_url}/api/lease", timeout=10).json()
    assert lease["holder"] == ui.tab_name
    expect(ui.button("Land tip")).to_be_enabled()

    # another tab of the same browser is a viewer still
    other = OperatorPage.open(browser, safe_stack.ui_url, new_tab=True)
    other.expect_logged_in(False)
    expect(other.button("Take control")).to_be_disabled()
    other.page.close()  # two live pages in one headless browser share its renderer's time: one at a time from here

    # logging out releases control and turns the controls off
    ui.click("Log out")
    ui.expect_logged_in(False)
    expect(ui.hook("lease")).to_have_attribute("data-holder", "", timeout=UI_MS)
    expect(ui.button("Take control")).to_be_disabled()
    assert httpx.get(f"{safe_stack.backend_url}/api/lease", timeout=10).json()["holder"] is None


def _ws_origin(url: str, origin: str) -> None:
    import viser

    with connect(
        url.replace("http://", "ws://"),
        subprotocols=[f"viser-v{viser.__version__}"],
        additional_headers={"Origin": origin},
        open_timeout=10,
    ):
        pass


def test_a_websocket_from_another_origin_is_refused(stack: Stack):
    with pytest.raises(websockets.InvalidStatus) as info:
        _ws_origin(stack.ui_url, "http://evil.example")
    assert info.value.response.status_code == 403
    _ws_origin(stack.ui_url, stack.ui_url)  # the UI's own page is let in


def test_an_unknown_host_is_refused(stack: Stack):
    port = stack.ui_url.rsplit(":", 1)[1]
    r = httpx.get(stack.ui_url + "/", headers={"Host": f"evil.example:{port}"}, timeout=10)
    assert r.status_code == 421
    assert httpx.get(stack.ui_url + "/", headers={"Host": f"localhost:{port}"}, timeout=10).status_code == 200


def test_the_page_cannot_be_framed(stack: Stack):
    r = httpx.get(stack.ui_url + "/", timeout=10)
    assert r.status_code == 200
    assert r.headers["X-Frame-Options"] == "DENY"
    assert "frame-ancestors 'none'" in r.headers["Content-Security-Policy"]


@pytest.fixture
def dashboard(tmp_path):
    """``afm dashboard`` on free ports: its service, its UI and the one-time link it prints."""
    port, ui_port = free_port(), free_port()
    args = [str(BIN / "afm"), "dashboard", "--port", str(port), "--ui-port", str(ui_port), "--data", str(tmp_path)]
    proc = Proc("afm dashboard", args, clean_env())
    try:
        link = proc.wait_for_line(r"^\s+(http://127\.0\.0\.1:\d+/\?login=\S+)\s*$", 120)[1]
        yield proc, link, f"http://127.0.0.1:{port}"
    finally:
        with httpx.Client(timeout=10) as c:  # leave the tip retracted before stopping
            c.post(f"http://127.0.0.1:{port}/api/loop/retract", json={"reason": "e2e: end"})
        assert proc.stop() in (0, -15), proc.output()


def test_the_dashboards_one_time_link_logs_in_one_tab_once(dashboard, browser, other_browser):
    proc, link, backend_url = dashboard
    assert "Other tabs watch until they log in" in proc.output()
    assert proc.output().count(link) == 1, proc.output()  # the link once, in the banner
    health = httpx.get(f"{backend_url}/api/health", timeout=10).json()
    assert health["loop_process"] is True and health["target_address"].startswith("127.0.0.1:"), health
    first = OperatorPage.open(browser, link)
    first.expect_logged_in()  # the link alone, no token typed
    assert "login=" not in first.page.url  # the nonce left the address bar
    first.take_control()
    assert httpx.get(f"{backend_url}/api/lease", timeout=10).json()["holder"] == first.tab_name

    second = OperatorPage.open(other_browser, link)  # the same link again, from elsewhere: spent
    # said in the tab's login line, which stays (the notification closes by itself after 15 s)
    expect(second.hook("login")).to_contain_text("this login link was already used", timeout=UI_MS)
    second.expect_logged_in(False)
    expect(second.button("Take control")).to_be_disabled()
    first.expect_logged_in()  # the first tab is unaffected
