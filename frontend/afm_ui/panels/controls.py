"""The operator's controls: retract, live readouts, land, the Fig. 20a selector, the force setpoint.

Retract is red and never disabled: the backend accepts it from anyone,
without the token, and the UI must not stand between an operator and a
safe tip. Everything else is enabled only for the tab holding control and
in the modes where it can work (the backend still has the last word and
its refusals are shown as notifications).
"""

from __future__ import annotations

import html

import viser

from afm_shared.schemas import ForceSetpointRequest, LoopState, SwitchInfo

from .. import display as d
from ..state import CONTACT_HZ, DETECTION_HZ, DF, ZREF, TipView, U, Z
from ..tab import Tab


def add_retract_button(tab: Tab) -> viser.GuiButtonHandle:
    """The safety stop: full width, red, always enabled, queue-jumping."""
    button = tab.gui.add_button(
        "Retract",
        color="red",
        icon=viser.Icon.ARROW_BAR_TO_UP,
        hint="withdraw the tip now: controller 2 pulls the fine stage back, controller 1 holds it at 0",
    )

    async def retract() -> None:
        await tab.backend.retract(tab.session, reason=f"operator ({tab.name})")
        tab.notify("Retract sent", "The loop withdraws the tip.", color="blue", auto_close_s=4.0)

    button.on_click(lambda _: tab.urgent("Retract", retract))
    return button


class Readouts:
    """Live numbers of the newest sample; the mode comes from the loop state."""

    def __init__(self, tab: Tab):
        self._tab = tab
        self._html = tab.gui.add_html("")

    def refresh(self) -> None:
        model = self._tab.model
        st, last = model.state, model.samples.last()
        if st is None:
            self._html.content = ""
            return
        z, zr, df, u = (last[Z], last[ZREF], last[DF], last[U]) if last is not None else (
            st.z_m, st.z_ref_m, st.delta_f_hz, st.u_v)  # fmt: skip
        tip = model.tip()
        region_text, region_colour, _ = d.REGION_STYLE[tip.region]
        cells = [
            ("z", d.length(z), "z"),
            ("z ref", d.length(zr), "zref"),
            ("&Delta;f", d.hz(df), "df"),
            ("U", d.volts(u), "u"),
            ("coarse", d.length(st.coarse_position_m), "coarse"),
            ("region", f'<span data-region="{tip.region}">{d.badge(region_text, region_colour)}</span>', "region"),
        ]
        body = "".join(
            f'<div style="color:{d.GREY};font-size:0.8em">{label}</div>'
            f'<div data-testid="readout-{key}" style="font-family:monospace;font-weight:600">{value}</div>'
            for label, value, key in cells
        )
        self._html.content = (
            f'<div style="display:grid;grid-template-columns:auto 1fr auto 1fr;gap:2px 10px;'
            f'align-items:center">{body}</div>'
        )


class LandControl:
    """ "Land tip" and the landing's progress: approach, detection, characterisation, landed."""

    def __init__(self, tab: Tab):
        self._tab = tab
        gui = tab.gui
        self._button = gui.add_button(
            "Land tip",
            icon=viser.Icon.PLANE_ARRIVAL,
            hint="Protocol III: woodpecker approach, detection at -0.1 Hz, characterisation up to -0.4 Hz",
        )
        self._progress = gui.add_progress_bar(0.0, visible=False)
        self._text = gui.add_html("")
        self._button.on_click(lambda _: tab.control("Land tip", self._land))

    async def _land(self) -> None:
        await self._tab.backend.land(self._tab.session, "protocol-iii")
        self._tab.notify("Landing started", "Approaching the sample (Protocol III).", color="blue", auto_close_s=4.0)

    def refresh(self) -> None:
        model = self._tab.model
        self._button.disabled = not self._tab.availability().land
        step = landing_step(model.state, model.tip())
        if step is None:
            self._progress.visible = False
            self._text.content = ""
            return
        value, colour, animated, text = step
        self._progress.visible = True
        self._progress.value = value
        self._progress.color = colour
        self._progress.animated = animated
        self._text.content = f'<div data-testid="landing" style="font-size:0.9em">{text}</div>'


