"""Force-distance sweeps: parameters, start, the live Delta-f(z) curve, recorded sweeps and their CSV.

The live curve is built from the telemetry samples the loop flags as
recorded (the landing's characterisation, then each sweep), approach and
retract in two colours. A recorded sweep's curve and its CSV come from the
backend (``GET /api/sweeps/{id}.csv``); the file reaches this tab only.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import html
import math

import numpy as np
import viser
import viser.uplot as up
from pydantic import ValidationError

from afm_shared.schemas import SweepRequest, SweepSummary
from afm_shared.sweep_csv import SweepCSVError

from .. import display as d
from ..state import CONTACT_HZ, recorded_curves
from ..tab import Tab

_EMPTY = np.zeros(2)
NO_SWEEPS = "(no sweeps recorded yet)"


def empty_df_range_hz(crash_delta_f_hz: float | None) -> tuple[float, float]:
    """Delta-f range of the empty chart (Hz): the landing's levels down to the loop's crash limit, not uPlot's 0-100.

    >>> empty_df_range_hz(-1.0)
    (-1.1, 0.2)
    >>> empty_df_range_hz(None)  # no loop state yet: down to the contact threshold
    (-0.44, 0.2)
    """
    low = crash_delta_f_hz if crash_delta_f_hz is not None else CONTACT_HZ
    return (round(1.1 * min(low, CONTACT_HZ), 6), 0.2)


def _z_scales(z_range_nm: tuple[float, float], df_range_hz: tuple[float, float] | None = None) -> dict:
    """Scales of the Delta-f(z) chart: ``df_range_hz`` fixed (the empty chart) or ``None`` to follow the curve."""
    y = up.Scale(auto=True) if df_range_hz is None else up.Scale(auto=False, range=df_range_hz)
    return {"x": up.Scale(time=False, range=z_range_nm), "y": y}


def nice_range(z_nm: np.ndarray, step_nm: float = 20.0) -> tuple[float, float]:
    """The z range to show: the data's, widened to multiples of ``step_nm``.

    viser's client does not follow an auto x range whose data moves (it keeps
    the previous bounds relative to the previous data), so the chart gets an
    explicit range, which changes only a few times while a curve grows.

    >>> nice_range(np.array([812.0, 887.5]))
    (800.0, 900.0)
    """
    lo = math.floor(float(np.min(z_nm)) / step_nm) * step_nm
    hi = math.ceil(float(np.max(z_nm)) / step_nm) * step_nm
    return (float(lo), float(hi if hi > lo else lo + step_nm))


def sweep_label(s: SweepSummary) -> str:
    """How a recorded sweep appears in the list (unique: it carries the id)."""
    when = dt.datetime.fromtimestamp(s.created_at).strftime("%H:%M:%S")
    return (
        f"{when} {s.sweep_id[-6:]}: {s.omega_rad_s:g} rad/s, {d.length(s.amplitude_m)}, {s.cycles} cycle(s), {s.state}"
    )


class ForceCurve:
    """The Delta-f(z) chart in the charts column: the live curve, or a recorded sweep's, and its metrics.

    Approach and retract branches in two colours, like the paper's Fig. 19;
    under the chart the steepest slope, the loop area between the branches
    and (simulated target) the margin the tip kept to touching.
    """

    def __init__(self, tab: Tab):
        gui = tab.gui
        state = tab.model.state
        crash_hz = state.limits.crash_delta_f_hz if state is not None else None
        self._title = gui.add_html("")
        self.chart = gui.add_uplot(
            data=(_EMPTY, _EMPTY, _EMPTY),
            series=(
                up.Series(label="z (nm)"),
                up.Series(label="approach", stroke=d.BLUE, width=1.5),
                up.Series(label="retract", stroke=d.ORANGE, width=1.5),
            ),
            title="Delta-f vs z",
            scales=_z_scales((0.0, 1500.0), empty_df_range_hz(crash_hz)),
            axes=(up.Axis(label="z (nm)"), up.Axis(label="Delta-f (Hz)", size=60)),
            height=260,
        )
        self._metrics = gui.add_html("")
        self._z_range: tuple[float, float] | None = None  # until the first curve: the whole fine travel

    def label_recorded(self, sweep_id: str, n_points: int, summary: SweepSummary | None) -> None:
        """Title and metrics of a recorded sweep's curve (its summary's metrics when known)."""
        self._title.content = (
            f'<div data-testid="curve-title" data-sweep="{html.escape(sweep_id)}" style="font-size:0.9em">'
            f"Recorded {html.escape(sweep_id)} (detrended), {n_points} points</div>"
        )
        self._metrics.content = metrics_html(summary) if summary is not None else ""

    def label_live(self, label: str | None, n_samples: int) -> None:
        """Title of the live curve (the recording in progress or the last one)."""
        self._title.content = (
            f'<div data-testid="live-trace" data-n="{n_samples}" style="font-size:0.9em">Live: '
            f"{html.escape(label or 'no recording yet')}, {n_samples} samples</div>"
        )

    def clear_metrics(self) -> None:
        self._metrics.content = ""

    def show(self, z_nm: np.ndarray, approach: np.ndarray, retract: np.ndarray) -> None:
        z_range = nice_range(z_nm)
        if z_range != self._z_range:  # a new x range rebuilds the chart: only when the curve outgrew it
            self._z_range = z_range
            self.chart.scales = _z_scales(z_range)
        self.chart.data = (z_nm, approach, retract)


def metrics_html(s: SweepSummary) -> str:
    """Centre, steepest slope, loop area, branch separation and (simulated target) margin to touching of a sweep.

    >>> s = SweepSummary(sweep_id="sw-1", state="done", created_at=0.0, design_id=None, omega_rad_s=0.5,
    ...                  amplitude_m=1e-7, cycles=1, center_m=8.1e-7, n_samples=10, separation_hz=0.012,
    ...                  separation_sigma=3.4)
    >>> "centre <b>810.0 nm</b>" in metrics_html(s) and "separation <b>0.012 Hz</b> (3.4 sigma" in metrics_html(s)
    True
    """
    parts = []
    if s.center_m is not None:
        parts.append(f"centre <b>{d.length(s.center_m)}</b>")
    if s.max_slope_hz_per_m is not None:
        parts.append(f"steepest slope <b>{s.max_slope_hz_per_m:.3g} Hz/m</b>")
    if s.loop_area_hz_m is not None:
        parts.append(f"loop area <b>{s.loop_area_hz_m:.3g} Hz&middot;m</b>")
    if s.separation_hz is not None and s.separation_sigma is not None and math.isfinite(s.separation_sigma):
        parts.append(f"branch separation <b>{s.separation_hz:.3g} Hz</b> ({s.separation_sigma:.2g} sigma of the noise)")
    if s.margin_m is not None:
        parts.append(f"margin to touching <b>{d.length(s.margin_m)}</b> (simulated true gap)")
    if not parts:
        return ""
    return (
        f'<div data-testid="sweep-metrics" data-sweep="{html.escape(s.sweep_id)}" style="font-size:0.9em">'
        f"{html.escape(s.sweep_id)}: {' &middot; '.join(parts)}</div>"
    )


class SweepsPanel:
    def __init__(self, tab: Tab, curve: ForceCurve):
        self._tab = tab
        self._curve = curve
        gui = tab.gui
        self._omega = gui.add_number("omega (rad/s)", 0.5, min=0.01, max=100.0, step=0.1, hint="angular frequency")
        self._amplitude = gui.add_number("Amplitude (nm)", 50.0, min=1.0, max=1500.0, step=1.0)
        self._cycles = gui.add_number("Cycles", 2, min=1, max=50, step=1)
        # what "Start sweep" will send, as this server holds it: a typed value travels from the browser on its own
        # (a throttled sender), so the operator, and a test, sees it arrived before starting
        self._request = gui.add_html("")
        for number in (self._omega, self._amplitude, self._cycles):
            number.on_update(lambda _: self._show_request())
        self._show_request()
        self._start = gui.add_button("Start sweep", icon=viser.Icon.WAVE_SINE)
        self._start.on_click(lambda _: self._submit())
        self._recorded = gui.add_dropdown("Recorded", (NO_SWEEPS,), hint="sweeps stored by the backend, newest first")
        self._show = gui.add_button("Show curve", icon=viser.Icon.CHART_LINE)
        self._download = gui.add_button("Download CSV", icon=viser.Icon.FILE_DOWNLOAD)
        self._info = gui.add_html("")
        self._show.on_click(lambda _: tab.background("Show curve", self._show_recorded))
        self._download.on_click(self._on_download)
        self._ids: dict[str, str] = {}  # dropdown label -> sweep id
        self._summaries: dict[str, SweepSummary] = {}
        self._shown_version = -1
        self._generation = -1
        self._showing_recorded: str | None = None
        self._finished: str | None = None  # a sweep that ended: its stored curve replaces the live one

    # --- starting a sweep ---
    def _show_request(self) -> None:
        # the values as _submit sends them (whole cycles)
        omega, amp, cycles = float(self._omega.value), float(self._amplitude.value), int(self._cycles.value)
        self._request.content = (
            f'<div data-testid="sweep-request" data-omega-rad-s="{omega:g}" data-amplitude-nm="{amp:g}" '
            f'data-cycles="{cycles}" style="font-size:0.85em">Start sends: {omega:g} rad/s, {amp:g} nm, '
            f"{cycles} cycles</div>"
        )

    def _submit(self) -> None:
        try:
            req = SweepRequest(
                omega_rad_s=float(self._omega.value),
                amplitude_m=float(self._amplitude.value) * 1e-9,
                cycles=int(self._cycles.value),
            )
        except ValidationError as exc:
            problems = "; ".join(
                f"{d.FIELD_LABELS.get(str(e['loc'][0]), e['loc'][0]) if e['loc'] else 'sweep'}: {e['msg']}"
                for e in exc.errors()
            )
            self._tab.error(f"Start sweep: invalid value: {problems}.")
            return
        self._tab.control("Start sweep", lambda: self._start_sweep(req))

    async def _start_sweep(self, req: SweepRequest) -> None:
        sweep_id = await self._tab.backend.start_sweep(self._tab.session, req)
        self._showing_recorded = None
        self._tab.notify("Sweep started", f"{sweep_id}: {req.cycles} cycle(s) at {req.omega_rad_s:g} rad/s.", "teal", 4)

    # --- recorded sweeps ---
    def set_sweeps(self, sweeps: list[SweepSummary]) -> None:
        """The backend's list (newest first), refreshed by the app."""
        labels = [sweep_label(s) for s in sweeps]
        self._ids = {label: s.sweep_id for label, s in zip(labels, sweeps)}
        self._summaries = {s.sweep_id: s for s in sweeps}
        options = tuple(labels) or (NO_SWEEPS,)
        if tuple(self._recorded.options) != options:
            current = self._recorded.value
            keep = next((lab for lab in labels if self._ids[lab] == self._ids.get(current)), None)
            self._recorded.options = options
            self._recorded.value = keep or options[0]
        self._info.content = self._info_html()
        finished = self._summaries.get(self._finished or "")
        if finished is not None and finished.state != "running":  # listed with its verdict: stored to the end
            self._finished = None
            if finished.n_samples:
                self._tab.background("Show curve", lambda: self._show_recorded(finished.sweep_id))

    def sweep_finished(self, sweep_id: str) -> None:
        """A sweep ended: once the backend lists it, its stored curve and metrics stay on the chart."""
        self._finished = sweep_id

    def _selected(self) -> str | None:
        return self._ids.get(self._recorded.value)

    def _info_html(self) -> str:
        s = self._summaries.get(self._selected() or "")
        if s is None:
            return ""
        slope = f", steepest slope {s.max_slope_hz_per_m:.3g} Hz/m" if s.max_slope_hz_per_m is not None else ""
        msg = f" ({html.escape(s.message)})" if s.message else ""
        return (
            f'<div data-testid="sweep-info" style="font-size:0.85em">{html.escape(s.sweep_id)}: {s.state}{msg}, '
            f"{s.n_samples} samples{slope}</div>"
        )

    def _on_download(self, event: viser.GuiEvent) -> None:
        sweep_id, client = self._selected(), event.client
        if sweep_id is None or client is None:
            self._tab.error("Download CSV: no recorded sweep is selected.")
            return

        async def download() -> None:
            data = await self._tab.backend.sweep_csv(sweep_id)
            # this tab only; saved at once (the browser's download), no link to click
            client.send_file_download(f"{sweep_id}.csv", data, save_immediately=True)

        self._tab.background("Download CSV", download)

    async def _show_recorded(self, sweep_id: str | None = None) -> None:
        sweep_id = sweep_id or self._selected()
        if sweep_id is None:
            return
        text = (await self._tab.backend.sweep_csv(sweep_id)).decode(errors="replace")
        try:
            x, a, r = await asyncio.to_thread(recorded_curves, text)
        except SweepCSVError as exc:  # a backend of another version, a proxy's error page: say what came
            self._tab.error(f"Show curve: the backend's CSV of {sweep_id} cannot be drawn: {exc}")
            return
        if x.size >= 2:
            self._curve.show(x, a, r)
        self._showing_recorded = sweep_id
        self._curve.label_recorded(sweep_id, x.size, self._summaries.get(sweep_id))

    # --- every tick ---
    def refresh(self) -> None:
        can = self._tab.availability()
        self._start.disabled = not can.sweep
        has = self._selected() is not None
        self._download.disabled = not has
        self._show.disabled = not has
        trace = self._tab.model.trace
        if trace.generation != self._generation:  # a new recording: back to the live curve
            self._generation, self._showing_recorded = trace.generation, None
            self._curve.clear_metrics()
        if self._showing_recorded is not None or trace.version == self._shown_version:
            return
        self._shown_version = trace.version
        x, a, r = trace.curves()
        if x.size >= 2:
            self._curve.show(x, a, r)
        self._curve.label_live(trace.label, trace.n_samples)


def add_force_curve(tab: Tab) -> ForceCurve:
    return ForceCurve(tab)


def add_sweeps_panel(tab: Tab, curve: ForceCurve) -> SweepsPanel:
    return SweepsPanel(tab, curve)
