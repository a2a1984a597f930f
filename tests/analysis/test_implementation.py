"""The implemented-loop check (discrete time, true delay) and the structured gain (Ky = 0)."""

import numpy as np
import pytest

from afm.analysis.implementation import ImplementedLoops, delay_line_samples, implemented_loop_radius
from afm.design import controller_from_doc, models_from_doc
from afm.errors import SpecError
from afm.model import box_corners
from afm.model.controller import closed_loop
from afm.model.plant import ModelSet, actuator_model
from afm.synthesis.esa import Assignment, esa_controller, modal_observer


def test_shipped_controllers_are_stable_as_implemented_on_every_model(paper_design):
    grid = models_from_doc(paper_design)
    dt = 1.0 / paper_design.spec.implementation.sample_rate_hz
    for c in (paper_design.c1, paper_design.c2):
        r = implemented_loop_radius(grid, controller_from_doc(c), dt)
        assert (r < 1.0).all(), (c.name, r.max())
        assert c.summary.n_implemented_stable == 90


def test_a_subset_of_the_loops_is_the_same_loops_to_the_last_bit(paper_design, grid):
    # the search checks the corners first, then only the other models, and puts their radii together
    dt = 1.0 / paper_design.spec.implementation.sample_rate_hz
    loops, ctl, rows = ImplementedLoops(grid, dt), controller_from_doc(paper_design.c2), [89, 0, 45, 3]
    part = loops.subset(rows)
    assert part.g == 4 and np.array_equal(part.matrices(ctl), loops.matrices(ctl)[rows])
    assert np.array_equal(part.radius(ctl), loops.radius(ctl)[rows])


def test_the_check_sees_what_the_pade_model_hides(grid):
    # the paper's own poles and observers, without the robustification: stable on its nominal model with the
    # Pade delay, unstable there as implemented with the true delay (its resonance was phase-stabilised)
    nom = grid[64]
    ctl, _, _ = esa_controller(
        [Assignment(nom, (-20.0, -300.0, -220.0, -5000.0)), Assignment(grid[89], (-30.0, -520.0))],
        [modal_observer(nom, [-200.0, -700.0]), modal_observer(grid[89], [-100.0, -200.0])],
    )
    pade = np.linalg.eigvals(closed_loop(nom, ctl).A).real.max()
    radius = implemented_loop_radius(grid.subset([64]), ctl, 2e-5)[0]
    assert pade < 0 and radius > 1.0


def test_the_check_refuses_a_delay_line_it_cannot_hold(actuator):
    # what is left when the spec's pre-check is taken away: the check itself refuses, before allocating anything
    models = ModelSet.of([actuator_model(actuator, 3000.0, 1.24e-8, tr) for tr in (0.25e-3, 10e-3)])
    # 0.25 ms at 50 kHz: 12.5 sample times, a line of 13 and the current sample
    assert ImplementedLoops(models.subset([0]), 2e-5).m_hist == delay_line_samples(0.25e-3, 2e-5) == 14
    with pytest.raises(SpecError, match=r"a delay of 10 ms at 500000 Hz needs a delay line of 5001 samples"):
        ImplementedLoops(models, 2e-6)


def test_the_check_agrees_with_the_simulated_loop(paper_design, grid):
    """A loop the check calls unstable diverges in the simulator; a stable one does not."""
    from afm.simulation.config import Toggle, load_sim_config
    from afm.simulation.engine import SimulationDiverged, Simulator

    base = load_sim_config().linear()
    no_probe = base.probe.model_copy(update={"enabled": False})
    cfg = base.model_copy(update={"true_delay": Toggle(enabled=True), "probe": no_probe})
    c2 = controller_from_doc(paper_design.c2)
    unstable = paper_design.model_copy(deep=True)
    unstable.c2.Cc = (np.array(unstable.c2.Cc) * 4.0).tolist()  # a 12 dB higher loop gain
    bad = controller_from_doc(unstable.c2)
    loops = ImplementedLoops(grid.subset([89]), cfg.dt_s)
    assert loops.radius(c2)[0] < 1.0 and loops.radius(bad)[0] > 1.0
    for doc, diverges in ((paper_design, False), (unstable, True)):
        sim = Simulator(doc, grid[89], cfg)
        sim.switch_to("c2")
        sim.set_reference("hold", value=0.3e-6)
        blew = False
        try:
            while sim.time_s < 1.0:  # the travel guard may end a call early: go on
                sim.advance(int(0.1 / cfg.dt_s))
        except SimulationDiverged:
            blew = True
        assert blew == diverges


def test_structured_gain_without_feedthrough_still_assigns_every_pole(grid):
    nom, worst = grid[64], grid[89]
    pair = complex(-600.0, 450.0)
    ctl, sol, _bank = esa_controller(
        [Assignment(nom, (-400.0, pair)), Assignment(worst, (-900.0, -2500.0))],
        [modal_observer(nom, [-3000.0, -5000.0]), modal_observer(worst, [-1500.0, -800.0])],
        direct_feedthrough=False,
    )
    assert ctl.Dcy[0, 0] == 0.0 and ctl.order == 5 and sol.n_gains == 5
    for model, poles in ((nom, (-400.0, pair, pair.conjugate())), (worst, (-900.0, -2500.0))):
        cl = np.linalg.eigvals(closed_loop(model, ctl).A)
        for p in poles:
            assert np.min(np.abs(cl - p)) < 1e-5 * abs(p)


def test_box_corners_widen_gain_and_delay_only(actuator):
    corners = box_corners(actuator, 0.1)
    assert len(corners) == 3 * 2 * 2
    assert set(np.round(corners.fundamental_hz)) == {1500.0, 2200.0, 5950.0}
    assert corners.static_gain_m_per_v.max() == pytest.approx(32.4e-9 + 2e-9)
    assert corners.delay_s.min() == pytest.approx(0.05e-3 - 0.02e-3)
    assert len(box_corners(actuator, 0.1, widen_fundamental=True)) == 5 * 2 * 2
