"""The simulation engine: discrete controllers against the continuous design, hysteresis, divergence, commands."""

from __future__ import annotations

import math

import numpy as np
import pytest

from afm.design.document import models_from_doc
from afm.errors import AFMError
from afm.simulation import kernel as kn
from afm.simulation.engine import Exit, SimulationDiverged, Simulator
from afm.simulation.hysteresis import prandtl_ishlinskii, static_curve

PRODUCT_RATE_HZ = 50_000.0


def _step_metrics(t: np.ndarray, y: np.ndarray, step: float, horizon_s: float, band: float = 0.05):
    """Overshoot (%) and settling time (s, ``band`` of the step, to the end of the horizon) as the design measures."""
    w = t <= horizon_s + 1e-12
    t, y = t[w], y[w]
    overshoot = max(0.0, (y.max() - step) / step * 100.0)
    outside = np.nonzero(np.abs(y - step) > band * step)[0]
    settling = float(t[outside[-1] + 1]) if outside.size else 0.0
    return overshoot, settling


def _steps(design, config, controller: str, step_m: float, horizon_s: float) -> np.ndarray:
    """(overshoot, settling) of a step from rest with ``controller`` online, on every grid model."""
    out = []
    for model in models_from_doc(design):
        sim = Simulator(design, model, config)
        sim.switch_to(controller)
        sim.set_reference("hold", value=step_m)
        status, _, rec = sim.advance(round(horizon_s / sim.dt) + 1)
        assert status == kn.RAN
        r = rec.data
        # the measured output y = C x (Pade state simulated), as in the design's analysis
        out.append(_step_metrics(r[:, kn.C_T], r[:, kn.C_Z], step_m, horizon_s))
    return np.array(out)


@pytest.fixture(scope="module")
def design_metrics(paper_design):
    return {
        c: np.array([(a.overshoot_pct, a.settling_time_s) for a in getattr(paper_design, c).analysis])
        for c in ("c1", "c2")
    }


def _at_rate(config, rate_hz: float):
    return config.model_copy(update={"sample_rate_hz": rate_hz})


def test_discrete_controller_1_reproduces_the_designs_step_metrics(paper_design, sim_linear_no_probe, design_metrics):
    """A 1 um step with c1 at the product's 50 kHz, on the 90 linear models (Pade simulated, no true delay)."""
    assert sim_linear_no_probe.sample_rate_hz == PRODUCT_RATE_HZ and not sim_linear_no_probe.true_delay.enabled
    spec = paper_design.spec.c1.specs
    sim = _steps(paper_design, sim_linear_no_probe, "c1", spec.step_m, 3 * spec.settling_time_max_s)
    ref = design_metrics["c1"]
    assert np.all(np.abs(sim[:, 0] - ref[:, 0]) < 0.5)  # %-points
    assert np.all(np.abs(sim[:, 1] / ref[:, 1] - 1) < 0.03)
    assert np.all(sim[:, 0] < spec.overshoot_max_pct) and np.all(sim[:, 1] < spec.settling_time_max_s)


@pytest.fixture(scope="module")
def c2_steps(paper_design, sim_linear_no_probe):
    spec = paper_design.spec.c2.specs
    return {
        rate: _steps(paper_design, _at_rate(sim_linear_no_probe, rate), "c2", spec.step_m, 3 * spec.settling_time_max_s)
        for rate in (PRODUCT_RATE_HZ, 500_000.0)
    }


def test_discrete_controller_2_converges_to_the_designs_step_metrics(c2_steps, design_metrics):
    """A 100 nm step with c2. Sampling matters for c2 (its fast observers): at 10x the product rate the
    discrete loop reproduces the design on every model; at 50 kHz it differs by the zero-order hold's
    effect, which shrinks in proportion to the sample time."""
    ref = design_metrics["c2"]
    fine = c2_steps[500_000.0]
    assert np.all(np.abs(fine[:, 0] - ref[:, 0]) < 0.5)  # %-points
    assert np.all(np.abs(fine[:, 1] / ref[:, 1] - 1) < 0.03)
    coarse_err = np.abs(c2_steps[PRODUCT_RATE_HZ][:, 0] - ref[:, 0]).max()
    fine_err = np.abs(fine[:, 0] - ref[:, 0]).max()
    assert fine_err < 0.3 * coarse_err  # first order in dt: 10x the rate, about a tenth of the difference