def landing_step(st: LoopState | None, tip: TipView | None) -> tuple[float, str, bool, str] | None:
    """Progress value (0-100), colour, animated, and the sentence of the landing now; None when idle."""
    if st is None or tip is None or (st.mode == "retracted" and not st.contact_detected):
        return None
    det = f"force detected at z = {d.length(tip.detection_z_m)}" if tip.detection_z_m is not None else ""
    contact = f"; contact threshold at z = {d.length(tip.contact_z_m)}" if tip.contact_z_m is not None else ""
    if st.mode == "approaching":
        return 20.0, "blue", True, (
            f"1/3 Approach: coarse {d.length(st.coarse_position_m)}, fine {d.length(st.z_m)}; "
            f"waiting for &Delta;f &le; {DETECTION_HZ:g} Hz"
        )  # fmt: skip
    if st.mode == "landing":
        return (
            60.0,
            "orange",
            True,
            (f"2/3 Characterising: {det}, sine towards the contact threshold ({CONTACT_HZ:g} Hz){contact}"),
        )
    if st.mode in ("in_contact_region", "force_control", "sweeping"):
        return 100.0, "green", False, f"3/3 Landed: {det}{contact}. The tip is held by controller 2: {tip.where()}."
    if st.mode == "fault":
        return 100.0, "red", False, f'<span style="color:{d.RED}">Fault: {html.escape(st.last_fault or "")}</span>'
    if st.mode == "retracting":
        return 100.0, "yellow", True, "Retracting."
    return None


class SelectorControl:
    """The paper's Fig. 20a selector: "Controller 2" (position 2) or "Force control" (position 1).

    A dropdown shows which position is active (a button group would not).
    While this tab's move is on its way, the periodic state does not
    overwrite the dropdown (it would flick back for a moment), and the state
    writes it only when the loop's position changes (or after a refused move).
    """

    def __init__(self, tab: Tab):
        self._tab = tab
        gui = tab.gui
        self._pending = False
        self._seen: str | None = None  # the loop's position last written into the dropdown from its state
        self._dropdown = gui.add_dropdown(
            "Selector",
            tuple(d.SELECTOR_LABELS.values()),
            initial_value=d.SELECTOR_LABELS["controller2"],
            hint="Fig. 20a: position 2 = Controller 2 alone, position 1 = force control (PID + controller 2); "
            "the switch is bumpless",
        )
        self._switch = gui.add_html("")
        self._dropdown.on_update(self._on_change)

    async def _on_change(self, event: viser.GuiEvent) -> None:
        # A coroutine, so that viser runs it on its own loop right after storing the operator's choice. A
        # plain function waits in viser's thread pool, and meanwhile the periodic state sync (on the UI's
        # loop) could write the backend's position back: the move then read the old position and sent it
        # (seen in the e2e suite: "Controller 2" chosen, "force" sent, the mode stayed force_control).
        if event.client is None:  # our own assignment (state sync), not the operator
            return
        position = d.SELECTOR_POSITIONS[self._dropdown.value]
        self._pending = True
        self._tab.control("Selector", lambda: self._move(position))

    async def _move(self, position: str) -> None:
        try:
            info = await self._tab.backend.set_selector(self._tab.session, position)
        except BaseException:
            self._pending = False
            self.refresh(force=True)  # refused or failed: the loop's position again
            raise
        self._pending = False
        if info is None:
            self.refresh(force=True)
            return
        # the dropdown already shows the new position; the state messages follow (an unchanged, older one is not
        # written back: refresh writes on a change of the loop's position)
        self._tab.model.last_switch = info
        self._tab.notify(
            f"Selector on {d.SELECTOR_LABELS[position]}",
            f"{d.controller_label(info.from_controller)} -> {d.controller_label(info.to_controller)}: "
            f"voltage jump {d.voltage_jump(info.jump_v)}",
            color="violet",
            auto_close_s=5.0,
        )
        self.refresh()

    def refresh(self, force: bool = False) -> None:
        st = self._tab.model.state
        self._dropdown.disabled = not self._tab.availability().selector
        # written when the loop's position changed (or, forced, after a refused move), not at every state message:
        # a periodic write could land between the operator's choice reaching this server and _on_change reading
        # it, and the move would then send the old position (seen in the e2e suite: "Force control" chosen, the
        # selector stayed on controller 2)
        if st is not None and not self._pending and (force or st.selector != self._seen):
            self._dropdown.value = d.SELECTOR_LABELS[st.selector]
            self._seen = st.selector
        self._switch.content = switch_html(self._tab.model.last_switch)


