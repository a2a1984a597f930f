"""Designs: synthesise the paper preset or an edited spec, follow the job, inspect and load the result.

A synthesis is a backend job (``POST /api/designs``) followed here by
polling ``GET /api/jobs/{id}`` into a progress bar. A design is shown from
its document (``GET /api/designs/{id}``): per-model pass/fail against the
specs, the order of each controller, the H-infinity comparison, the
closed-loop pole map and the 90 normalised step responses (recomputed
from the matrices, :mod:`afm_ui.analysis`). "Load into live loop" makes it
the loop's design (only with the tip retracted).
"""

from __future__ import annotations

import asyncio
import html
import json

import numpy as np
import viser
import viser.uplot as up

from afm_shared.schemas import ControllerDoc, DesignDocument, DesignSummary

from .. import display as d
from ..analysis import controller_horizon, pole_map, step_responses
from ..tab import Tab

NO_DESIGNS = "(no designs)"
POLL_S = 0.3
_PASS, _FAIL = "rgba(28,126,214,0.45)", "rgba(224,49,49,0.8)"
_POLE_COLOURS = {"c1": d.BLUE, "c2": d.ORANGE, "hinf": d.GREY}


def design_label(s: DesignSummary) -> str:
    verdict = "meets specs" if s.meets_specs else "misses specs"
    return f"{s.name} ({s.design_id}): c1 order {s.c1_order}, c2 order {s.c2_order}, {verdict}"


