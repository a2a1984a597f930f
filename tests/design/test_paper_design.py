"""The paper preset's design (as shipped) meets every spec of the paper on all 90 models."""

import numpy as np
import pytest

from afm.analysis import step_analysis
from afm.design import compensators_from_doc, controller_from_doc, model_from_doc, models_from_doc
from afm.model.controller import closed_loop


@pytest.mark.parametrize("name", ["c1", "c2"])
def test_controller_meets_its_specs_on_all_90_models(paper_design, name):
    doc = getattr(paper_design, name)
    spec = getattr(paper_design.spec, name).specs
    assert doc.meets_specs and doc.summary.n_pass == 90 and doc.summary.n_stable == 90
    for m in doc.analysis:
        assert m.stable and m.passes, (m.model_index, m.violations)
        assert m.overshoot_pct < spec.overshoot_max_pct
        assert m.settling_time_s < spec.settling_time_max_s
        assert m.static_error < 1e-9
        assert m.peak_u_v <= 100.0
    assert doc.order <= 5


def test_the_specs_are_the_papers(paper_design):
    c1, c2 = paper_design.spec.c1.specs, paper_design.spec.c2.specs
    assert (c1.overshoot_max_pct, c1.settling_time_max_s, c1.settling_band, c1.step_m) == (5.0, 0.150, 0.05, 1e-6)
    assert (c2.overshoot_max_pct, c2.settling_time_max_s, c2.settling_band, c2.step_m) == (5.0, 0.006, 0.05, 1e-7)
    assert paper_design.spec.c1.blocks[0].poles == [-20.0, -300.0, -220.0, -5000.0]
    assert paper_design.spec.c1.blocks[1].poles == [-30.0, -520.0]


def test_recorded_analysis_is_reproduced_from_the_matrices(paper_design):
    grid = models_from_doc(paper_design)
    ctl = controller_from_doc(paper_design.c1)
    an = step_analysis(grid, ctl, horizon_s=0.45, n_steps=4000, step_m=1e-6)
    rec = paper_design.c1.analysis
    assert np.allclose(an.settling_time_s, [m.settling_time_s for m in rec])
    assert np.allclose(an.peak_u_v, [m.peak_u_v for m in rec])


def test_first_synthesis_of_controller_1_is_fragile_as_in_the_paper(paper_design):
    first = paper_design.c1.history[0]
    assert first.iteration == 1 and first.order == 3
    assert first.n_unstable >= 80  # the paper: almost all 90 unstable
    worst = paper_design.models[first.worst_model_index]
    # the paper's worst case: actuator 3 (5.95 kHz), 32.4 nm/V, 0.25 ms
    assert (worst.fundamental_hz, worst.static_gain_m_per_v, worst.delay_s) == pytest.approx((5950.0, 32.4e-9, 0.25e-3))
    second = paper_design.c1.history[1]
    assert second.model_index == first.worst_model_index
    assert sorted(p[0] for p in second.assigned) == [-520.0, -30.0]
    assert second.n_pass == 90 and second.order == 5


def test_every_assigned_and_observer_pole_is_in_the_closed_loop_of_its_model(paper_design):
    for cdoc in (paper_design.c1, paper_design.c2):
        ctl = controller_from_doc(cdoc)
        for group in (cdoc.assigned, cdoc.observers):
            for a in group:
                model = model_from_doc(paper_design.models[a.model_index])
                cl = np.linalg.eigvals(closed_loop(model, ctl).A)
                for re, im in a.poles:
                    p = complex(re, im)
                    assert np.min(np.abs(cl - p)) < 1e-5 * abs(p), (cdoc.name, a.model_label, p)


def test_controller_2_took_two_iterations_and_is_fifth_order(paper_design):
    c2 = paper_design.c2
    assert len(c2.history) == 2 and c2.order == 5
    assert c2.history[0].n_unstable > 0  # the nominal-only synthesis is not robust either


def test_compensator_poles_are_assigned_at_minus_5e4_and_minus_4e4(paper_design):
    cps = compensators_from_doc(paper_design)
    for drives, cp in cps.items():
        ctl = controller_from_doc(getattr(paper_design, drives))
        ev = np.linalg.eigvals(cp.tracking_loop(ctl))
        for p in (-5e4, -4e4):
            assert np.min(np.abs(ev - p)) < 1e-6 * 5e4
        assert ev.real.max() < 0  # the other poles go to the (stable) observer poles
    assert {c.name: c.drives for c in paper_design.compensators} == {"Cp1": "c2", "Cp2": "c1"}


def test_force_pid_meets_figure_20b_specs(paper_design):
    pid = paper_design.force_pid
    assert pid.phase_margin_deg == pytest.approx(90.0, abs=0.5)
    assert pid.response_time_s > 0.1
    assert np.sign(pid.kp_m_per_hz) == np.sign(pid.ki_m_per_hz_s) == np.sign(pid.slope_hz_per_m)


def test_hinf_baseline_is_ninth_order_and_analysed_on_the_same_models(paper_design):
    h = paper_design.hinf
    assert h is not None and h.order == 9 and len(h.analysis) == 90
    nominal_index = paper_design.c2.nominal.index
    nominal_metrics = h.analysis[nominal_index]
    assert nominal_metrics.stable and nominal_metrics.settling_time_s < 0.005  # the paper's H-inf claim
