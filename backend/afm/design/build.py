"""From a design spec to a design document: the whole hybrid controller.

``run_design`` synthesises controllers 1 and 2 (Fig. 8 loop), the bumpless
compensators Cp1/Cp2 (model 23), the force PID (Fig. 20b) and the
H-infinity baseline, analyses each on every grid model and returns them as
a :class:`~afm.design.hybrid.HybridController`, whose ``to_document()`` is
the :class:`DesignDocument` (SI units, JSON-ready).
"""

from __future__ import annotations

import dataclasses
import importlib
import multiprocessing

import numpy as np

import afm
from afm.analysis.implementation import (
    MAX_DELAY_SAMPLES,
    delay_line_refusal,
    delay_line_samples,
    implemented_loop_radius,
)
from afm.analysis.margins import stability_margins
from afm.analysis.specs import SpecCheck, check_specs
from afm.analysis.step import StepAnalysis, step_analysis
from afm.children import ForkedCall, Progress, can_fork, forked_call
from afm.design.hybrid import HybridController
from afm.errors import SpecError
from afm.model.actuator import ActuatorFile, load_actuator, load_named_actuator, parse_actuator
from afm.model.controller import Controller
from afm.model.grid import box_corners, find_in, model_grid
from afm.model.plant import ModelSet, PlantModel, actuator_model
from afm.synthesis.compensator import Compensator, design_compensator
from afm.synthesis.esa import GainSolution
from afm.synthesis.hinf import hinf_controller
from afm.synthesis.pid import tune_force_pid
from afm.synthesis.robustify import HORIZON_FACTOR, ControllerResult, synthesize_controller
from afm_shared.schemas import (
    DESIGN_FORMAT,
    AnalysisSummaryDoc,
    AssignmentDoc,
    CompensatorDoc,
    ControllerDoc,
    ControllerSpec,
    DesignDocument,
    DesignSpec,
    ForcePIDDoc,
    GainSolutionDoc,
    GridModelDoc,
    IterationDoc,
    ModelMetricsDoc,
    ModelRef,
    PerformanceSpec,
)


def _pairs(values) -> list[tuple[float, float]]:
    return [(float(complex(v).real), float(complex(v).imag)) for v in values]


def _with_conjugates(poles) -> list[complex]:
    out = []
    for p in poles:
        p = complex(p)
        out.append(p)
        if p.imag != 0:
            out.append(p.conjugate())
    return out


def _fmt(x: float | None, scale: float = 1.0, digits: int = 2) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{x * scale:.{digits}f}"


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def spec_actuator(spec: DesignSpec) -> ActuatorFile:
    """The actuator model a spec designs on: inline, a shipped one by name, a file, or the bundled default.

    The inline model (``actuator_model``) is validated as :func:`load_actuator`
    validates a file. ``actuator_file`` is read as given (the command line
    resolves it against the spec file; the service refuses it).

    Raises
    ------
    ModelFileError
        The model is invalid, unknown or unreadable; the message names the field.
    """
    if spec.actuator_model is not None:
        return parse_actuator(spec.actuator_model, source="actuator_model")
    if spec.actuator_name is not None:
        return load_named_actuator(spec.actuator_name)
    return load_actuator(spec.actuator_file)


def margin_models(params: ActuatorFile, cspec: ControllerSpec) -> ModelSet | None:
    """The models beyond the box a robustified controller must also be stable on (``stability_margin``)."""
    return box_corners(params, cspec.stability_margin) if cspec.stability_margin > 0 else None


def check_implementation(spec: DesignSpec, params: ActuatorFile) -> None:
    """Refuse, before any synthesis, a spec whose implemented-loop check could not be built.

    With ``check_true_delay`` every candidate is closed in discrete time with
    the true delay of each model, the grid's and the margin's: the longest
    delay must fit the check's delay line at the sample rate
    (:data:`afm.analysis.implementation.MAX_DELAY_SAMPLES`).

    Raises
    ------
    SpecError
        Naming the controller, the delay and the rate.
    """
    impl = spec.implementation
    if not impl.check_true_delay:
        return
    dt = 1.0 / impl.sample_rate_hz
    for name in ("c1", "c2"):
        margin = margin_models(params, getattr(spec, name))
        longest = params.delay_s.max if margin is None else max(params.delay_s.max, float(margin.delay_s.max()))
        if delay_line_samples(longest, dt) > MAX_DELAY_SAMPLES:
            why = delay_line_refusal(longest, dt)
            if longest > params.delay_s.max:
                why += f" (the stability margin widens the box's {params.delay_s.max * 1e3:g} ms to this delay)"
            raise SpecError(f"{name}: {why}")


