"""The UI process killed (SIGKILL) and started again while the tip is regulated.

The UI is only a window on the instrument: losing it must not touch the loop
(no retract, no lost lease, the loop's time running on), and the page left
open in the browser must find the new UI process by itself and show the
instrument as it is, with working controls.
"""

from __future__ import annotations

import itertools
import os
import signal
import time

import pytest
from playwright.sync_api import expect

from tests.processes import alive, children

from .conftest import Stack, start_ui
from .operator_page import OperatorPage

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("e2e")]


def ui_server_pid(launcher_pid: int) -> int:
    """The ``python -m afm_ui`` process ``afm ui`` (a launcher) started: the one serving the page."""
    found = [pid for pid, cmd in children(launcher_pid) if "-m afm_ui" in cmd]
    assert len(found) == 1, children(launcher_pid)
    return found[0]


def test_the_ui_killed_and_restarted_while_the_tip_is_regulated(safe_stack: Stack, browser, request):
    stack = safe_stack
    ui = OperatorPage.open(browser, stack.ui_url)

    # landing through the API: faster than through the page. One client for the whole test: it keeps the
    # lease id the backend granted (X-AFM-Lease), without which the lease cannot be renewed or released
    api = stack.api("e2e-operator")
    request.addfinalizer(api.close)
    assert api.post("/api/lease").status_code == 200
    r = api.post("/api/loop/land")
    assert r.status_code == 202, r.text
    stack.wait_mode("in_contact_region", timeout_s=180)
    r = api.post("/api/loop/selector", json={"position": "force"})
    assert r.status_code == 200, r.text
    ui.expect_mode("force_control")
    # mark the element the page shows now: after the reconnect the UI process builds the panel anew
    ui.hook("loop-mode").evaluate("el => el.setAttribute('data-before-kill', '1')")

    # a crash of the UI process (SIGKILL, not a clean stop): the ``python -m afm_ui`` child that serves the
    # page, whose end the ``afm ui`` launcher reports as its own
    ui_pid = ui_server_pid(stack.ui.proc.pid)
    os.kill(ui_pid, signal.SIGKILL)
    assert stack.ui.proc.wait(10) != 0
    assert not alive(ui_pid)
    seen = []
    end = time.monotonic() + 3.0
    while time.monotonic() < end:  # the loop does not notice: still regulated, its time running, control kept
        seen.append(stack.loop())
        time.sleep(0.2)
    assert {s["mode"] for s in seen} == {"force_control"}, [s["mode"] for s in seen]
    assert all(b["time_s"] > a["time_s"] for a, b in itertools.pairwise(seen))
    assert {s["lease_holder"] for s in seen} == {"e2e-operator"}
    assert seen[-1]["online_controller"] == "force" and seen[-1]["last_fault"] is None

    # the page, cut off, still shows the element marked before the kill (nothing can replace it now)
    expect(ui.page.locator("[data-testid=loop-mode][data-before-kill]")).to_have_count(1)

    stack.restart_ui()  # same port: the address the open page keeps retrying
    # the page reconnects by itself (no reload; viser's socket lives in a web worker, out of Playwright's
    # sight): the new process rebuilds the panel (the element marked before the kill is gone) with the live state
    fresh = ui.page.locator("[data-testid=loop-mode]:not([data-before-kill])")
    expect(fresh).to_have_attribute("data-mode", "force_control", timeout=60_000)
    ui.expect_linked()
    expect(ui.hook("controller")).to_have_attribute("data-controller", "force")

    # it follows the backend live (the lease lapses 30 s after the last command: renewed here), and its
    # controls work: take control from the page and move the selector back to controller 2
    assert api.post("/api/lease").status_code == 200
    expect(ui.hook("lease")).to_have_attribute("data-holder", "e2e-operator")
    assert api.delete("/api/lease").status_code == 200
    ui.log_in(stack.token)  # a new UI process: the tab is a viewer again until it logs in
    ui.take_control()
    ui.choose("Selector", "Controller 2")
    ui.expect_mode("in_contact_region")
    assert stack.loop()["mode"] == "in_contact_region"


def test_a_killed_ui_launcher_takes_its_ui_process_along(safe_stack: Stack):
    launcher, url = start_ui(safe_stack.backend_url, safe_stack.data_dir / "operator-token")
    child = ui_server_pid(launcher.proc.pid)
    try:
        launcher.proc.kill()
        launcher.proc.wait(10)
        # it ends within about a second (its telemetry stream's close waits 1 s at most for the backend); the window
        # is wide for a loaded machine: the point is that the orphan stops serving, not how fast
        deadline = time.monotonic() + 30
        while alive(child) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not alive(child), f"the UI process {child} still serves {url} after its launcher was killed"
    finally:
        if alive(child):  # the orphan this test made: ended by its pid
            os.kill(child, signal.SIGKILL)
