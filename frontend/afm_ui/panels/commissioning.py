"""Commissioning: run the identification experiments on the instrument, read the fit, design on it.

"Run the experiments" starts the bundled ``identification`` plan on the live
loop (``POST /api/identification``: only with the tip retracted and this
tab in control; a retract stops it) and follows it (``GET
/api/identification``) to the identified model: the stage's fundamental,
modes, gain range and delay, and the fit's notes (what it left out and why).
"Design on the identified model" starts a design job with the shipped
design's spec on that model, both controllers on its own nominal
(:meth:`afm_shared.schemas.DesignSpec.designing_on`); the Designs tab
follows the job, shows the result and loads it into the live loop.
"""

from __future__ import annotations

import asyncio
import html

import viser

from afm_shared.schemas import IdentificationRequest, IdentificationStatus

from ..backend_client import BackendError
from ..tab import Tab
from .designs import DesignsPanel

POLL_S = 0.3
#: the design whose spec (the paper preset's specifications and searches) a design on the identified model keeps
BUNDLED_DESIGN_ID = "paper-default"


def status_html(st: IdentificationStatus, phase: str | None = None) -> str:
    """The run in a few lines (while it runs, the plan's phase: its progress); ``data-state`` for the tests."""
    lines = [f"Identification: <b>{html.escape(st.state)}</b>"]
    if st.message:
        lines.append(html.escape(st.message))
    if st.state == "running" and phase:
        lines.append(f"phase {html.escape(phase)} (clearance, dynamics, hysteresis-1 .. 7, withdraw)")
    if st.instrument_s is not None:
        lines.append(f"{st.instrument_s:.1f} s on the instrument")
    lines += [html.escape(s) for s in st.summary]
    lines += [f"<i>note: {html.escape(n)}</i>" for n in st.notes]
    return (
        f'<div data-testid="identification" data-state="{st.state}" style="font-size:0.85em">'
        + "<br>".join(lines)
        + "</div>"
    )


class CommissioningPanel:
    def __init__(self, tab: Tab, designs: DesignsPanel):
        self._tab, self._designs = tab, designs
        gui = tab.gui
        gui.add_markdown(
            "The experiments extend the fine stage to 0.8 um far from the sample (a clearance check first), excite "
            "it and sweep it slowly: about 5 s. Retract stops them."
        )
        self._stage = gui.add_text("Stage name", "stage 1", hint="the stage's name in the identified model")
        self._modes = gui.add_number("Modes to fit", 3, min=1, max=10, step=1)
        # what "Run the experiments" will send (typed values travel from the browser on their own)
        self._request = gui.add_html("")
        self._run = gui.add_button("Run the experiments", icon=viser.Icon.PLAYER_PLAY)
        self._status = gui.add_html("")
        self._design = gui.add_button("Design on the identified model", icon=viser.Icon.CPU)
        self._last: IdentificationStatus | None = None
        self._following = False
        self._stage.on_update(lambda _: self._show_request())
        self._modes.on_update(lambda _: self._show_request())
        self._show_request()
        self._run.on_click(lambda _: tab.control("Identify", self._start))
        self._design.on_click(lambda _: tab.control("Design", self._start_design))

    def _req(self) -> IdentificationRequest:
        return IdentificationRequest(stage=self._stage.value.strip() or "stage 1", modes=int(self._modes.value))

    def _show_request(self) -> None:
        try:
            req = self._req()
        except ValueError as exc:  # a stage name the service would refuse: said before the click
            self._request.content = f'<div style="font-size:0.85em;color:#e03131">{html.escape(str(exc))}</div>'
            return
        self._request.content = (
            f'<div data-testid="identify-request" data-modes="{req.modes}" style="font-size:0.85em">'
            f"Fits {req.modes} mode(s) for {html.escape(req.stage)!r}</div>"
        )

    async def _start(self) -> None:
        req = self._req()
        self._show(await self._tab.backend.start_identification(self._tab.session, req))
        self._tab.background("Identification", self._follow)

    async def _follow(self) -> None:
        if self._following:
            return
        self._following = True
        try:
            while True:
                st = await self._tab.backend.identification()
                self._show(st)
                if st.state != "running":
                    break
                await asyncio.sleep(POLL_S)
        finally:
            self._following = False
        if st.state == "done":
            self._tab.notify("Stage identified", st.summary[0] if st.summary else st.message, "green", 6.0)
        elif st.state == "failed":
            self._tab.error(f"Identification failed: {st.message}")

    def _show(self, st: IdentificationStatus) -> None:
        self._last = st
        self._status.content = status_html(st)
        self.refresh()

    async def _start_design(self) -> None:
        st = self._last
        if st is None or st.actuator is None:
            raise RuntimeError("no identified model yet: run the experiments first")
        doc = await self._tab.backend.design(BUNDLED_DESIGN_ID)
        spec = doc.spec.designing_on(actuator_model=st.actuator)
        await self._designs.start_job(spec=spec.model_dump(mode="json"))

    def refresh(self) -> None:
        if self._last is not None and self._last.state == "running" and self._tab.model.state is not None:
            self._status.content = status_html(self._last, self._tab.model.state.phase)
        can = self._tab.availability()
        self._run.disabled = not can.land or (self._last is not None and self._last.state == "running")
        self._design.disabled = not (can.synthesise and self._last is not None and self._last.actuator is not None)

    async def show_initial(self) -> None:
        """The service's last run (this tab may open while one runs); nothing to say while the instrument is offline."""
        try:
            st = await self._tab.backend.identification()
        except BackendError as exc:  # e.g. 503: the instrument is offline (the status panel says so already)
            self._status.content = f'<div style="font-size:0.85em">Identification: {html.escape(str(exc))}</div>'
            return
        self._show(st)
        if self._last is not None and self._last.state == "running":
            await self._follow()


def add_commissioning_panel(tab: Tab, designs: DesignsPanel) -> CommissioningPanel:
    return CommissioningPanel(tab, designs)