def resolve_model(params: ActuatorFile, ref: ModelRef | None) -> PlantModel:
    """The model at an explicit point of the box (a spec's ``nominal`` or block model).

    ``None`` (a spec that gives no ``nominal``): the model file's own nominal.
    """
    if ref is None:
        ref = ModelRef.model_validate(params.nominal.model_dump())
    if ref.actuator is not None:
        if ref.actuator > len(params.actuators):
            raise SpecError(f"actuator {ref.actuator} does not exist: the model file lists {len(params.actuators)}")
        f1 = params.actuators[ref.actuator - 1].fundamental_hz
    else:
        f1 = ref.fundamental_hz
    return actuator_model(params, f1, ref.static_gain_m_per_v, ref.delay_s, actuator=ref.actuator)


def model_doc(m: PlantModel, index: int | None) -> GridModelDoc:
    return GridModelDoc(
        index=index,
        actuator=m.actuator,
        fundamental_hz=m.fundamental_hz,
        static_gain_m_per_v=m.static_gain_m_per_v,
        delay_s=m.delay_s,
        A=m.A.tolist(),
        B=m.B.tolist(),
        C=m.C.tolist(),
    )


def analyse(grid: ModelSet, ctl: Controller, pspec: PerformanceSpec, n_steps: int, implementation_dt: float | None):
    """Step analysis, implemented-loop check, spec verdicts and margins of one controller on every model."""
    rad = implemented_loop_radius(grid, ctl, implementation_dt) if implementation_dt is not None else None
    an = step_analysis(
        grid,
        ctl,
        horizon_s=HORIZON_FACTOR * pspec.settling_time_max_s,
        n_steps=n_steps,
        step_m=pspec.step_m,
        band=pspec.settling_band,
    )
    return an, check_specs(an, pspec, rad), stability_margins(grid, ctl)


def _metrics_docs(an: StepAnalysis, chk: SpecCheck, margins) -> list[ModelMetricsDoc]:
    gm, pm, _ = margins
    docs = []
    for i in range(an.n_models):
        st = bool(an.stable[i])
        docs.append(
            ModelMetricsDoc(
                model_index=i,
                stable=st,
                max_real_pole_rad_s=float(an.max_real_pole[i]),
                overshoot_pct=float(an.overshoot_pct[i]) if st else None,
                settling_time_s=_finite_or_none(an.settling_time_s[i]) if st else None,
                static_error=float(an.static_error[i]) if st else None,
                peak_u_v=float(an.peak_u_v[i]) if st else None,
                gain_margin_db=_finite_or_none(gm[i]) if st else None,
                phase_margin_deg=_finite_or_none(pm[i]) if st else None,
                implemented_radius=None if chk.implemented_radius is None else float(chk.implemented_radius[i]),
                passes=bool(chk.passes[i]),
                violations=chk.reasons[i],
                closed_loop_poles=_pairs(np.sort_complex(an.poles[i])),
            )
        )
    return docs


def _summary_doc(an: StepAnalysis, chk: SpecCheck, margins) -> AnalysisSummaryDoc:
    gm, pm, _ = margins
    s = an.stable

    def worst(a):
        v = a[s]
        return float(np.max(v)) if v.size and np.all(np.isfinite(v)) else (None if not v.size else float("inf"))

    return AnalysisSummaryDoc(
        n_models=an.n_models,
        n_stable=an.n_stable,
        n_implemented_stable=None if chk.implemented_radius is None else int(np.sum(chk.implemented_radius < 1)),
        n_pass=chk.n_pass,
        worst_overshoot_pct=worst(an.overshoot_pct),
        worst_settling_time_s=None
        if not s.any() or not np.all(np.isfinite(an.settling_time_s[s]))
        else float(an.settling_time_s[s].max()),
        worst_static_error=worst(an.static_error),
        worst_peak_u_v=worst(an.peak_u_v),
        min_gain_margin_db=float(np.min(gm[s])) if s.any() and np.isfinite(gm[s]).any() else None,
        min_phase_margin_deg=float(np.nanmin(pm[s])) if s.any() and np.isfinite(pm[s]).any() else None,
        settling_band=an.band,
        step_m=an.step_m,
    )