def test_discrete_controller_2_meets_its_specs_at_the_product_rate(paper_design, c2_steps):
    spec = paper_design.spec.c2.specs
    m = c2_steps[PRODUCT_RATE_HZ]
    assert np.all(m[:, 0] < spec.overshoot_max_pct)
    assert np.all(m[:, 1] < spec.settling_time_max_s)


def test_the_online_observers_see_the_applied_voltage(paper_design, sim_default):
    """The design's observer form (Bcu) is what runs online: saturation does not wind the observers up."""
    sim = Simulator(paper_design, config=sim_default)
    for j, name in enumerate(("c1", "c2")):
        bcu = np.array(getattr(paper_design, name).Bcu)[:, 0]
        assert np.any(bcu != 0)
        assert np.any(sim.discrete[j].Gam_on[:, 2] != 0)  # input column of the applied voltage


# --- hysteresis ------------------------------------------------------------------------------------------


def test_the_hysteresis_local_slopes_span_the_papers_gain_uncertainty(paper_design, sim_default):
    """Paper Section II-B-2: the static gain 12.4..32.4 nm/V is the hysteresis seen as a gain uncertainty.

    The box-wide operator set; the simulator gives each model its own, around its gain inside this box
    (test_distinct_plants.py).
    """
    gain = paper_design.actuator.static_gain_m_per_v
    hc = sim_default.hysteresis
    h = prandtl_ishlinskii(gain.min, gain.max, hc.n_operators, hc.max_threshold_v)
    assert (gain.min, gain.max) == (12.4e-9, 32.4e-9)
    assert h.slope_min == pytest.approx(12.4e-9, rel=1e-12) and h.slope_max == pytest.approx(32.4e-9, rel=1e-12)
    # measured along 0 -> 100 -> 0 -> 100 V in 0.01 V steps
    du = 0.01
    u = np.concatenate([np.arange(0, 100, du), np.arange(100, 0, -du), np.arange(0, 100, du)])
    slopes = np.diff(static_curve(h, u)) / np.diff(u)
    assert slopes.min() == pytest.approx(12.4e-9, rel=1e-9)  # right after a reversal
    assert slopes.max() == pytest.approx(32.4e-9, rel=1e-9)  # after a long monotonic travel
    assert np.all((slopes > 12.4e-9 * (1 - 1e-9)) & (slopes < 32.4e-9 * (1 + 1e-9)))
    # the full slope is reached 2 x max_threshold after a reversal, and the branches differ (a loop)
    n = round(100 / du)
    rising = slopes[2 * n : 3 * n - 1]
    thr = sim_default.hysteresis.max_threshold_v
    k = round(2 * thr / du)
    assert rising[: k - 2].max() < 32.4e-9 * 0.999 and np.allclose(rising[k + 2 :], 32.4e-9, rtol=1e-9)
    z = static_curve(h, u)
    assert z[n // 2 + n] - z[n // 2] > 100e-9  # at 50 V the descending branch lies 100+ nm above the rising one


def test_hysteresis_model_refuses_inconsistent_parameters():
    for args in ((32.4e-9, 12.4e-9, 8, 10.0), (0.0, 1e-9, 8, 10.0), (1e-9, 2e-9, 1, 10.0), (1e-9, 2e-9, 8, 0.0)):
        with pytest.raises(ValueError):
            prandtl_ishlinskii(*args)


def test_the_loop_with_hysteresis_still_reaches_its_reference(paper_design, sim_default):
    cfg = sim_default.model_copy(update={"probe": sim_default.probe.model_copy(update={"enabled": False})})
    sim = Simulator(paper_design, config=cfg)
    sim.set_reference("hold", value=1e-6)
    sim.advance(round(0.4 / sim.dt))
    assert abs(sim.z_true_m - 1e-6) < 10e-9  # integral action through the hysteresis (5 nm encoder steps)


# --- divergence ----------------------------------------------------------------------------------------------


def test_a_diverging_loop_stops_with_a_clear_report_and_only_finite_samples(unstable_design, sim_linear_no_probe):
    sim = Simulator(unstable_design, config=sim_linear_no_probe)
    sim.switch_to("c2")
    sim.set_reference("hold", value=100e-9)
    blocks, statuses = [], []
    with pytest.raises(SimulationDiverged, match=r"diverged at t = .* \(non-finite state\) with c2 online") as err:
        while sim.time_s < 2.0:  # the travel limit trips first (a retract by the same unstable c2)
            status, _, rec = sim.advance(5000)
            statuses.append(status)
            blocks.append(rec.data)
    assert kn.CRASHED in statuses
    rows = np.vstack([*blocks, err.value.record.data])
    assert sim.time_s < 2.0 and rows.shape[0] == round(sim.time_s / sim.dt)  # every sample before it, no more
    assert np.all(np.isfinite(rows))
    assert np.abs(rows[:, kn.C_U]).max() > 1e3  # it really was running away (no saturation: linear settings)
    # and it stays stopped: nothing non-finite is ever produced as data
    with pytest.raises(SimulationDiverged) as again:
        sim.advance(1000)
    assert again.value.record.data.shape[0] == 0


def test_an_unstable_controller_diverges_even_behind_the_amplifier_limits(unstable_design, sim_default):
    """With saturation the voltage stays within 0..100 V; the controller's own state blows up: reported."""
    cfg = sim_default.model_copy(update={"probe": sim_default.probe.model_copy(update={"enabled": False})})
    sim = Simulator(unstable_design, config=cfg)
    sim.switch_to("c2")
    sim.set_reference("hold", value=100e-9)
    blocks = []
    with pytest.raises(SimulationDiverged) as err:
        while sim.time_s < 5.0:
            blocks.append(sim.advance(5000)[2].data)
    rows = np.vstack([*blocks, err.value.record.data])
    assert np.all(np.isfinite(rows))
    assert rows[:, kn.C_U].min() >= sim.u_min and rows[:, kn.C_U].max() <= sim.u_max
    assert np.any(rows[:, kn.C_FLAGS].astype(int) & kn.F_SAT)


# --- commands -----------------------------------------------------------------------------------------------


def test_simulator_commands_refuse_bad_arguments_and_change_nothing(paper_design, sim_linear_no_probe):
    sim = Simulator(paper_design, config=sim_linear_no_probe)
    sim.set_reference("hold", value=0.5e-6)
    before = sim.refp.copy()
    for kind, params in [
        ("triangle", {"value": 1e-7}),
        ("hold", {}),
        ("hold", {"value": math.nan}),
        ("ramp", {"start": 0.0, "rate": math.inf, "end": 1e-6}),
        ("sine", {"center": 0.5e-6, "amplitude": 1e-7}),
        ("hold", {"value": 1e-7, "rate": 1.0}),
    ]:
        with pytest.raises(ValueError):
            sim.set_reference(kind, **params)
        assert np.array_equal(sim.refp, before)  # a refused command leaves the reference alone
    with pytest.raises(ValueError, match="unknown controller"):
        sim.switch_to("c3")
    for bad in (Exit("force_n", "<=", 0.0), Exit("z_m", "<", 0.0), Exit("z_m", "<=", math.nan)):
        with pytest.raises(ValueError):
            sim.set_exits([bad])
    with pytest.raises(ValueError, match="at most"):
        sim.set_exits([Exit("z_m", ">=", 1.0)] * 17)
    with pytest.raises(ValueError, match="decimation"):
        Simulator(paper_design, config=sim_linear_no_probe, decimation=0)
    with pytest.raises(AFMError, match="controller 2 online"):
        sim.set_force_control(True)  # c1 is online
    sim.advance(100)
    assert sim.z_ref_m == pytest.approx(0.5e-6)


def test_exits_stop_the_call_before_the_sample_is_actuated(paper_design, sim_linear_no_probe):
    sim = Simulator(paper_design, config=sim_linear_no_probe)
    sim.set_reference("hold", value=1e-6)
    sim.set_exits([Exit("z_m", ">=", 0.5e-6)])
    status, _, rec = sim.advance(round(1.0 / sim.dt))
    assert status == kn.EXITED and sim.exit_index == 0
    assert sim.z_m >= 0.5e-6 > rec.data[-1, kn.C_Z]  # the exit sample is measured, not yet recorded
    jump = sim.switch_to("c2")  # the supervisor's switch acts on this very sample
    assert jump < 0.1
    status, done, _ = sim.advance(10)
    assert status == kn.EXITED and done == 0  # the condition still holds: reported again at once
