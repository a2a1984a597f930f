"""Robust hybrid control of an atomic force microscope Z actuator.

Implements Cailliez et al., "Robust Hybrid Control of an Atomic Force
Microscope for the Characterization of Interaction Force Regions at the
Nanoscale" (IEEE/ASME T-Mech). Sub-packages follow the data flow:

``afm.model``       the uncertain actuator model G(Delta), its 90-model grid, controllers
``afm.synthesis``   multimodel eigenstructure assignment, robustification,
                    compensators, PID tuning, H-infinity baseline
``afm.analysis``    batched closed-loop analysis (steps, margins)
``afm.design``      the design document: spec in, JSON out
``afm.simulation``  the simulated AFM: compiled hybrid loop, probe, PLL, crash guard
``afm.plans``   plans (experiment procedures as data) and the supervisor that runs them
``afm.targets``     the live loop: simulated, emulated, or a board over the wire
``afm.service``     the FastAPI backend

The four functions below are the short way in for a notebook: synthesise
a design, analyse a controller, simulate a plan, sweep a force curve
(``synthesise``, not ``design``: :mod:`afm.design` is the sub-package).
Each takes and returns the product's own objects
(:class:`afm.design.HybridController` or its
:class:`~afm_shared.schemas.DesignDocument`, :class:`afm.model.Controller`,
:class:`afm.model.ModelSet`, the run's records and summary); the
sub-packages have the rest (``examples/notebook.py`` walks through them).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

import afm.blas_threads  # noqa: F401  (first: a script that imports afm before numpy gets one BLAS thread too)

__version__ = "0.1.0"

if TYPE_CHECKING:  # the heavy imports happen in the functions: ``import afm`` stays instant
    from afm.analysis.step import StepAnalysis
    from afm.design.hybrid import HybridController
    from afm.model import Controller, ModelSet, PlantModel
    from afm.plans.plan import Plan
    from afm.plans.supervisor import RunResult
    from afm.simulation.config import SimConfig
    from afm_shared.schemas import DesignDocument, DesignSpec

__all__ = ["analyse", "simulate", "sweep", "synthesise"]


def synthesise(spec: str | DesignSpec = "paper", *, workers: int = 1) -> HybridController:
    """Synthesise the complete hybrid controller of a spec (paper Sections IV-VII).

    Controllers 1 and 2 by multimodel eigenstructure assignment with modal
    observers and worst-case robustification, the bumpless-switch
    compensators, the force PID and the H-infinity baseline, each analysed on
    the spec's model set.

    Parameters
    ----------
    spec : str or DesignSpec
        A preset name (:func:`afm.design.spec.preset_names`: ``"paper"``,
        ...), a path to an ``afm-spec/1`` JSON file, or a spec object.
    workers : int
        Processes for the pole searches (the result does not depend on it).

    Returns
    -------
    HybridController
        Controllers 1 and 2, the compensators, the force PID and the
        baseline as objects; ``.to_document()`` is the design document that
        ``afm.design.save_design(doc, path)`` writes.
        ``HybridController.from_document(afm.design.load_design())`` gives
        the shipped result of the paper preset without the seconds of synthesis.

    Raises
    ------
    SpecError
        An unknown preset, an unreadable or invalid spec file.

    Examples
    --------
    The paper preset (5-7 s in one process, 3-3.6 s with ``workers=2`` on two cores), saved where ``afm serve`` or
    ``afm design --out`` would read it::

        hybrid = afm.synthesise("paper")
        afm.design.save_design(hybrid.to_document(), "paper.json")
    """
    from pathlib import Path

    from afm.design import load_preset, load_spec, preset_names, run_design

    if isinstance(spec, str):
        spec = load_preset(spec) if spec in preset_names() else load_spec(Path(spec))
    return run_design(spec, workers=workers)


def analyse(
    controller: str | Controller = "c2",
    design_doc: DesignDocument | HybridController | None = None,
    *,
    models: ModelSet | None = None,
    horizon_s: float | None = None,
) -> StepAnalysis:
    """Exact step responses of a controller on every model of a set (paper Figs. 9-12).

    Parameters
    ----------
    controller : {"c1", "c2", "hinf"} or Controller
        A controller of the design, or one of your own (e.g. a design's
        controller with gains changed by hand: ``dataclasses.replace(c2, Cc=...)``).
    design_doc : DesignDocument or HybridController, optional
        Default: the shipped design of the paper preset. A name of
        ``controller`` is the hybrid controller's own (changed by hand or not).
    models : ModelSet, optional
        Default: the design's model set (the 90-model grid).
    horizon_s : float, optional
        Default: 10 times the settling-time spec of the controller's loop
        (controller 2's for a controller of your own).

    Returns
    -------
    StepAnalysis
        Per model: stability, overshoot, settling time, peak voltage.

    Examples
    --------
    >>> import afm
    >>> a = afm.analyse("c2")
    >>> a.n_models, a.n_stable == a.n_models
    (90, True)
    """
    from afm.analysis import step_analysis
    from afm.design import HybridController, load_design, models_from_doc

    hybrid = design_doc if design_doc is not None else load_design()
    if not isinstance(hybrid, HybridController):
        hybrid = HybridController.from_document(hybrid)
    doc = hybrid.document
    name = controller if isinstance(controller, str) else "c2"
    if isinstance(controller, str):
        own = {"c1": hybrid.c1, "c2": hybrid.c2, "hinf": hybrid.hinf}
        if own.get(controller) is None:
            raise ValueError(f"no controller {controller!r} in design {doc.name!r}: one of {sorted(own)}")
        controller = own[controller]
    if horizon_s is None:
        specs = doc.spec.c1.specs if name == "c1" else doc.spec.c2.specs
        horizon_s = 10 * specs.settling_time_max_s
    return step_analysis(models if models is not None else models_from_doc(doc), controller, horizon_s=horizon_s)


def simulate(
    protocol: str | Plan = "protocol-ii",
    design_doc: DesignDocument | HybridController | None = None,
    *,
    model: PlantModel | None = None,
    controllers: Mapping[str, Controller] | None = None,
    config: SimConfig | None = None,
    max_time_s: float | None = None,
) -> tuple[RunResult, dict]:
    """Run a plan on the simulated AFM, every nonlinear effect on (paper Section VI).

    Parameters
    ----------
    protocol : str or Plan
        A bundled plan (``"protocol-i"``, ``"protocol-ii"``, ``"protocol-iii"``),
        a path to an ``afm-protocol/1`` file, or a plan object.
    design_doc : DesignDocument or HybridController, optional
        Default: the shipped design of the paper preset (a hybrid
        controller runs its own objects, :class:`afm.simulation.Simulator`).
    model : PlantModel, optional
        The actuator's dynamics (default: the design's nominal model).
    controllers : mapping of str to Controller, optional
        Controllers run in place of the design's, e.g. ``{"c2": my_c2}``.
    config : SimConfig, optional
        The simulator's settings (default ``data/simulation/default.json``).
    max_time_s : float, optional
        Stop after this much simulated time.

    Returns
    -------
    result : RunResult
        Records (columns ``afm.simulation.kernel.C_*``, SI units), events,
        switches, final state.
    summary : dict
        Margins to the sample, switch jumps, detection and landing times.

    Examples
    --------
    >>> import afm
    >>> res, summary = afm.simulate("protocol-i")
    >>> summary["final_state"], summary["touched"]
    ('done', False)
    """
    from afm.design import load_design
    from afm.plans import load_plan
    from afm.plans.runs import run_plan
    from afm.simulation.config import load_sim_config

    doc = design_doc if design_doc is not None else load_design()
    plan = load_plan(protocol) if isinstance(protocol, str) else protocol
    cfg = config if config is not None else load_sim_config()
    return run_plan(doc, plan, model, cfg, max_time_s=max_time_s, controllers=controllers)


def sweep(
    omega_rad_s: float = 0.5,
    amplitude_m: float = 100e-9,
    cycles: int = 1,
    design_doc: DesignDocument | None = None,
    *,
    model: PlantModel | None = None,
    config: SimConfig | None = None,
) -> tuple[str, dict]:
    """Land the tip, then record a force-distance sweep: Delta-f(z), both branches (paper Fig. 19).

    Parameters
    ----------
    omega_rad_s, amplitude_m, cycles : float, float, int
        The sine around the landing's threshold position (the paper: 0.5 and
        5 rad/s; 1 um, 200 nm, 150 nm).
    design_doc, model, config
        As for :func:`simulate`.

    Returns
    -------
    csv : str
        The approach/retract curve, one row per recorded sample (the CSV the
        UI downloads: ``z_m``, ``delta_f_hz``, ``branch``, ... in SI units).
    figures : dict
        Branch separation, hysteresis loop area, piecewise slopes.

    Raises
    ------
    RunIncomplete
        The landing or the sweep did not complete (the message says why).

    Examples
    --------
    A 40 nm sine at 0.5 rad/s (about 5 s: the landing, then 12.6 s of
    simulated sweep), written as the CSV the UI downloads::

        csv, figures = afm.sweep(0.5, 40e-9, 1)
        Path("curve.csv").write_text(csv)
    """
    from afm.design import load_design
    from afm.plans.runs import land_and_sweep
    from afm.simulation.config import load_sim_config
    from afm_shared.schemas import SweepRequest

    doc = design_doc if design_doc is not None else load_design()
    req = SweepRequest(omega_rad_s=omega_rad_s, amplitude_m=amplitude_m, cycles=cycles)
    return land_and_sweep(doc, req, config if config is not None else load_sim_config(), model)