def _gain_doc(sol: GainSolution) -> GainSolutionDoc:
    return GainSolutionDoc(
        n_constraints=sol.n_constraints,
        n_gains=sol.n_gains,
        rank=sol.rank,
        cond_scaled=float(sol.cond_scaled),
        residual=float(sol.residual),
        k_norm=sol.k_norm,
        dropped=list(sol.dropped),
    )


def _matrices(ctl: Controller) -> dict:
    return dict(
        Bcu=None if ctl.Bcu is None else ctl.Bcu.tolist(),
        order=ctl.order,
        Ac=ctl.Ac.tolist(),
        Bcy=ctl.Bcy.tolist(),
        Bcr=ctl.Bcr.tolist(),
        Cc=ctl.Cc.tolist(),
        Dcy=ctl.Dcy.tolist(),
        Dcr=ctl.Dcr.tolist(),
    )


def esa_controller_doc(
    res: ControllerResult,
    grid: ModelSet,
    nominal: PlantModel,
    pspec: PerformanceSpec,
    n_steps: int,
    implementation_dt: float | None,
) -> tuple[ControllerDoc, StepAnalysis]:
    an, chk, margins = analyse(grid, res.controller, pspec, n_steps, implementation_dt)
    history = []
    for h in res.history:
        history.append(
            IterationDoc(
                iteration=h.iteration,
                model_index=-1 if h.block.model_index is None else h.block.model_index,
                reason=h.block.reason,
                assigned=_pairs(_with_conjugates(h.poles[-1][0])),
                observers=_pairs(_with_conjugates(h.poles[-1][1])),
                order=h.controller.order,
                n_unstable=int((~h.analysis.stable).sum()),
                n_pass=h.n_pass,
                score=float(min(h.score, 1e300)),
                worst_model_index=h.worst_index,
                worst_reason=h.worst_reason,
                search_evaluations=h.evaluations,
                gain_solution=_gain_doc(h.solution),
            )
        )
    assigned = [
        AssignmentDoc(model_index=b.model_index, model_label=b.model.label(), poles=_pairs(_with_conjugates(p)))
        for b, (p, _) in zip(res.blocks, res.poles)
    ]
    observers = [
        AssignmentDoc(model_index=b.model_index, model_label=b.model.label(), poles=_pairs(_with_conjugates(o)))
        for b, (_, o) in zip(res.blocks, res.poles)
    ]
    doc = ControllerDoc(
        name=res.name,
        kind="esa",
        **_matrices(res.controller),
        nominal=model_doc(nominal, nominal.index),
        assigned=assigned,
        observers=observers,
        gain_solution=_gain_doc(res.solution),
        history=history,
        meets_specs=chk.n_pass == len(grid),
        report=res.report,
        analysis=_metrics_docs(an, chk, margins),
        summary=_summary_doc(an, chk, margins),
    )
    return doc, an


def compensator_doc(cp: Compensator, ctl: Controller) -> CompensatorDoc:
    poles = np.sort_complex(np.linalg.eigvals(cp.tracking_loop(ctl)))
    return CompensatorDoc(
        name=cp.name, drives=cp.drives, poles=list(cp.poles), ky=cp.ky, ki=cp.ki, closed_loop_poles=_pairs(poles)
    )


def _controller_line(doc: ControllerDoc) -> str:
    s = doc.summary
    first = doc.history[0] if doc.history else None
    parts = [f"{doc.name}: order {doc.order}"]
    if first is not None:
        parts.append(f"{len(doc.history)} iteration(s); first synthesis {first.n_unstable}/{s.n_models} unstable")
    parts.append(f"final {s.n_pass}/{s.n_models} meet the specs, {s.n_stable}/{s.n_models} stable")
    parts.append(f"worst overshoot {_fmt(s.worst_overshoot_pct)} %")
    parts.append(f"settling {_fmt(s.worst_settling_time_s, 1e3)} ms ({s.settling_band * 100:g} % band)")
    parts.append(f"peak |U| {_fmt(s.worst_peak_u_v, 1, 1)} V for {s.step_m * 1e9:g} nm")
    parts.append(f"min GM {_fmt(s.min_gain_margin_db, 1, 1)} dB, min PM {_fmt(s.min_phase_margin_deg, 1, 1)} deg")
    if doc.gain_solution is not None:
        parts.append(f"cond {doc.gain_solution.cond_scaled:.3g}")
    return "; ".join(parts)


