"""The operator's screen in its main situations, as PNGs in ``docs/ui/``: ``make screenshots``.

Real processes, as in the e2e suite (``afm serve``, ``afm ui``, Debian's
Chromium through Playwright, every click a real one): idle, landing,
landed, force control, after a sweep, with the 3D view shown, and a fault
(a second backend whose simulated amplifier cannot give more than 20 V, so
the landing's approach saturates it and the loop retracts on its own).
Each picture is taken once the status says the situation it is named
after; the status line, the readouts, the landing progress and the charts
then show the same state.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

from playwright.sync_api import expect, sync_playwright

from afm.simulation.config import default_sim_path
from tests.e2e.conftest import CHROMIUM_ARGS, Proc, free_port, install_chromium, start_backend, start_ui
from tests.e2e.operator_page import OperatorPage

OUT = Path(__file__).resolve().parents[2] / "docs" / "ui"
VIEWPORT = {"width": 1600, "height": 1000}
#: the fault scenario: the amplifier capped at 20 V for the whole session (afm-sim/1 fault injection)
CLAMPED = {"kind": "amplifier_clamp", "start_s": 0.0, "duration_s": 1e5, "magnitude": 20.0}


def _stack(data: Path, sim: Path | None = None) -> tuple[Proc, Proc, str, str]:
    port = free_port()
    backend = start_backend(data, port, sim)
    ui, url = start_ui(f"http://127.0.0.1:{port}", data / "operator-token")
    return backend, ui, url, (data / "operator-token").read_text().strip()


def _shot(ui: OperatorPage, name: str) -> None:
    ui.dismiss_notifications()
    ui.page.wait_for_timeout(1500)  # a few chart redraws after the state arrived
    ui.page.screenshot(path=str(OUT / f"{name}.png"))
    print(f"docs/ui/{name}.png", flush=True)


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="afm-screenshots-"))
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(work / "profile"), executable_path=str(install_chromium()), headless=True, args=CHROMIUM_ARGS,
            viewport=VIEWPORT,
        )  # fmt: skip
        ctx.set_default_timeout(60_000)
        backend, ui_proc, url, token = _stack(work / "normal")
        try:
            ui = OperatorPage.open(ctx, url, token=token)
            ui.take_control()
            _shot(ui, "idle")
            ui.click("Land tip")
            ui.expect_mode("landing", timeout_ms=120_000)
            _shot(ui, "landing")
            ui.expect_mode("in_contact_region", timeout_ms=180_000)
            _shot(ui, "landed")
            ui.choose("Selector", "Force control")
            ui.expect_mode("force_control")
            _shot(ui, "force-control")
            ui.choose("Selector", "Controller 2")
            ui.expect_mode("in_contact_region")
            ui.sweep(5, 40, 2, timeout_ms=120_000)
            expect(ui.hook("sweep-metrics")).to_be_visible(timeout=30_000)
            _shot(ui, "after-sweep")
            ui.show("Live")
            ui.page.get_by_label("Show 3D view", exact=True).click(timeout=120_000)
            ui.page.mouse.move(700, 850)  # off the switch: its hint would cover the controls
            ui.page.wait_for_timeout(3000)
            _shot(ui, "3d-view")
            ctx.pages[0].close()
        finally:
            ui_proc.stop()
            backend.stop()
        sim = work / "clamped.json"
        settings = json.loads(default_sim_path().read_text())
        settings["faults"] = [CLAMPED]
        sim.write_text(json.dumps(settings))
        backend, ui_proc, url, token = _stack(work / "fault", sim)
        try:
            ui = OperatorPage.open(ctx, url, new_tab=True, token=token)
            ui.take_control()
            ui.click("Land tip")
            ui.expect_mode("fault", timeout_ms=120_000)
            _shot(ui, "fault")
        finally:
            ui_proc.stop()
            backend.stop()
        ctx.close()


if __name__ == "__main__":
    sys.exit(main())