def switch_html(sw: SwitchInfo | None) -> str:
    """The last bumpless switch and the voltage jump it produced."""
    if sw is None:
        return ""
    return (
        f'<div data-testid="last-switch" data-jump-v="{sw.jump_v:.6g}" style="font-size:0.85em">'
        f"Last switch at t = {sw.time_s:.3f} s: {html.escape(d.controller_label(sw.from_controller))} &rarr; "
        f"{html.escape(d.controller_label(sw.to_controller))}, voltage jump <b>{d.voltage_jump(sw.jump_v)}</b></div>"
    )


class SetpointControl:
    """The force-control setpoint (Delta-f, Hz): typed, applied only on "Apply setpoint", read back."""

    def __init__(self, tab: Tab):
        self._tab = tab
        gui = tab.gui
        bounds = ForceSetpointRequest.model_fields["delta_f_hz"].metadata  # until the loop's limits are known
        lo = next(m.ge for m in bounds if hasattr(m, "ge"))
        hi = next(m.le for m in bounds if hasattr(m, "le"))
        self._number = gui.add_number(
            "Setpoint (Hz)", -0.3, min=lo, max=hi, step=0.01, hint="Delta-f held by force control (negative)"
        )
        # what "Apply setpoint" will send, as this server holds it (a typed value travels on its own, throttled)
        self._typed = gui.add_html("")
        self._number.on_update(lambda _: self._show_typed())
        self._show_typed()
        self._apply = gui.add_button("Apply setpoint", icon=viser.Icon.CHECK)
        self._readback = gui.add_html("")
        self._initialised = False
        self._apply.on_click(lambda _: self._submit())

    def _show_typed(self) -> None:
        v = float(self._number.value)
        self._typed.content = (
            f'<div data-testid="setpoint-typed" data-hz="{v:.6g}" style="font-size:0.85em">Apply sends {d.hz(v)}</div>'
        )

    def _submit(self) -> None:
        value = float(self._number.value)
        self._tab.control("Setpoint", lambda: self._send(value))

    async def _send(self, value: float) -> None:
        accepted = await self._tab.backend.set_force_setpoint(self._tab.session, value)
        self._tab.model.set_force_setpoint(accepted)
        self._tab.notify("Setpoint accepted", f"The loop holds Delta-f = {d.hz(accepted)}.", "green", 4.0)
        self.refresh()

    def refresh(self) -> None:
        st = self._tab.model.state
        can = self._tab.availability().setpoint
        self._number.disabled = not can
        self._apply.disabled = not can
        if st is None:
            return
        lim = st.limits
        self._number.min, self._number.max = lim.setpoint_min_hz, lim.setpoint_max_hz
        if not self._initialised:  # start from the loop's value; afterwards never overwrite the operator's typing
            self._number.value = st.force_setpoint_hz
            self._initialised = True
            self._show_typed()
        self._readback.content = (
            f'<div style="font-size:0.85em">Loop setpoint: <b data-testid="setpoint" '
            f'data-hz="{st.force_setpoint_hz:.6g}">{d.hz(st.force_setpoint_hz)}</b> '
            f"(allowed {lim.setpoint_min_hz:.2f} to {lim.setpoint_max_hz:.2f} Hz)</div>"
        )


class ControlsPanel:
    def __init__(self, tab: Tab):
        self.readouts = Readouts(tab)
        self.land = LandControl(tab)
        self.selector = SelectorControl(tab)
        self.setpoint = SetpointControl(tab)

    def refresh(self) -> None:
        for part in (self.readouts, self.land, self.selector, self.setpoint):
            part.refresh()


def add_controls_panel(tab: Tab) -> ControlsPanel:
    return ControlsPanel(tab)
