"""The batched step and margin analysis against closed forms and python-control."""

import control
import numpy as np
import pytest

from afm.analysis import (
    ClosedLoopStack,
    check_specs,
    loop_frequency_response,
    stability_margins,
    step_analysis,
    worst_model,
)
from afm.analysis.step import _expm_metrics
from afm.design import controller_from_doc
from afm.model.controller import closed_loop
from afm_shared.schemas import PerformanceSpec


def _stack(A, B, C):
    A = np.atleast_2d(A)[None]
    return ClosedLoopStack(
        A, np.atleast_1d(B)[None], np.atleast_1d(C)[None], np.zeros_like(np.atleast_1d(C))[None], np.zeros(1)
    )


def test_first_order_settling_matches_the_closed_form():
    a = 50.0
    an = step_analysis(None, None, horizon_s=0.3, n_steps=30000, stack=_stack([[-a]], [a], [1.0]), band=0.05)
    assert an.overshoot_pct[0] == pytest.approx(0.0, abs=1e-9)
    assert an.settling_time_s[0] == pytest.approx(np.log(20) / a, abs=2e-5)
    assert an.static_error[0] < 1e-12


def test_second_order_overshoot_matches_the_closed_form():
    wn, z = 400.0, 0.3
    A = [[0.0, 1.0], [-(wn**2), -2 * z * wn]]
    an = step_analysis(None, None, horizon_s=0.1, n_steps=20000, stack=_stack(A, [0.0, wn**2], [1.0, 0.0]))
    assert an.overshoot_pct[0] == pytest.approx(100 * np.exp(-np.pi * z / np.sqrt(1 - z * z)), rel=1e-4)


def test_unstable_loops_are_flagged_not_measured():
    an = step_analysis(None, None, horizon_s=0.1, n_steps=100, stack=_stack([[5.0]], [1.0], [1.0]))
    assert not an.stable[0] and np.isnan(an.overshoot_pct[0]) and an.max_real_pole[0] == pytest.approx(5.0)


def test_step_metrics_match_python_control_on_grid_models(grid, paper_design):
    ctl = controller_from_doc(paper_design.c2)
    idx = [0, 37, 64, 89]
    an = step_analysis(grid.subset(idx), ctl, horizon_s=0.018, n_steps=9000, step_m=1e-7)
    for j, i in enumerate(idx):
        t = np.linspace(0, 0.018, 9001)
        resp = control.step_response(closed_loop(grid[i], ctl), T=t, squeeze=False)
        y, u = resp.outputs[0, 0], resp.outputs[1, 0] * 1e-7
        assert an.overshoot_pct[j] == pytest.approx(max(0.0, (y.max() - 1) * 100), abs=1e-6)
        assert an.peak_u_v[j] == pytest.approx(np.abs(u).max(), rel=1e-6)
        outside = np.nonzero(np.abs(y - 1) > 0.05)[0]
        assert an.settling_time_s[j] == pytest.approx(t[outside[-1] + 1], abs=2.1e-6)


def test_the_expm_fallback_agrees_with_the_modal_kernel(grid, paper_design):
    from afm.analysis import stack_closed_loops

    ctl = controller_from_doc(paper_design.c1)
    st = stack_closed_loops(grid.subset([5]), ctl)
    an = step_analysis(None, None, horizon_s=0.45, n_steps=2000, stack=st)
    ymax, last, _, _umax, _, _ = _expm_metrics(st.A[0], st.B[0], st.Cy[0], st.Cu[0], 0.0, 0.45 / 2000, 2000, 0.05)
    assert an.overshoot_pct[0] == pytest.approx(max(0, ymax - 1) * 100, abs=1e-9)
    assert an.settling_time_s[0] == pytest.approx((last + 1) * 0.45 / 2000)


def test_margins_match_python_control(grid, paper_design):
    ctl = controller_from_doc(paper_design.c1)
    idx = [0, 55, 89]
    gm, pm, _ = stability_margins(grid.subset(idx), ctl)
    for j, i in enumerate(idx):
        L = -control.series(grid[i].ss(), ctl.feedback_ss())
        gms, pms, *_ = control.stability_margins(L, returnall=True)
        assert pm[j] == pytest.approx(np.min(np.abs(pms)), abs=0.05)
        if len(gms):
            assert gm[j] == pytest.approx(20 * np.log10(gms[np.argmin(np.abs(np.log(gms)))]), abs=0.05)


def test_the_frequency_response_is_the_same_evaluated_in_blocks_and_refuses_a_grid_that_is_not_1d(grid, paper_design):
    ctl, models = controller_from_doc(paper_design.c1), grid.subset([0, 89])
    w = np.logspace(0, 5, 200)  # more than one block of frequencies, and a block cut short
    L = loop_frequency_response(models, ctl, w)
    assert L.shape == (2, 200)
    assert np.array_equal(L[:, 150:], loop_frequency_response(models, ctl, w[150:]))
    with pytest.raises(ValueError, match=r"1-D array of frequencies \(rad/s\), got shape \(2, 100\)"):
        loop_frequency_response(models, ctl, w.reshape(2, 100))
    with pytest.raises(ValueError, match="1-D array of frequencies"):
        stability_margins(models, ctl, w.reshape(2, 100))


def test_worst_model_is_the_unstable_one_first():
    A = np.stack([np.array([[-10.0]]), np.array([[3.0]]), np.array([[1.0]])])
    st = ClosedLoopStack(A, np.array([[10.0], [1.0], [1.0]]), np.ones((3, 1)), np.zeros((3, 1)), np.zeros(3))
    an = step_analysis(None, None, horizon_s=1.0, n_steps=1000, stack=st)
    chk = check_specs(an, PerformanceSpec(overshoot_max_pct=5, settling_time_max_s=0.5, step_m=1e-6))
    i, why = worst_model(an, chk)
    assert i == 1 and "unstable" in why
    assert chk.passes.tolist() == [True, False, False]
