"""The crash guard holds whatever the plan: protection taken away, the tip still never touches.

Each test removes what normally protects the tip (the plan's -0.4 Hz contact
exit, a sane reference, the woodpecker's stop after detection) and checks
what is left: the true gap never goes below the touch gap ``A + a0`` (the
oscillation's lower turning point meets the sample there), on the 90 grid
models and on Monte-Carlo draws with every nonlinear effect on and a noise
seed per run. The normal landing keeps its margin of at least 5 nm.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from afm.model import sample_box
from afm.plans.plan import load_plan, parse_plan
from afm.plans.runs import run_plan, run_seed
from afm.simulation import kernel as kn
from afm.simulation.engine import Simulator
from afm.simulation.guard import CrashGuard, delta_f_estimator
from afm.simulation.pll import pll_discrete
from afm.simulation.probe import curve_landmarks, delta_f_table, load_probe
from afm.studies.landings import false_trips, land_once
from tests.parallel import map_runs

pytestmark = pytest.mark.xdist_group("crash-guard")


def without_contact_exit(name: str, **scenario) -> object:
    """The bundled protocol with every Delta-f exit deeper than -0.2 Hz taken out (the contact threshold)."""
    raw = json.loads(load_plan(name).model_dump_json(exclude_none=True))
    for ph in raw["phases"]:
        ph["exits"] = [
            e for e in ph["exits"] if not (e["when"]["signal"].startswith("delta_f") and e["when"]["value"] < -0.2)
        ]
    raw["scenario"].update(scenario)
    raw["name"] = f"{name}-without-contact-exit"
    return parse_plan(raw)


def with_scenario(name: str, **scenario) -> object:
    raw = json.loads(load_plan(name).model_dump_json(exclude_none=True))
    raw["scenario"].update(scenario)
    return parse_plan(raw)


#: samples per record: the margins come from the loop's own minimum of the true gap, sample by sample, so a
#: tenth of the records gives the same figures (checked: equal margins at 1, 10 and 50) at a third of the time
DECIMATION = 10


def run_on(design, protocol, models, cfg, base_seed=1, max_time_s=120.0):
    """Run ``protocol`` on each model with its own noise seed; the summaries."""

    def one(i, model):
        run_cfg = cfg.model_copy(update={"seed": run_seed(base_seed, i)})
        return run_plan(design, protocol, model, run_cfg, max_time_s=max_time_s, decimation=DECIMATION)[1]

    return map_runs(one, models)


def margins_nm(summaries) -> np.ndarray:
    return np.array([s["margin_m"] for s in summaries]) * 1e9


def test_the_guard_is_derived_from_the_probe_and_leaves_room(paper_design, sim_default):
    sim = Simulator(paper_design, config=sim_default)
    g, p = sim.guard, sim.probe
    marks = curve_landmarks(p)
    # the order the levels are met in as the tip approaches, each on the static curve
    assert marks.detection_gap_m > g.threshold_gap_m > g.freeze_gap_m > g.guard_gap_m > g.touch_gap_m
    assert g.touch_gap_m == pytest.approx(p.amplitude_m + p.interatomic_distance_m)
    assert p.contact_threshold_hz > g.freeze_hz > g.guard_hz > marks.inflection_hz
    # the estimate: twice quieter than a fast one would be, much faster than the PLL itself
    assert g.estimator.noise_hz == pytest.approx(1.5 * p.noise_hz_rms, rel=0.02)
    assert g.estimator.latency_s < 0.5 * p.pll_time_constant_s
    # the final approach: the measured threshold is seen at most an eighth of the threshold-to-touch way late
    assert g.final_speed_m_per_s * p.pll_time_constant_s <= (g.threshold_gap_m - g.touch_gap_m) / 8 * 1.0001
    # controller 1 stops far slower than controller 2: it may enter unexplored ground only slower
    assert g.explore_speed_m_per_s[0] < g.explore_speed_m_per_s[1]
    # the trip as far from a normal landing as the stop allows: twice the final approach during the estimate's
    # latency left before touching, and at least 5 estimate sigmas beyond the threshold
    reach = g.final_speed_m_per_s * g.estimator.latency_s
    assert g.guard_gap_m == pytest.approx(g.touch_gap_m + 2 * reach, abs=0.02e-9)
    assert g.guard_hz <= g.threshold_hz - 5 * g.estimator.noise_hz


def test_a_probe_whose_curve_leaves_no_room_for_the_guard_is_refused():
    p = load_probe()
    table = delta_f_table(p)
    marks = curve_landmarks(p, table)
    pll = pll_discrete(p, 2e-5)
    w = pll.input_noise_std_hz(p.noise_hz_rms)
    # the same curve read through a PLL ten times noisier: 5 sigma below the threshold is past touching
    with pytest.raises(ValueError, match="no room"):
        CrashGuard.for_probe(
            p.model_copy(update={"noise_hz_rms": 0.2}),
            marks,
            table,
            (pll.Phi, pll.Gam, pll.C),
            10 * w,
            2e-5,
            (0.15, 6e-3),
        )


def test_the_estimate_sees_a_step_of_the_true_delta_f_sooner_than_the_measurement():
    p = load_probe()
    dt = 2e-5
    pll = pll_discrete(p, dt)
    w = pll.input_noise_std_hz(p.noise_hz_rms)
    est = delta_f_estimator(pll.Phi, pll.Gam, pll.C, dt, w, 1.5 * p.noise_hz_rms)
    # noiseless step of the true Delta-f: measured and estimated responses
    n = 25_000  # 0.5 s
    x = np.zeros(pll.order)
    s = np.zeros(est.A.shape[0])
    meas, estim = np.empty(n), np.empty(n)
    for k in range(n):
        x = pll.Phi @ x + pll.Gam * 1.0
        y = pll.C @ x
        e = s + est.K * (y - est.H @ s)
        meas[k], estim[k] = y, e[est.index]
        s = est.A @ e
    t_meas = np.argmax(meas >= 0.5) * dt
    t_est = np.argmax(estim >= 0.5) * dt
    assert t_est == pytest.approx(est.latency_s, abs=2 * dt)
    assert t_est < 0.6 * t_meas
    assert estim[-1] == pytest.approx(1.0, abs=1e-3)  # unbiased on a constant
    assert estim.max() < 1.3  # a fast estimate overshoots a step a little (it models a ramping Delta-f)


@pytest.fixture(scope="module")
def grid_models(paper_design):
    from afm.design.document import models_from_doc

    return models_from_doc(paper_design).models


@pytest.mark.slow
def test_protocol_ii_without_its_contact_exit_never_touches_on_the_90_grid_models(
    shared, paper_design, sim_default, grid_models
):
    proto = without_contact_exit("protocol-ii")
    summaries = shared.get(
        "guard-ii-noexit-grid", lambda: run_on(paper_design, proto, grid_models, sim_default, max_time_s=30.0)
    )
    m = margins_nm(summaries)
    print(f"Protocol II without contact exit, 90 grid models: margin min {m.min():.2f} median {np.median(m):.2f} nm")
    assert len(summaries) == 90
    assert not any(s["touched"] for s in summaries)
    assert m.min() > 0.5
    # the guard did it, not luck: each run either ran its plan out (the tip held back) or tripped and retracted
    assert all(s["retracted"] for s in summaries)


@pytest.mark.slow
def test_protocol_ii_without_its_contact_exit_never_touches_on_monte_carlo_draws(paper_design, sim_default, actuator):
    models = sample_box(actuator, 24, seed=7).models
    summaries = run_on(
        paper_design, without_contact_exit("protocol-ii"), models, sim_default, base_seed=7, max_time_s=30
    )
    m = margins_nm(summaries)
    print(f"Protocol II without contact exit, 24 Monte-Carlo models: margin min {m.min():.2f} nm")
    assert not any(s["touched"] for s in summaries) and m.min() > 0.5


@pytest.mark.slow
def test_the_normal_landing_keeps_its_margin_on_the_90_grid_models(protocol_ii_grid):
    summaries = protocol_ii_grid  # the suite's one Protocol II grid study (tests/simulation/conftest.py)
    m = margins_nm(summaries)
    print(
        f"Protocol II landing, 90 grid models: margin min {m.min():.2f} median {np.median(m):.2f} max {m.max():.2f} nm"
    )
    assert all(s["final_state"] == "done" for s in summaries)
    # 5 nm on every run (issue 9); measured 5.70 / 7.30 nm min / median: the 8.6 nm static margin less the PLL lag at
    # 61 nm/s, controller 2's +-1.5 nm dither on the 5 nm encoder and the noise. Read without the drift bound, the
    # threshold met on the sine's second excursion (16 s after the zero) left 3.96 nm on model 8
    assert m.min() >= 5.0 and np.median(m) >= 6.0
    # how close each landing's estimate came to the trip level: printed, the room against a false trip
    room = np.array([s["guard_room_hz"] for s in summaries])
    print(f"room to the guard's trip level: min {room.min():.3f} median {np.median(room):.3f} Hz")
    assert np.all(room > 0)


def test_a_live_like_landing_reports_how_close_its_estimate_came_to_the_trip(paper_design, sim_default):
    run = land_once(paper_design, sim_default, 5000)
    g = Simulator(paper_design, config=sim_default).guard
    print(f"live-like landing: {run['state']}, deepest estimate {run['delta_f_estimate_min_hz']:.3f} Hz")
    assert run["state"] == "landed" and run["trip"] is None
    # the landing's estimate went beyond the contact threshold (it trails the true curve less than the measurement)
    # and stayed short of the trip level
    assert g.guard_hz < run["delta_f_estimate_min_hz"] < g.threshold_hz
    # the force was detected before the threshold, in the curve's far tail (the noise spreads it: 78-162 nm in 40)
    assert g.threshold_gap_m < run["detection_gap_m"] < 3 * g.detection_gap_m, run
    counted = false_trips([run], [run["delta_f_estimate_min_hz"] + 1e-3, g.guard_hz], g.guard_hz, 0.03)
    assert [lv["reached"] for lv in counted["levels"]] == [1, 0]


@pytest.mark.slow
@pytest.mark.parametrize("index", [0, 44, 89])
def test_protocol_iii_without_its_contact_exit_never_touches(paper_design, sim_default, grid_models, index):
    # the whole woodpecker: a few coarse steps (3 um), then characterise without the threshold; after its time limit
    # the plan withdraws and extends again (its retry), three times, then gives up: retracted, in a fault
    proto = without_contact_exit("protocol-iii", initial_gap_m=3e-6)
    cfg = sim_default.model_copy(update={"seed": run_seed(3, index)})
    res, s = run_plan(paper_design, proto, grid_models[index], cfg, max_time_s=200, decimation=DECIMATION)
    print(f"Protocol III without contact exit, model {index}: {res.state}, margin {s['margin_m'] * 1e9:.2f} nm")
    assert not s["touched"] and s["margin_m"] > 0.5e-9
    # the guard held the tip on every try until the plan gave up (its bounded retry); or it tripped
    assert res.state == "fault" and ("'retry' entered more than 3 times" in res.message or "crash guard" in res.message)
    assert res.phase_names[int(res.records[-1, kn.C_PHASE])] in ("safety-retract", "retracted")


@pytest.mark.slow
def test_protocol_iii_from_300_um_lands_with_five_nanometres(paper_design, sim_default, grid_models):
    cfg = sim_default.model_copy(update={"seed": run_seed(5, 0)})
    res, s = run_plan(
        paper_design, load_plan("protocol-iii"), grid_models[44], cfg, max_time_s=3000, decimation=DECIMATION
    )
    print(
        f"Protocol III from 300 um: {res.state} at t = {res.records[-1, kn.C_T]:.0f} s, "
        f"margin {s['margin_m'] * 1e9:.2f} nm"
    )
    # 8.51 nm measured (seed run_seed(5, 0)); 5.0 nm before the contact threshold read the drift bound
    assert res.state == "done" and s["margin_m"] >= 5e-9


def test_a_reference_ramped_past_the_sample_at_full_speed_never_touches(paper_design, sim_default):
    # a user's plan: controller 2 ramps at 1 mm/s to 1.3 um, the sample 1 um away, no exit at all
    raw = {
        "format": "afm-protocol/1",
        "name": "ram",
        "start": "ram",
        "scenario": {"initial_gap_m": 1e-6, "probe": True},
        "phases": [
            {
                "name": "ram",
                "mode": "approaching",
                "controller": "c2",
                "reference": {"kind": "ramp", "start": 0.0, "rate_m_per_s": 1e-3, "end": 1.3e-6},
                "exits": [{"when": {"signal": "time_in_phase_s", "op": ">=", "value": 3.0}, "next": "end"}],
            }
        ],
    }
    for i in range(3):
        cfg = sim_default.model_copy(update={"seed": run_seed(11, i)})
        res, s = run_plan(paper_design, parse_plan(raw), None, cfg, max_time_s=5)
        r = res.records
        limited = (r[:, kn.C_FLAGS].astype(np.int64) & kn.F_LIMITED) != 0
        print(f"ram {i}: {res.state}, margin {s['margin_m'] * 1e9:.2f} nm, limited {limited.mean():.0%}")
        assert not s["touched"] and s["margin_m"] > 0.5e-9
        assert limited.any()  # held back by the guard, not by chance


def test_a_wrong_threshold_deeper_than_touching_is_no_danger(paper_design, sim_default):
    raw = json.loads(load_plan("protocol-ii").model_dump_json(exclude_none=True))
    for ph in raw["phases"]:
        for e in ph["exits"]:
            if e["when"]["signal"].startswith("delta_f") and e["when"]["value"] < -0.2:
                e["when"]["value"] = -3.0  # a typo: -3 Hz, beyond the curve's minimum
    proto = parse_plan(raw)
    _, s = run_plan(paper_design, proto, None, sim_default.model_copy(update={"seed": 5}), max_time_s=20)
    assert not s["touched"] and s["margin_m"] > 0.5e-9


def test_a_coarse_step_into_a_sample_the_probe_has_felt_is_refused(paper_design, sim_default):
    sample = sim_default.sample.model_copy(update={"initial_gap_m": 0.6e-6})
    sim = Simulator(paper_design, config=sim_default.model_copy(update={"sample": sample}))
    sim.switch_to("c1")
    sim.set_reference("ramp", start=0.0, rate=2e-6, end=1.0e-6)
    while sim.delta_f_hz > -0.25 and sim.time_s < 5.0:
        sim.advance(500)
    assert sim.guard_state != "free"  # the probe felt the sample
    sim.set_reference("hold", value=0.0)
    while sim.time_s < 4.0:
        sim.advance(2000)
    assert sim.fine_retracted
    assert sim.coarse_step(+1) is False
    assert "felt the sample" in sim.coarse_refusal
    assert sim.coarse_step(-1) is True  # away from the sample: always allowed


def test_zeroing_delta_f_does_not_look_like_a_force_to_the_guard(paper_design, sim_default):
    sim = Simulator(paper_design, config=sim_default)
    sim.advance(20_000)
    sim.fs[kn.DF_OFFSET] -= 0.5  # as if the PLL had drifted by +0.5 Hz since the start
    sim.advance(20_000)
    assert sim.delta_f_estimate_hz == pytest.approx(0.5, abs=0.15)
    sim.zero_delta_f()
    worst = 0.0
    for _ in range(50):
        sim.advance(200)
        worst = max(worst, abs(sim.delta_f_estimate_hz))
    assert worst < 0.2 and sim.trip is None
    assert math.isfinite(sim.delta_f_estimate_hz)


def test_a_drifted_delta_f_with_the_tip_retracted_trips_once_and_the_rules_stay_tripped(paper_design, tmp_path):
    """The PLL's drift reaches the guard while the tip rests retracted: one trip and one message, not a trip loop.

    Re-armed after each retract, the rules met the same reading at once (nothing had moved toward the sample):
    a live loop left retracted for 20 minutes of the bundled probe's drift retracted every 60 ms for ever
    (9276 trips in a 25-minute e2e run, the loop never back to retracted nor to fault).
    """
    from afm.plans.supervisor import Supervisor, sim_margins
    from afm.simulation.config import load_sim_config
    from afm.simulation.probe import default_probe_path

    raw = json.loads(default_probe_path().read_text())
    raw["drift_hz_per_s"] = -0.05  # a drift toward negative readings, 25 times the bundled 2 mHz/s: seconds, not 20 min
    probe = tmp_path / "drifting.json"
    probe.write_text(json.dumps(raw))
    cfg = load_sim_config()
    cfg = cfg.model_copy(update={"probe": cfg.probe.model_copy(update={"file": str(probe)})})
    sim = Simulator(paper_design, config=cfg)
    sup = Supervisor(sim, load_plan("protocol-ii"))
    sup.retract("test")  # the live loop's resting state: retracted, controller 1 at 0, the rules armed
    for _ in range(60):
        sup.step(int(1.0 / sim.dt))  # one minute
    trips = [e for e in sup.events if e["kind"] == "limit_hit" and "retracted within one sample" in e["message"]]
    assert len(trips) == 1, [e["message"] for e in trips]  # the drift did reach the guard, once
    assert sup.state == "fault" and "the rules stay tripped" in sup.message, sup.message
    assert sup.current.name == "retracted" and sim.fine_retracted and sim.delta_f_hz < -0.5
    assert not sim_margins(sim)["touched"]
    # a plan starts armed again (it zeroes Delta-f far from the sample first)
    again = Supervisor(sim, load_plan("protocol-ii"))
    again.start()
    again.step(100)
    assert not sim.retracting and abs(sim.delta_f_hz) < 0.1 and again.state == "running", (sim.delta_f_hz, again.state)
