"""The operator UI as a test sees it: one browser tab, found by roles, labels and data-testid hooks.

A tab opens as a viewer; :meth:`OperatorPage.open` with ``token`` logs it in
(typed into "Operator token", as an operator does) before the test acts.

viser's browser client sends widget changes through one ~50 ms "latest
wins" sender (VISER-NOTES), so every helper waits for the effect of an
action (or lets a typed value reach the server) before the next one.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable

from playwright.sync_api import BrowserContext, Locator, Page, expect


def wait_until(what: str, check: Callable[[], object], timeout_s: float = 20.0, every_s: float = 0.2) -> object:
    """Poll ``check`` until it returns something truthy (Python Playwright has no expect.poll)."""
    deadline = time.monotonic() + timeout_s
    while not (value := check()):
        assert time.monotonic() < deadline, f"{what}: not after {timeout_s} s"
        time.sleep(every_s)
    return value


# the id of the recorded sweep whose curve the Sweeps tab shows, or null
_RECORDED_CURVE_JS = "() => document.querySelector('[data-testid=curve-title]')?.dataset.sweep ?? null"


class OperatorPage:
    def __init__(self, page: Page):
        self.page = page

    @classmethod
    def open(
        cls, context: BrowserContext, url: str, *, new_tab: bool = False, token: str | None = None
    ) -> OperatorPage:
        """A tab on ``url``, linked to the backend; logged in with ``token`` if given (else a viewer)."""
        page = context.new_page() if new_tab or not context.pages else context.pages[0]
        page.goto(url)
        ui = cls(page)
        expect(ui.button("Retract")).to_be_visible(timeout=60_000)
        ui.expect_linked()
        if token is not None:
            ui.log_in(token)
        return ui

    def expect_linked(self, timeout_ms: float = 30_000) -> None:
        """The UI is connected to the backend and has its state."""
        expect(self.hook("link")).to_have_attribute("data-up", "1", timeout=timeout_ms)
        expect(self.hook("loop-mode")).not_to_have_attribute("data-mode", "unknown", timeout=timeout_ms)

    # --- finding things ---
    def button(self, name: str) -> Locator:
        return self.page.get_by_role("button", name=name, exact=True)

    def field(self, label: str) -> Locator:
        return self.page.get_by_label(label, exact=True)

    def text_field(self, label: str) -> Locator:
        """A one-line text input: viser ties its label to no element (``htmlFor`` without an ``id``),
        so the input is the one in the label's row."""
        return self.page.locator(f"xpath=//label[normalize-space()='{label}']/ancestor::div[.//input][1]//input")

    def hook(self, testid: str) -> Locator:
        return self.page.locator(f"[data-testid={testid}]")

    @property
    def tab_name(self) -> str:
        text = self.hook("lease").inner_text()
        return re.search(r"this tab is (\S+?)\)", text)[1]

    # --- actions, each waiting for its effect ---
    def show(self, tab: str) -> None:
        self.page.get_by_role("tab", name=tab).click()

    def click(self, name: str) -> None:
        """A real click (pointer events through the browser's input path), once the button is enabled."""
        button = self.button(name)
        expect(button).to_be_enabled()
        button.click()

    def type_number(self, label: str, value: float) -> None:
        """Type a number; the caller waits for its panel's echo (what the button will send) before clicking."""
        box = self.field(label)
        box.fill(f"{value:g}")
        box.press("Tab")

    def type_spec(self, text: str) -> None:
        """The spec editor: the page's only visible text area (viser does not tie a text area to its
        label; Mantine's autosize keeps a hidden twin)."""
        area = self.page.locator("textarea:visible")
        expect(area).to_have_count(1)
        area.fill(text)
        # the UI server holds the whole text before a click may use it (it travels from the browser on its own)
        expect(self.hook("spec-typed")).to_have_attribute("data-chars", str(len(text)), timeout=15_000)

    def choose(self, label: str, option: str) -> None:
        box = self.field(label)
        expect(box).to_be_enabled()
        box.click()
        self.page.get_by_role("option", name=option, exact=True).click()

    def expect_logged_in(self, logged_in: bool = True, timeout_ms: float = 30_000) -> None:
        expect(self.hook("login")).to_have_attribute("data-in", "1" if logged_in else "0", timeout=timeout_ms)

    def log_in(self, token: str) -> None:
        """Type the operator token, press "Log in", wait until the tab says it is logged in."""
        self.expect_logged_in(False)
        box = self.text_field("Operator token")
        box.fill(token)
        # the UI server holds the whole token before the click (it travels from the browser on its own)
        expect(self.hook("token-typed")).to_have_attribute("data-chars", str(len(token.strip())), timeout=15_000)
        self.click("Log in")
        self.expect_logged_in()
        expect(box).to_be_hidden()

    def take_control(self) -> None:
        self.click("Take control")
        expect(self.hook("lease")).to_have_attribute("data-holder", self.tab_name)

    def expect_mode(self, mode: str, timeout_ms: float = 30_000) -> None:
        expect(self.hook("loop-mode")).to_have_attribute("data-mode", mode, timeout=timeout_ms)

    def land(self) -> None:
        """Take control and land the tip (Protocol III) until the UI shows the contact region."""
        self.take_control()
        self.click("Land tip")
        self.expect_mode("in_contact_region", timeout_ms=180_000)

    def sweep(self, omega_rad_s: float, amplitude_nm: float, cycles: int, timeout_ms: float = 60_000) -> None:
        """Type a sweep's parameters in the Sweeps tab, start it, wait until it ran and the tip is held again."""
        self.show("Sweeps")
        self.type_number("omega (rad/s)", omega_rad_s)
        self.type_number("Amplitude (nm)", amplitude_nm)
        self.type_number("Cycles", cycles)
        # the UI server holds every typed value before the start (each travels from the browser on its own)
        request = self.hook("sweep-request")
        expect(request).to_have_attribute("data-omega-rad-s", f"{omega_rad_s:g}", timeout=15_000)
        expect(request).to_have_attribute("data-amplitude-nm", f"{amplitude_nm:g}", timeout=15_000)
        expect(request).to_have_attribute("data-cycles", f"{cycles:g}", timeout=15_000)
        before = self.page.evaluate(_RECORDED_CURVE_JS)
        self.click("Start sweep")
        # not the "sweeping" mode: it lasts about a second, and a loaded browser may never draw it (a CI run's did
        # not). What stays is the finished sweep's stored curve, titled with its id, and the held tip after it.
        self.page.wait_for_function(
            f"(before) => {{ const id = ({_RECORDED_CURVE_JS})(); return id !== null && id !== before; }}",
            arg=before,
            timeout=timeout_ms,
        )
        self.expect_mode("in_contact_region", timeout_ms=timeout_ms)

    def dismiss_notifications(self) -> None:
        """Close every notification at once (they also close by themselves: no waiting on each)."""
        self.page.evaluate(
            "() => document.querySelectorAll('.mantine-Notification-closeButton').forEach(b => b.click())"
        )
        self.page.wait_for_timeout(500)

    def expect_notification(self, title: str, timeout_ms: float = 30_000) -> None:
        expect(self.page.get_by_text(title, exact=True).first).to_be_visible(timeout=timeout_ms)

    def curve_points(self, title: str) -> int:
        """How many z values of a curve chart have both an approach and a retract value drawn."""
        chart = self.uplot(title)
        if chart is None or len(chart["data"]) < 3:
            return 0
        _, approach, retract = chart["data"][:3]
        return sum(a is not None and r is not None for a, r in zip(approach, retract))

    def uplot(self, title: str) -> dict:
        """The data a chart draws, read from viser's test hook (``window.__viserTestpoints.uplots``)."""
        return self.page.evaluate(
            """(title) => {
                const reg = (window.__viserTestpoints || {}).uplots || {};
                for (const {chart} of Object.values(reg)) {
                    if (chart.root.querySelector('.u-title')?.textContent === title)
                        return {series: chart.series.map(s => s.label),
                                data: chart.data.map(a => Array.from(a).map(v => Number.isFinite(v) ? v : null))};
                }
                return null;
            }""",
            title,
        )