def hinf_baseline(
    spec: DesignSpec, nominal: PlantModel, grid: ModelSet, implementation_dt: float | None
) -> tuple[ControllerDoc | None, Controller | None, str]:
    """The H-infinity baseline on c2's nominal model, analysed against c2's specs on every model.

    Returns its document, its controller and its summary line (both None and "disabled" when the
    spec disables it).
    """
    if not spec.hinf.enabled:
        return None, None, "H-infinity baseline: disabled"
    hctl, gamma = hinf_controller(nominal, spec.hinf)
    an, chk, margins = analyse(grid, hctl, spec.c2.specs, spec.analysis_steps, implementation_dt)
    report = (
        f"hinf: order {hctl.order} (gamma {gamma:.3g}) against the c2 specs: {chk.n_pass}/{len(grid)} meet "
        f"them, {an.n_stable}/{len(grid)} stable"
    )
    doc = ControllerDoc(
        name="hinf",
        kind="hinf",
        **_matrices(hctl),
        nominal=model_doc(nominal, nominal.index),
        meets_specs=chk.n_pass == len(grid),
        report=report,
        analysis=_metrics_docs(an, chk, margins),
        summary=_summary_doc(an, chk, margins),
    )
    return doc, hctl, _controller_line(doc) + f" (gamma {gamma:.3g}; static error allowed by the weights)"


class _BothProgress:
    """The progress of c1 and c2 synthesised side by side, as one: how far each is in its span, summed."""

    def __init__(self, progress: Progress | None, spans: dict[str, tuple[float, float]]):
        self._progress, self._spans = progress, spans
        self._done = dict.fromkeys(spans, 0.0)

    def _report(self, name: str, fraction: float, message: str) -> None:
        self._done[name] = max(self._done[name], fraction - self._spans[name][0])
        if self._progress:
            self._progress(self._spans["c1"][0] + sum(self._done.values()), message)

    def c2(self, fraction: float, message: str) -> None:
        self._report("c2", fraction, message)

    def c1_relaying(self, c2: ForkedCall) -> Progress:
        """c1's progress callable, which passes on c2's at every call (the pipe from c2 is emptied as it goes)."""

        def c1(fraction: float, message: str) -> None:
            c2.relay()
            self._report("c1", fraction, message)

        return c1


