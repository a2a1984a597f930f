"""Status at the top of every tab: backend link, instrument, loop mode, online controller, phase, who holds control.

The link line turns red the moment the telemetry stream is lost, and
says that the UI is reconnecting by itself. The lease line says whether
this tab operates the instrument or watches, and names the holder.
"""

from __future__ import annotations

import html
import time

from .. import display as d
from ..state import TipView
from ..tab import Tab


class StatusPanel:
    def __init__(self, tab: Tab):
        self._tab = tab
        gui = tab.gui
        self._link = gui.add_html("")
        self._instrument = gui.add_html("")  # the simulator or a real target: an operator must never have to guess
        self._loop = gui.add_html("")
        self._tip = gui.add_html("")  # its own element: the mode line above stays put while the tip moves
        self._lease = gui.add_html("")
        self._take = gui.add_button("Take control", hint="operate the instrument from this tab (the control lease)")
        self._release = gui.add_button("Release control", hint="let another tab or client take control")
        self._take.on_click(lambda _: tab.control("Take control", self._take_control))
        self._release.on_click(lambda _: tab.control("Release control", self._release_control))

    async def _take_control(self) -> None:
        info = await self._tab.backend.take_control(self._tab.session)
        self._tab.model.set_lease_holder(info.holder)
        self.refresh()

    async def _release_control(self) -> None:
        info = await self._tab.backend.release_control(self._tab.session)
        self._tab.model.set_lease_holder(info.holder)
        self.refresh()

    def refresh(self) -> None:
        model, tab = self._tab.model, self._tab
        self._link.content = link_html(model.connection.connected, model.connection, tab.backend.base_url)
        self._instrument.content = instrument_html(model.health)
        self._loop.content = loop_html(model.state)
        tip = model.tip()
        self._tip.content = tip_html(tip) if tip is not None else ""
        self._lease.content = lease_html(model.lease_holder, tab.name, tab.session.logged_in)
        can = tab.availability()
        self._take.disabled = not can.take
        self._release.disabled = not can.release


def link_html(connected: bool, conn, url: str) -> str:
    if connected:
        return (
            f'<div data-testid="link" data-up="1" style="color:{d.GREEN}">'
            f"&#9679; Backend connected: {html.escape(url)}</div>"
        )
    retry = f"; next attempt in {conn.retry_in_s:.1f} s" if conn.retry_in_s is not None else ""
    since = time.monotonic() - conn.changed_at
    return (
        f'<div data-testid="link" data-up="0" style="color:white;background:{d.RED};padding:4px 6px;'
        f'border-radius:4px;font-weight:600">&#9888; Backend lost ({since:.0f} s): {html.escape(conn.message)}. '
        f"Reconnecting by itself (attempt {conn.attempts}{retry}). The instrument's own safety rules keep running."
        "</div>"
    )


def instrument_html(health) -> str:
    """What the loop runs on (``GET /api/health``): the simulated AFM, where and how fast, or a target's address.

    Empty until the backend said. A simulator paced faster than real time is shown in orange: its seconds are
    not the wall clock's.

    Examples
    --------
    >>> from afm_shared.schemas import HealthResponse
    >>> h = HealthResponse(status="ok", version="0", target_kind="tcp", target_address="10.0.0.5:5020",
    ...                    target_online=True, loop_mode="retracted", loop_rate_hz=50_000.0, deadline_misses=0,
    ...                    worst_lateness_s=0.0, uptime_s=1.0)
    >>> "Instrument at 10.0.0.5:5020 &middot; 50 kHz loop" in instrument_html(h)
    True
    """
    if health is None:
        return ""
    colour = d.GREY
    if health.target_kind == "sim":
        where = "in a process of its own" if health.loop_process else "in the service's process"
        speed = health.sim_speed or 1.0
        pace = "real time"
        if speed != 1.0:
            pace, colour = f"{speed:g}x real time", d.ORANGE
        text = f"Simulated AFM ({where}), {pace}"
    else:
        text = f"Instrument at {health.target_address}"
    return (
        f'<div data-testid="instrument" data-kind="{html.escape(health.target_kind)}" '
        f'style="font-size:0.85em;color:{colour}">{html.escape(text)} &middot; {health.loop_rate_hz / 1e3:g} kHz loop'
        "</div>"
    )


def loop_html(state) -> str:
    if state is None:
        return '<div data-testid="loop-mode" data-mode="unknown">Waiting for the loop state...</div>'
    mode_text, mode_colour = d.MODE_STYLE.get(state.mode, (state.mode, d.GREY))
    ctl_text, ctl_colour = d.CONTROLLER_STYLE.get(state.online_controller, (state.online_controller, d.GREY))
    phase = state.phase or "-"
    parts = [
        f'<span data-testid="loop-mode" data-mode="{html.escape(state.mode)}">{d.badge(mode_text, mode_colour)}</span>',
        f'<span data-testid="controller" data-controller="{html.escape(state.online_controller)}">'
        f"online: {d.badge(ctl_text, ctl_colour)}</span>",
        f'<span data-testid="phase">phase: <b>{html.escape(phase)}</b></span>',
    ]
    extra = []
    if state.protocol:
        extra.append(f"protocol {html.escape(state.protocol)}")
    if state.design_name:
        extra.append(f"design {html.escape(state.design_name)} ({html.escape(state.design_id or '')})")
    if state.last_fault and state.mode == "fault":
        extra.append(f'<span style="color:{d.RED}">fault: {html.escape(state.last_fault)}</span>')
    tail = f'<div style="font-size:0.85em;color:{d.GREY}">{" &middot; ".join(extra)}</div>' if extra else ""
    return f'<div style="display:flex;gap:8px;flex-wrap:wrap;align-items:center">{" ".join(parts)}</div>{tail}'


def tip_html(tip: TipView) -> str:
    """The tip's position and region under the mode: the phrase the 3D scene's label shows too."""
    colour = d.REGION_STYLE[tip.region][1]
    return (
        f'<div data-testid="tip" data-region="{tip.region}" data-felt="{int(tip.felt)}" style="font-size:0.9em">'
        f'tip at z = <b>{d.length(tip.z_m)}</b>: <span style="color:{colour}">{html.escape(tip.where())}</span></div>'
    )


def lease_html(holder: str | None, me: str, logged_in: bool) -> str:
    you = f"<small>(this tab is {html.escape(me)})</small>"
    if holder == me:
        text, colour = "You hold control.", d.GREEN
    elif holder is not None:
        text, colour = f"Watching: control is held by {html.escape(holder)}.", d.ORANGE
    elif not logged_in:
        text, colour = "Nobody holds control. Watching: log in with the operator token to operate.", d.GREY
    else:
        text, colour = "Nobody holds control.", d.GREY
    holder_attr = html.escape(holder or "")
    return f'<div data-testid="lease" data-holder="{holder_attr}" style="color:{colour}">{text} {you}</div>'


def add_status_panel(tab: Tab) -> StatusPanel:
    return StatusPanel(tab)
