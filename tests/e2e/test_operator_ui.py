"""End to end: the real backend (simulated AFM), the real UI, Debian's Chromium.

Each test drives the page as an operator would and checks what the page
shows; the backend's own API confirms the instrument really did it.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
import time

import httpx
import pytest
from playwright.sync_api import expect

from tests.service.conftest import SIM_SPEED

from .conftest import ARTIFACTS, Stack
from .operator_page import OperatorPage, wait_until

# one browser stack for the whole suite (one xdist worker): two would each land a tip and run a Chromium
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("e2e")]


def test_the_page_shows_the_operator_controls(safe_stack: Stack, browser):
    ui = OperatorPage.open(browser, safe_stack.ui_url)  # a viewer: it sees every control
    expect(ui.button("Retract")).to_be_enabled()  # always, even before taking control
    for name in ("Take control", "Release control", "Land tip", "Apply setpoint"):
        expect(ui.button(name)).to_be_visible()
    expect(ui.button("Land tip")).to_be_disabled()  # nobody holds control yet
    expect(ui.field("Selector")).to_have_value("Controller 2")
    expect(ui.field("Setpoint (Hz)")).to_be_visible()
    ui.expect_mode("retracted")
    # what the loop runs on: never to be guessed (here the suite's simulated AFM, at its pace)
    expect(ui.hook("instrument")).to_have_attribute("data-kind", "sim")
    expect(ui.hook("instrument")).to_contain_text(f"Simulated AFM (in the service's process), {SIM_SPEED:g}x real time")
    expect(ui.hook("controller")).to_have_attribute("data-controller", "c1")
    expect(ui.hook("readout-z")).to_have_text("0.0 nm")
    expect(ui.hook("readout-df")).to_contain_text("Hz")
    for tab in ("Live", "Sweeps", "Designs"):
        expect(ui.page.get_by_role("tab", name=tab)).to_be_visible()
    # the live plots receive the telemetry window
    wait_until(
        "the position plot shows the window", lambda: len((ui.uplot("Position") or {"data": [[]]})["data"][0]) > 100
    )
    # the 3D view is off as the tab opens (drawn in software it starves the page's input), on when asked
    scene = ui.page.locator("canvas[data-engine]")
    expect(scene).to_be_hidden()
    ui.page.get_by_label("Show 3D view", exact=True).click()
    # asked for, it appears; a software-rendered page compiling the scene's shaders on a loaded machine may take
    # longer than the 5 s of expect's default before it redraws (measured once: > 5 s), so the wait is generous
    expect(scene).to_be_visible(timeout=60_000)


def land(ui: OperatorPage) -> None:
    """Take control and land (the loop may have run for minutes: the landing zeroes Delta-f first)."""
    ui.expect_linked()
    ui.land()


def test_land_tip_reaches_the_contact_region(safe_stack: Stack, browser):
    ui = OperatorPage.open(browser, safe_stack.ui_url, token=safe_stack.token)
    ui.take_control()
    expect(ui.button("Land tip")).to_be_enabled()
    ui.click("Land tip")
    expect(ui.hook("landing")).to_be_visible(timeout=30_000)  # the progress of the landing
    ui.expect_mode("in_contact_region", timeout_ms=180_000)
    landing = ui.hook("landing")
    expect(landing).to_contain_text("Landed")
    expect(landing).to_contain_text("force detected at z =")  # from the contact_detected event
    expect(landing).to_contain_text("contact threshold at z =")  # from the contact_threshold event
    expect(ui.hook("controller")).to_have_attribute("data-controller", "c2")
    st = safe_stack.loop()
    assert st["mode"] == "in_contact_region"
    # the landing's characterisation is on the Delta-f(z) chart, both branches
    expect(ui.hook("live-trace")).to_contain_text("landing characterisation")
    assert int(ui.hook("live-trace").get_attribute("data-n")) > 1000
    wait_until("the characterisation drawn", lambda: ui.curve_points("Delta-f vs z") > 20, 15)
    # one truth: the status line's region is the readouts' region, and the tip is placed before the contact point
    expect(ui.hook("tip")).to_contain_text("before the contact point")
    region = ui.hook("tip").get_attribute("data-region")
    expect(ui.page.locator("[data-testid=readout-region] [data-region]")).to_have_attribute("data-region", region)
    # the picture of the live view: tall enough for the plots, without viser's notices
    ui.page.set_viewport_size({"width": 1280, "height": 1300})
    ui.dismiss_notifications()
    ui.page.wait_for_timeout(2000)
    ARTIFACTS.mkdir(exist_ok=True)
    ui.page.screenshot(path=str(ARTIFACTS / "ui-live.png"))


def test_selector_moves_to_force_control_and_back(safe_stack: Stack, browser):
    ui = OperatorPage.open(browser, safe_stack.ui_url, token=safe_stack.token)
    land(ui)
    ui.choose("Selector", "Force control")
    ui.expect_mode("force_control")
    expect(ui.field("Selector")).to_have_value("Force control")
    expect(ui.hook("controller")).to_have_attribute("data-controller", "force")
    switch = ui.hook("last-switch")
    expect(switch).to_contain_text("Controller 2 → Force control")
    expect(switch).to_contain_text("voltage jump")
    assert float(switch.get_attribute("data-jump-v")) < 0.5  # bumpless: far below a volt

    # the setpoint is applied only on the button, and read back from the backend
    ui.type_number("Setpoint (Hz)", -0.3)
    # the UI server has the typed value (it travels from the browser on its own, throttled: a click may overtake it)
    expect(ui.hook("setpoint-typed")).to_have_attribute("data-hz", "-0.3", timeout=15_000)
    assert safe_stack.loop()["force_setpoint_hz"] != pytest.approx(-0.3)
    ui.click("Apply setpoint")
    expect(ui.hook("setpoint")).to_have_attribute("data-hz", "-0.3")
    assert safe_stack.loop()["force_setpoint_hz"] == pytest.approx(-0.3)

    ui.choose("Selector", "Controller 2")
    ui.expect_mode("in_contact_region")
    expect(ui.field("Selector")).to_have_value("Controller 2")
    expect(switch).to_contain_text("Force control → Controller 2")
    assert safe_stack.loop()["selector"] == "controller2"


def test_a_sweep_runs_and_its_csv_downloads(safe_stack: Stack, browser, tmp_path):
    ui = OperatorPage.open(browser, safe_stack.ui_url, token=safe_stack.token)
    land(ui)
    ui.sweep(5, 40, 1)

    # both branches over the sine's 80 nm: 16 positions of the 5 nm encoder
    wait_until("approach and retract drawn", lambda: ui.curve_points("Delta-f vs z") >= 8, 15)
    # the finished sweep's stored curve stays on the chart, with its metrics
    sweep_id = httpx.get(f"{safe_stack.backend_url}/api/sweeps").json()[0]["sweep_id"]
    expect(ui.hook("curve-title")).to_have_attribute("data-sweep", sweep_id, timeout=15_000)
    expect(ui.hook("sweep-metrics")).to_contain_text("steepest slope")
    expect(ui.hook("sweep-metrics")).to_contain_text("margin to touching")
    expect(ui.hook("sweep-metrics")).to_contain_text("branch separation")
    expect(ui.hook("sweep-metrics")).to_contain_text("centre")
    assert ui.curve_points("Delta-f vs z") >= 8
    expect(ui.hook("tip")).to_have_attribute("data-felt", "1")

    expect(ui.field("Recorded")).to_have_value(re.compile(r", done$"))  # the backend's list, newest first
    with ui.page.expect_download() as info:
        ui.click("Download CSV")
    path = tmp_path / info.value.suggested_filename
    info.value.save_as(path)
    text = path.read_text()
    assert text.startswith("#")
    rows = list(csv.DictReader(line for line in io.StringIO(text) if not line.startswith("#")))
    assert {r["branch"] for r in rows} == {"approach", "retract"}
    assert all(math.isfinite(float(r["delta_f_hz"])) for r in rows)
    sweeps = httpx.get(f"{safe_stack.backend_url}/api/sweeps").json()
    assert info.value.suggested_filename == f"{sweeps[0]['sweep_id']}.csv"


def test_a_viewer_tab_cannot_act_while_another_holds_control(safe_stack: Stack, browser, other_browser):
    operator = OperatorPage.open(browser, safe_stack.ui_url, token=safe_stack.token)
    operator.take_control()
    viewer = OperatorPage.open(other_browser, safe_stack.ui_url)  # another PC, not logged in: a viewer
    assert viewer.tab_name != operator.tab_name
    expect(viewer.hook("lease")).to_have_attribute("data-holder", operator.tab_name)
    expect(viewer.hook("lease")).to_contain_text(f"control is held by {operator.tab_name}")
    for name in ("Take control", "Release control", "Land tip", "Apply setpoint"):
        expect(viewer.button(name)).to_be_disabled()
    expect(viewer.field("Selector")).to_be_disabled()
    expect(viewer.button("Retract")).to_be_enabled()  # safety is never locked
    viewer.show("Sweeps")
    expect(viewer.button("Start sweep")).to_be_disabled()
    viewer.show("Designs")
    expect(viewer.button("Synthesise paper preset")).to_be_disabled()

    operator.click("Release control")
    expect(viewer.hook("lease")).to_have_attribute("data-holder", "")
    expect(viewer.button("Take control")).to_be_disabled()  # free, but this tab has not logged in
    viewer.log_in(safe_stack.token)
    viewer.take_control()
    expect(operator.hook("lease")).to_contain_text(f"control is held by {viewer.tab_name}")
    expect(operator.button("Land tip")).to_be_disabled()


def test_backend_loss_is_shown_at_once_and_the_ui_reconnects(safe_stack: Stack, browser):
    ui = OperatorPage.open(browser, safe_stack.ui_url, token=safe_stack.token)
    safe_stack.backend.proc.kill()  # a crash, not a clean shutdown
    t0 = time.monotonic()
    expect(ui.hook("link")).to_have_attribute("data-up", "0", timeout=5_000)
    assert time.monotonic() - t0 < 3.0
    expect(ui.hook("link")).to_contain_text("Reconnecting by itself")
    expect(ui.button("Retract")).to_be_enabled()
    safe_stack.backend.proc.wait()
    safe_stack.restart_backend()
    expect(ui.hook("link")).to_have_attribute("data-up", "1", timeout=30_000)
    ui.expect_mode("retracted")
    ui.take_control()  # commands work again


def test_designs_synthesise_show_and_load(safe_stack: Stack, browser):
    ui = OperatorPage.open(browser, safe_stack.ui_url, token=safe_stack.token)
    ui.take_control()
    ui.show("Designs")
    summary = ui.hook("design-summary")
    expect(summary).to_have_attribute("data-id", "paper-default", timeout=30_000)
    expect(summary).to_contain_text("90/90")
    expect(summary).to_contain_text("H-infinity")
    steps = ui.uplot("c1: normalised step responses (90/90 pass)")
    assert steps is not None and len(steps["data"]) == 91  # time + 90 models

    ui.type_spec("{not json")
    ui.click("Synthesise this spec")
    ui.expect_notification("Not done")
    expect(ui.page.get_by_text("not valid JSON").first).to_be_visible()

    spec = httpx.get(f"{safe_stack.backend_url}/api/designs/paper-default").json()["spec"]
    bad = json.loads(json.dumps(spec))
    bad["c1"]["specs"]["overshoot_max_pct"] = -1
    ui.type_spec(json.dumps(bad))
    ui.click("Synthesise this spec")  # the backend's 422, in words
    expect(ui.page.get_by_text("overshoot_max_pct: Input should be greater than 0").first).to_be_visible()

    ui.type_spec(json.dumps(_small(spec)))
    ui.click("Synthesise this spec")
    job = ui.hook("job")
    expect(job).to_be_visible()
    expect(job).to_have_attribute("data-state", "done", timeout=180_000)
    # the job's progress bar (the page's last: the landing's comes first) reached the end
    expect(ui.page.locator("[role=progressbar]").last).to_have_attribute("aria-valuenow", "100")
    expect(summary).not_to_have_attribute("data-id", "paper-default", timeout=30_000)
    expect(summary).to_contain_text("e2e-small")

    # a design that misses its specs is not loaded without the operator's word
    ui.click("Load into live loop")
    expect(ui.hook("load-warning")).to_be_visible()
    ui.click("Cancel")
    expect(ui.hook("load-warning")).to_be_hidden()
    assert safe_stack.loop()["design_id"] == "paper-default"

    # the paper preset goes to the backend as a job too (cancelled here: the search takes a while)
    ui.click("Synthesise paper preset")
    expect(job).to_have_attribute("data-state", "running", timeout=30_000)
    # the harness cancels it: the tab's lease is bound to the tab's lease id, so the tab lets go first
    ui.click("Release control")
    expect(ui.hook("lease")).to_have_attribute("data-holder", "")
    with safe_stack.api() as api:
        running = [j for j in api.get("/api/jobs").json() if j["state"] in ("queued", "running")]
        assert len(running) == 1
        r = api.delete(f"/api/jobs/{running[0]['job_id']}")
        assert r.status_code == 200, r.text
        assert api.delete("/api/lease").status_code == 200
    expect(job).to_have_attribute("data-state", "cancelled")
    ui.expect_notification("Not done")
    ui.take_control()

    # the bundled design (it meets its specs) loads at once
    ui.choose("Design", next(o for o in _options(ui, "Design") if "(paper-default)" in o))
    expect(summary).to_have_attribute("data-id", "paper-default", timeout=30_000)
    ui.click("Load into live loop")
    ui.expect_notification("Design loaded")
    assert safe_stack.loop()["design_id"] == "paper-default"


def _options(ui: OperatorPage, label: str) -> list[str]:
    ui.field(label).click()
    options = ui.page.get_by_role("option").all_inner_texts()
    ui.page.keyboard.press("Escape")
    return options


def _small(spec: dict) -> dict:
    """The paper spec with a tiny search: a whole design job in a few seconds."""
    small = json.loads(json.dumps(spec))
    small["name"] = "e2e-small"
    for name in ("c1", "c2"):
        small[name]["max_iterations"] = 1
        small[name]["search"].update(maxiter=1, popsize=4)
    small["hinf"]["enabled"] = False
    small["analysis_steps"] = 400
    return small


def test_commissioning_identifies_the_stage_and_designs_on_it(safe_stack: Stack, browser):
    ui = OperatorPage.open(browser, safe_stack.ui_url, token=safe_stack.token)
    ui.take_control()
    ui.show("Commissioning")
    expect(ui.button("Design on the identified model")).to_be_disabled()  # nothing identified yet
    # the simulated stage's third mode lies beyond what the loop excites: two modes are what it can identify
    ui.type_number("Modes to fit", 2)
    expect(ui.hook("identify-request")).to_have_attribute("data-modes", "2", timeout=15_000)
    ui.click("Run the experiments")
    status = ui.hook("identification")
    expect(status).to_have_attribute("data-state", "done", timeout=120_000)
    expect(status).to_contain_text("stage 1: fundamental")
    expect(status).to_contain_text("static gain")
    ui.expect_mode("retracted")
    ui.click("Design on the identified model")
    ui.show("Designs")
    job = ui.hook("job")  # the Designs tab follows the job the Commissioning tab started
    expect(job).to_have_attribute("data-state", "running", timeout=30_000)
    # what that design gives is the TCP test's (tests/identification/test_experiments.py: the same
    # DesignSpec.designing_on through the same API, run to the end and landed with); here it is cancelled
    ui.click("Release control")
    expect(ui.hook("lease")).to_have_attribute("data-holder", "")
    with safe_stack.api() as api:
        running = [j for j in api.get("/api/jobs").json() if j["state"] in ("queued", "running")]
        assert len(running) == 1, running
        assert api.delete(f"/api/jobs/{running[0]['job_id']}").status_code == 200
        assert api.delete("/api/lease").status_code == 200
    expect(job).to_have_attribute("data-state", "cancelled")