def run_design(spec: DesignSpec, *, workers: int = 1, progress: Progress | None = None) -> HybridController:
    """Synthesise and analyse the complete hybrid controller described by ``spec``.

    Parameters
    ----------
    spec : DesignSpec
        e.g. :func:`afm.design.spec.load_preset` ``("paper")``.
    workers : int
        Processes scoring the pole searches' candidates, forked from this one
        (:func:`afm.synthesis.robustify.scoring_map`); with two or more, c2 is synthesised
        in a forked process beside c1 and they share them, and the process whose search ends
        first makes the H-infinity baseline while the other's goes on. The result does not
        depend on it.
    progress : callable(fraction, message), optional

    Returns
    -------
    HybridController
        The controllers, compensators, PID and baseline as objects;
        ``.to_document()`` is the design document (spec, analysis on every
        model, search history) that ``save_design`` writes.
    """
    params = spec_actuator(spec)
    check_implementation(spec, params)
    grid = model_grid(params)

    def index_of(m: PlantModel) -> int | None:
        return find_in(grid, m.fundamental_hz, m.static_gain_m_per_v, m.delay_s)

    impl = spec.implementation
    impl_dt = 1.0 / impl.sample_rate_hz if impl.check_true_delay else None
    spans = {"c1": (0.0, 0.3), "c2": (0.3, 0.85)}
    nominals = {}
    for name in ("c1", "c2"):
        nom = resolve_model(params, getattr(spec, name).nominal)
        nominals[name] = dataclasses.replace(nom, index=index_of(nom))

    def synthesis(name: str, scoring: int, report: Progress | None) -> tuple[ControllerDoc, Controller]:
        cspec, nom = getattr(spec, name), nominals[name]
        res = synthesize_controller(
            name,
            cspec,
            grid,
            nom,
            nom.index,
            analysis_steps=spec.analysis_steps,
            workers=scoring,
            progress=report,
            progress_span=spans[name],
            resolve=lambda ref: resolve_model(params, ref),
            compensator_poles=spec.compensators.poles,
            implementation_dt=impl_dt,
            margin_models=margin_models(params, cspec),
        )
        doc, _ = esa_controller_doc(res, grid, nom, cspec.specs, spec.analysis_steps, impl_dt)
        return doc, res.controller

    docs: dict[str, ControllerDoc] = {}
    ctls: dict[str, Controller] = {}
    hinf: tuple[ControllerDoc | None, Controller | None, str] | None = None
    if workers >= 2 and can_fork():
        # c1 and c2 are independent until the compensators: c2 is synthesised in a forked process beside
        # this one, the scoring processes shared between them. A search's generation waits for its slowest
        # candidate; two searches side by side fill each other's waits (README, Benchmarks). The baseline
        # needs neither controller: the process whose search ends first makes it, while the other's goes on
        both = _BothProgress(progress, spans)
        baseline_claim = multiprocessing.get_context("fork").Lock()  # taken once, by the first to be done

        def then_baseline(name: str, scoring: int, report: Progress):
            out = synthesis(name, scoring, report)
            if not baseline_claim.acquire(block=False):
                if name == "c1":  # the force PID needs python-control (1 s to import): while c2's process works
                    importlib.import_module("control")
                return (*out, None)
            if spec.hinf.enabled:
                report(spans[name][1], f"H-infinity baseline, beside the synthesis of {'c2' if name == 'c1' else 'c1'}")
            return (*out, hinf_baseline(spec, nominals["c2"], grid, impl_dt))

        with forked_call(
            lambda report: then_baseline("c2", workers // 2, report), both.c2, "synthesising c2", "afm-design-c2"
        ) as c2:
            docs["c1"], ctls["c1"], hinf = then_baseline("c1", workers - workers // 2, both.c1_relaying(c2))
            docs["c2"], ctls["c2"], c2_baseline = c2.result()
            hinf = hinf or c2_baseline
    else:
        for name in ("c1", "c2"):
            docs[name], ctls[name] = synthesis(name, workers, progress)
    if progress:
        progress(0.86, "compensators Cp1, Cp2")
    cp1 = design_compensator(ctls["c2"], spec.compensators.poles, name="Cp1", drives="c2")
    cp2 = design_compensator(ctls["c1"], spec.compensators.poles, name="Cp2", drives="c1")
    if progress:
        progress(0.88, "force PID")
    fp = spec.force_pid
    pid = tune_force_pid(
        ctls["c2"],
        nominals["c2"],
        fp.slope_hz_per_m,
        response_time_target_s=fp.response_time_target_s,
        response_time_min_s=fp.response_time_min_s,
        phase_margin_deg=fp.phase_margin_deg,
    )
    if hinf is None:
        if progress and spec.hinf.enabled:
            progress(0.9, "H-infinity baseline")
        hinf = hinf_baseline(spec, nominals["c2"], grid, impl_dt)
    hinf_doc, hctl, hinf_line = hinf
    summary = [
        f"design {spec.name!r} on {len(grid)} models of {params.name}",
        _controller_line(docs["c1"]),
        _controller_line(docs["c2"]),
        *[
            f"{cp.name} (drives {cp.drives} while offline): poles {cp.poles[0]:g}, {cp.poles[1]:g} rad/s; "
            f"ky = {cp.ky:.4g}, ki = {cp.ki:.4g} 1/s"
            for cp in (cp1, cp2)
        ],
        f"force PID on slope {pid.slope_hz_per_m:.3g} Hz/m: kp = {pid.kp_m_per_hz:.3g} m/Hz, "
        f"ki = {pid.ki_m_per_hz_s:.3g} m/(Hz s), PM {pid.phase_margin_deg:.1f} deg, "
        f"response time {pid.response_time_s:.3f} s (5 % settling)",
        hinf_line,
    ]
    if progress:
        progress(1.0, "done")
    doc = DesignDocument(
        format=DESIGN_FORMAT,
        name=spec.name,
        generator=f"afm {afm.__version__}",
        spec=spec,
        actuator=params,
        models=[model_doc(m, i) for i, m in enumerate(grid)],
        c1=docs["c1"],
        c2=docs["c2"],
        hinf=hinf_doc,
        compensators=[compensator_doc(cp1, ctls["c2"]), compensator_doc(cp2, ctls["c1"])],
        force_pid=ForcePIDDoc(**pid.__dict__),
        summary=summary,
    )
    return HybridController(
        c1=ctls["c1"], c2=ctls["c2"], compensators={"c2": cp1, "c1": cp2}, force_pid=pid, hinf=hctl, document=doc
    )