def json_error(text: str) -> str | None:
    """Why ``text`` is not a JSON object, in words, or None if it is one."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        return f"the spec is not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})"
    if not isinstance(value, dict):
        return "the spec must be a JSON object ({...})"
    return None


class DesignsPanel:
    def __init__(self, tab: Tab):
        self._tab = tab
        gui = tab.gui
        self._preset = gui.add_button("Synthesise paper preset", icon=viser.Icon.CPU)
        self._spec = gui.add_text("Spec (JSON)", "", multiline=True, hint="a design spec (format afm-spec/1)")
        # how much of the spec this server holds (a typed text travels from the browser on its own, throttled)
        self._typed = gui.add_html("")
        self._spec.on_update(lambda _: self._show_typed())
        self._edit = gui.add_button("Edit spec of the selected design")
        self._submit_spec = gui.add_button("Synthesise this spec", icon=viser.Icon.CPU)
        self._progress = gui.add_progress_bar(0.0, visible=False)
        self._job = gui.add_html("")
        self._designs = gui.add_dropdown("Design", (NO_DESIGNS,), hint="stored designs")
        self._load_button = gui.add_button("Load into live loop", icon=viser.Icon.UPLOAD)
        self._loaded = gui.add_html("")
        self._result = gui.add_folder("Result", expand_by_default=True)
        self._result_handles: list = []
        self._ids: dict[str, str] = {}
        self._docs: dict[str, DesignDocument] = {}
        self._shown: str | None = None
        self._following: str | None = None  # the job this tab follows

        self._preset.on_click(lambda _: tab.control("Synthesise", lambda: self.start_job(preset="paper")))
        self._submit_spec.on_click(lambda _: self._submit_edited())
        self._edit.on_click(lambda _: tab.background("Edit spec", self._fill_spec))
        self._load_button.on_click(lambda _: self._load_selected())
        self._designs.on_update(self._on_select)

    def _show_typed(self) -> None:
        n = len(self._spec.value)
        self._typed.content = (
            f'<div data-testid="spec-typed" data-chars="{n}" style="font-size:0.85em">'
            f"Synthesise sends {n} characters</div>"
            if n
            else ""
        )

    # --- jobs ---
    def _submit_edited(self) -> None:
        text = self._spec.value
        problem = json_error(text)
        if problem is not None:
            self._tab.error(f"Synthesise: {problem}.")
            return
        spec = json.loads(text)
        self._tab.control("Synthesise", lambda: self.start_job(spec=spec))

    async def start_job(self, *, preset: str | None = None, spec: dict | None = None) -> None:
        """Submit a design job and follow it here (the Commissioning tab submits its design on the identified stage)."""
        job_id = await self._tab.backend.submit_design(self._tab.session, preset=preset, spec=spec)
        self._following = job_id
        self._tab.background("Design job", lambda: self._follow(job_id))

    async def _follow(self, job_id: str) -> None:
        tab = self._tab
        self._progress.visible = True
        self._progress.color = "blue"
        while True:
            job = await tab.backend.job(job_id)
            self._progress.value = round(100 * job.progress, 1)
            self._progress.animated = job.state in ("queued", "running")
            self._job.content = (
                f'<div data-testid="job" data-state="{job.state}" style="font-size:0.85em">Job {html.escape(job_id)}: '
                f"{job.state}, {100 * job.progress:.0f} % &middot; {html.escape(job.message)}</div>"
            )
            if job.state not in ("queued", "running"):
                break
            await asyncio.sleep(POLL_S)
        if job.state == "done" and job.result_id:
            self._progress.color = "green"
            self.set_designs(await tab.backend.designs(), select=job.result_id)
            await self._show(job.result_id)
            doc = self._docs[job.result_id]
            verdict = "meets every spec" if doc.c1.meets_specs and doc.c2.meets_specs else "misses a spec"
            tab.notify("Design ready", f"{doc.name} ({job.result_id}) {verdict}.", "green", 6.0)
        else:
            self._progress.color = "red"
            tab.error(f"Design job {job_id} {job.state}: {job.message}")

    # --- the list and the selection ---
    def set_designs(self, designs: list[DesignSummary], select: str | None = None) -> None:
        labels = [design_label(s) for s in designs]
        self._ids = {label: s.design_id for label, s in zip(labels, designs)}
        options = tuple(labels) or (NO_DESIGNS,)
        want = select or self._ids.get(self._designs.value)
        if tuple(self._designs.options) != options:
            self._designs.options = options
        pick = next((lab for lab in labels if self._ids[lab] == want), options[0])
        self._designs.value = pick

    def _selected(self) -> str | None:
        return self._ids.get(self._designs.value)

    def _on_select(self, event: viser.GuiEvent) -> None:
        design_id = self._selected()
        if event.client is not None and design_id is not None:
            self._tab.background("Show design", lambda: self._show(design_id))

    async def _document(self, design_id: str) -> DesignDocument:
        if design_id not in self._docs:  # documents never change: an id is one design forever
            self._docs[design_id] = await self._tab.backend.design(design_id)
        return self._docs[design_id]

    async def _fill_spec(self) -> None:
        design_id = self._selected()
        if design_id is None:
            return
        doc = await self._document(design_id)
        self._spec.value = json.dumps(doc.spec.model_dump(mode="json"), indent=1)
        self._show_typed()

    def _load_selected(self) -> None:
        design_id = self._selected()
        if design_id is None:
            self._tab.error("Load into live loop: no design is selected.")
            return
        self._tab.background("Load into live loop", lambda: self._confirm_load(design_id))

    async def _confirm_load(self, design_id: str) -> None:
        """Load at once a design that meets its specs; ask first for one that does not."""
        doc = await self._document(design_id)
        failing = {name: c.summary for name, c in (("c1", doc.c1), ("c2", doc.c2)) if not c.meets_specs}
        if not failing:
            self._tab.control("Load into live loop", lambda: self._send_load(design_id))
            return
        words = "; ".join(
            f"{name} meets the specs on {s.n_pass}/{s.n_models} models, is stable on {s.n_stable}"
            for name, s in failing.items()
        )
        with self._tab.gui.add_modal("Load a design that misses its specs?") as modal:
            self._tab.gui.add_html(
                f'<div data-testid="load-warning" style="color:{d.RED}">Design {html.escape(design_id)}: '
                f"{words}. The loop may be unstable with the tip near the sample.</div>"
            )
            anyway = self._tab.gui.add_button("Load anyway", color="red")
            cancel = self._tab.gui.add_button("Cancel")

        def decide(load: bool) -> None:
            modal.close()
            if load:
                self._tab.control("Load into live loop", lambda: self._send_load(design_id))

        anyway.on_click(lambda _: decide(True))
        cancel.on_click(lambda _: decide(False))

    async def _send_load(self, design_id: str) -> None:
        await self._tab.backend.load_design(self._tab.session, design_id)
        self._tab.notify("Design loaded", f"The live loop now runs design {design_id}.", "green", 5.0)

    # --- showing a design ---
    async def _show(self, design_id: str) -> None:
        doc = await self._document(design_id)
        figures = await asyncio.to_thread(design_figures, doc)
        for h in self._result_handles:
            h.remove()
        gui = self._tab.gui
        with self._result:
            handles = [gui.add_html(summary_html(doc, design_id))]
            x, series = figures["poles"]
            handles.append(
                gui.add_uplot(
                    data=(x, *series.values()),
                    series=(
                        up.Series(label="Re (rad/s)"),
                        *(
                            up.Series(
                                label=f"{name} poles",
                                stroke="rgba(0,0,0,0)",
                                points=up.Series_Points(
                                    show=True, size=4, stroke=_POLE_COLOURS[name], fill=_POLE_COLOURS[name]
                                ),
                            )
                            for name in series
                        ),
                    ),
                    title="Closed-loop poles, 90 models",
                    scales={
                        "x": up.Scale(time=False, distr=4, asinh=100),
                        "y": up.Scale(distr=4, asinh=100),
                    },
                    axes=(up.Axis(label="real part (rad/s, asinh scale)"), up.Axis(label="imag (rad/s)", size=60)),
                    height=220,
                )
            )
            for name, (t_ms, ys, passes) in figures["steps"].items():
                cdoc: ControllerDoc = getattr(doc, name)
                handles.append(
                    gui.add_uplot(
                        data=(t_ms, *ys),
                        series=(
                            up.Series(label="t (ms)"),
                            *(
                                up.Series(label=f"model {i}", stroke=_PASS if ok else _FAIL, width=1)
                                for i, ok in enumerate(passes)
                            ),
                        ),
                        title=f"{name}: normalised step responses ({cdoc.summary.n_pass}/{cdoc.summary.n_models} pass)",
                        scales={"x": up.Scale(time=False, auto=True), "y": up.Scale(auto=False, range=(-0.3, 1.5))},
                        axes=(up.Axis(label="time (ms)"), up.Axis(label="z / z ref", size=50)),
                        legend=up.Legend(show=False),
                        height=200,
                    )
                )
        self._result_handles = handles
        self._shown = design_id

    def refresh(self) -> None:
        can = self._tab.availability()
        self._preset.disabled = not can.synthesise
        self._submit_spec.disabled = not can.synthesise
        self._load_button.disabled = not (can.load_design and self._selected() is not None)
        st = self._tab.model.state
        if st is not None:
            name, design_id = html.escape(st.design_name or "-"), html.escape(st.design_id or "")
            self._loaded.content = (
                f'<div data-testid="loop-design" data-id="{design_id}" style="font-size:0.85em">'
                f"Live loop runs: <b>{name}</b> ({design_id or '-'})</div>"
            )

    @property
    def shown(self) -> str | None:
        return self._shown

    async def show_initial(self) -> None:
        """Show the selected design once the list is known (called by the app)."""
        if self._shown is None and self._selected() is not None:
            await self._show(self._selected())


def design_figures(doc: DesignDocument) -> dict:
    """Pole map and step-response series of a design (pure numpy: run off the loop)."""
    controllers = {"c1": doc.c1, "c2": doc.c2, **({"hinf": doc.hinf} if doc.hinf is not None else {})}
    # pole map: uPlot wants one sorted x shared by all series; NaN where a pole belongs to another controller
    res, ims = [], {}
    for name, cdoc in controllers.items():
        re, im, _ = pole_map(cdoc)
        res.append(re)
        ims[name] = im
    x = np.concatenate(res)
    order = np.argsort(x, kind="stable")
    series, start = {}, 0
    for name, re in zip(controllers, res):
        y = np.full(x.size, np.nan)
        y[start : start + re.size] = ims[name]
        series[name] = y[order]
        start += re.size
    steps = {}
    for name, cdoc in controllers.items():
        t, y = step_responses(doc.models, cdoc, controller_horizon(doc, name), 400)
        y = np.where(np.isfinite(y), np.clip(y, -0.3, 1.5), np.nan)  # unstable loops leave the frame
        steps[name] = (t * 1e3, list(y), [m.passes for m in cdoc.analysis])
    return {"poles": (x[order], series), "steps": steps}


def _ms(seconds: float | None) -> str:
    return "-" if seconds is None else f"{seconds * 1e3:.2f} ms"


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f} %"


def _db(value: float | None, unit: str) -> str:
    return "inf" if value is None else f"{value:.1f} {unit}"


def summary_html(doc: DesignDocument, design_id: str) -> str:
    """Orders, pass counts and worst cases of c1, c2 and the H-infinity baseline; a pass/fail cell per model."""
    rows = [("c1", doc.c1), ("c2", doc.c2)] + ([("H-infinity", doc.hinf)] if doc.hinf is not None else [])
    head = "".join(
        f"<th style='text-align:left;padding:0 4px'>{h}</th>"
        for h in ("", "order", "pass", "stable", "overshoot", "settling", "peak U", "GM", "PM")
    )
    body = ""
    for name, c in rows:
        s = c.summary
        colour = d.GREEN if s.n_pass == s.n_models else d.RED
        cells = (
            name,
            str(c.order),
            f"<span style='color:{colour};font-weight:600'>{s.n_pass}/{s.n_models}</span>",
            f"{s.n_stable}/{s.n_models}",
            _pct(s.worst_overshoot_pct),
            _ms(s.worst_settling_time_s),
            d.volts(s.worst_peak_u_v),
            _db(s.min_gain_margin_db, "dB"),
            _db(s.min_phase_margin_deg, "deg"),
        )
        body += "<tr>" + "".join(f"<td style='padding:0 4px'>{v}</td>" for v in cells) + "</tr>"
    grids = "".join(_pass_grid(name, c) for name, c in rows)
    specs = []
    for name in ("c1", "c2"):
        p = getattr(doc.spec, name).specs
        specs.append(
            f"{name}: overshoot &le; {p.overshoot_max_pct:g} %, settling ({p.settling_band * 100:g} %) &le; "
            f"{p.settling_time_max_s * 1e3:g} ms, |U| &le; {p.u_max_v:g} V for a {d.length(p.step_m)} step"
        )
    return (
        f'<div data-testid="design-summary" data-id="{html.escape(design_id)}" style="font-size:0.85em">'
        f"<b>{html.escape(doc.name)}</b> ({html.escape(design_id)}), {len(doc.models)} models"
        f"<div style='overflow-x:auto'><table style='border-collapse:collapse;margin:4px 0;font-size:0.95em'>"
        f"<tr>{head}</tr>{body}</table></div>"
        f"<div style='color:{d.GREY}'>specs: {'; '.join(specs)}. The H-infinity baseline is judged on c2's specs.</div>"
        f"{grids}</div>"
    )


def _pass_grid(name: str, c: ControllerDoc) -> str:
    cells = "".join(
        f"<span title='model {m.model_index}: "
        f"{html.escape('; '.join(m.violations) if m.violations else 'meets every spec', quote=True)}' "
        f"style='display:inline-block;width:7px;height:7px;margin:0 1px 1px 0;"
        f"background:{d.GREEN if m.passes else d.RED}'></span>"
        for m in c.analysis
    )
    return f"<div style='margin-top:3px'><span style='display:inline-block;width:75px'>{name}</span>{cells}</div>"


def add_designs_panel(tab: Tab) -> DesignsPanel:
    return DesignsPanel(tab)
