"""Issue 3, "Done when": the paper's protocols on the simulated AFM (Sections VI-A3, VI-B2, VII-B).

Protocol I on the 90 linear grid models with and without the bumpless
compensators, Protocol II landing on the 90 models with every nonlinear
effect on, Protocol III force control after a bumpless entry. Each expensive
set of runs is computed once per session (``shared``) and reduced to numbers.
"""

from __future__ import annotations

import numpy as np
import pytest

from afm.design.document import models_from_doc
from afm.plans import load_plan, parse_plan
from afm.plans.runs import land, run_plan
from afm.plans.summary import phase_segments, step_metrics
from afm.simulation import kernel as kn
from afm.simulation.engine import Simulator
from tests.parallel import map_runs

# its tests share expensive runs (module fixtures, `shared`): one worker runs them in turn, the other
# runs other tests meanwhile instead of waiting on the lock of a result being computed
pytestmark = pytest.mark.xdist_group("sim-protocols")

C1_SETTLING_S, C2_SETTLING_S = 0.150, 0.006  # paper Section VI-A; also the design's specs (checked below)


def _segment(res, name: str) -> tuple[int, int] | None:
    segs = [s for s in phase_segments(res) if s["phase"] == name]
    return (segs[-1]["start"], segs[-1]["end"]) if segs else None


def _vibration(r: np.ndarray, a: int, b: int, t0: float, t1: float) -> float:
    """Oscillation of the tracking error between t0 and t1 after the phase start, m.

    The error's smooth part (a quadratic in time: the loop's lag behind the
    growing sine of the reference) is removed; what is left is vibration.
    """
    t = r[a:b, kn.C_T] - r[a, kn.C_T]
    w = (t >= t0) & (t <= t1)
    err = r[a:b, kn.C_ZTRUE][w] - r[a:b, kn.C_REF][w]
    trend = np.polyval(np.polyfit(t[w], err, 2), t[w])
    return float(np.abs(err - trend).max())


def _protocol_i_runs(design, protocol, config, compensators: bool) -> list[dict]:
    def one(_, model):
        res, summary = run_plan(design, protocol, model, config, compensators=compensators)
        phases = {p["phase"]: p for p in summary["phases"]}
        row = {
            "label": model.label(),
            "state": summary["final_state"],
            "message": summary["message"],
            "jumps": [s["jump_v"] for s in summary["switches"]],
            "max_jump": summary["max_switch_jump_v"],
            "c2": phases.get("c2_sine"),
            "c1": phases.get("c1_return"),
            "phase_order": [p["phase"] for p in summary["phases"]],
        }
        seg = _segment(res, "c2_sine")
        if compensators and seg is not None:
            row["c2_vibration_m"] = _vibration(res.records, *seg, C2_SETTLING_S, 3 * C2_SETTLING_S)
        return row

    return map_runs(one, models_from_doc(design))


@pytest.fixture(scope="module")
def protocol_i(paper_design, sim_linear, shared):
    return shared.get(
        "protocol-i",
        lambda: _protocol_i_runs(paper_design, load_plan("protocol-i"), sim_linear, compensators=True),
    )


@pytest.fixture(scope="module")
def protocol_i_free(paper_design, sim_linear, shared):
    return shared.get(
        "protocol-i-no-compensators",
        lambda: _protocol_i_runs(paper_design, load_plan("protocol-i"), sim_linear, compensators=False),
    )


def test_the_settling_specs_are_the_designs(paper_design):
    assert paper_design.spec.c1.specs.settling_time_max_s == C1_SETTLING_S
    assert paper_design.spec.c2.specs.settling_time_max_s == C2_SETTLING_S
    assert paper_design.spec.c1.specs.overshoot_max_pct == paper_design.spec.c2.specs.overshoot_max_pct == 5.0


def test_the_return_phase_of_protocol_i_is_long_enough_to_measure_settling():
    (c1_return,) = [p for p in load_plan("protocol-i").phases if p.name == "c1_return"]
    (stop,) = [e.when.value for e in c1_return.exits if e.when.signal == "time_in_phase_s"]
    assert stop >= 3 * C1_SETTLING_S  # summary.step_metrics looks at 3 x the settling spec


def test_protocol_i_on_the_90_linear_models_is_bumpless_and_meets_both_controllers_specs(protocol_i):
    """Paper Fig. 13: c1 to 1 um; at 0.8 um c2 with 0.7 um + growing sine; at 0.85 um c1 back to 0."""
    assert len(protocol_i) == 90
    assert len({r["label"] for r in protocol_i}) == 90
    for r in protocol_i:
        assert r["state"] == "done", (r["label"], r["message"])
        assert r["phase_order"] == ["c1_step", "c2_sine", "c1_return"], r["label"]
        assert len(r["jumps"]) == 2  # c1 -> c2, c2 -> c1
        assert r["max_jump"] < 0.1, r["label"]
        c2, c1 = r["c2"], r["c1"]
        # controller 2 after the switch: the reference steps from 1 um to 0.7 um
        assert c2["step_m"] == pytest.approx(-0.3e-6)
        assert c2["overshoot_pct"] < 5.0, r["label"]
        assert c2["settling_time_s"] is not None and c2["settling_time_s"] < C2_SETTLING_S, r["label"]
        assert r["c2_vibration_m"] < 5e-9, r["label"]  # "vibrations ... below 5 nm"
        # controller 1 back to 0 from about 0.85 um
        assert c1["step_m"] < -0.8e-6
        assert c1["overshoot_pct"] < 5.0, r["label"]
        assert c1["settling_time_s"] is not None and c1["settling_time_s"] < C1_SETTLING_S, r["label"]
        assert c1["end_s"] - c1["start_s"] >= 3 * C1_SETTLING_S - 1e-4


def test_protocol_i_without_compensators_shows_the_voltage_jump_they_prevent(protocol_i, protocol_i_free):
    with_comp = max(r["max_jump"] for r in protocol_i)
    for r in protocol_i_free:
        assert r["jumps"][0] > 100 * with_comp and r["jumps"][0] > 10.0, r["label"]  # volts, at the c1 -> c2 switch
        # the kick throws the stage past its fine travel: the travel limit retracts it
        assert r["state"] == "fault" and "travel limit" in r["message"], (r["label"], r["message"])


@pytest.fixture(scope="module")
def protocol_i_step_switch(paper_design, sim_linear, shared):
    """Protocol I with controller 2's reference a plain step to 0.7 um (no sine): the switch transient alone."""

    def compute():
        raw = load_plan("protocol-i").model_dump(mode="json")
        (c2,) = [p for p in raw["phases"] if p["name"] == "c2_sine"]
        c2["reference"] = {"kind": "hold", "value": 0.7e-6}
        c2["exits"] = [{"when": {"signal": "time_in_phase_s", "op": ">=", "value": 0.05}, "next": "c1_return"}]
        protocol = parse_plan(raw, "protocol-i, step only")
        out = []
        for model in models_from_doc(paper_design):
            res, summary = run_plan(paper_design, protocol, model, sim_linear)
            a, b = _segment(res, "c2_sine")
            r = res.records
            # relative to the travel the stage really makes: from where it is at the switch to 0.7 um
            m = step_metrics(r, a, b, float(r[a, kn.C_ZTRUE]), C2_SETTLING_S)
            out.append({"label": model.label(), "max_jump": summary["max_switch_jump_v"], **m})
        return out

    return shared.get("protocol-i-step", compute)


def test_the_switch_to_controller_2_alone_has_no_overshoot_and_no_vibration(protocol_i_step_switch):
    """Section VI-A3: "the switch ... is achieved with no overshoot or no vibrations ... below 5 nm"."""
    for r in protocol_i_step_switch:
        assert -0.11e-6 < r["step_m"] < -0.09e-6  # ~0.8 -> 0.7 um, entered while c1 still moves
        assert r["overshoot_pct"] < 5.0, r["label"]
        assert r["settling_time_s"] is not None and r["settling_time_s"] < C2_SETTLING_S, r["label"]
        assert r["residual_vibration_m"] < 5e-9, r["label"]
        assert r["max_jump"] < 0.1


# --- Protocol II: landing with every effect on ---------------------------------------------------


@pytest.fixture(scope="module")
def protocol_ii(protocol_ii_grid):
    return protocol_ii_grid


def test_the_default_settings_have_every_nonlinear_effect_on(sim_default):
    c = sim_default
    assert c.saturation.enabled and c.hysteresis.enabled and c.true_delay.enabled and c.quantisation.enabled
    assert c.sensor_noise.enabled and c.drift.enabled and c.probe.noise and c.probe.drift


def test_protocol_ii_lands_on_every_model_without_crossing_the_crash_limit(protocol_ii, probe, marks, sim_default):
    """Paper Section VI-B2 with hysteresis, saturation, true delay, noise, drift; every sample recorded."""
    assert len(protocol_ii) == 90
    for r in protocol_ii:
        assert r["state"] == "done", (r["label"], r["message"])
        assert r["n_rows"] == round(r["duration"] * sim_default.sample_rate_hz) + 1  # decimation 1: every sample
        ev = r["events"]
        assert ev.index("contact_detected") < ev.index("contact_threshold"), r["label"]
        assert r["min_df_drift_bound"] <= probe.contact_threshold_hz  # it did reach the force region ...
        assert r["min_df"] > probe.crash_limit_hz, r["label"]  # ... and never crossed the crash limit
        assert not r["crash_flag"]
        # the simulator's true gap (which the supervisor never sees): never into hard contact
        assert r["min_gap"] > marks.repulsive_gap_m, r["label"]
        assert r["max_jump"] < 0.1
    assert any(r["saturated"] for r in protocol_ii)  # the amplifier limits were really exercised


# --- Protocol III: woodpecker approach, characterisation, PID tuning, force control ---------------


@pytest.fixture(scope="module")
def protocol_iii(paper_design, sim_default, shared):
    """Protocol III from 30 um (instead of 300 um: the same woodpecker, 37 steps instead of 375)."""

    def compute():
        raw = load_plan("protocol-iii").model_dump(mode="json")
        raw["scenario"]["initial_gap_m"] = 30e-6
        protocol = parse_plan(raw, "protocol-iii from 30 um")
        res, summary = run_plan(paper_design, protocol, None, sim_default)
        r = res.records
        seg = _segment(res, "force")
        keep = r[seg[0] - 50_000 : seg[1]] if seg else r[-1:]  # the last second before force control, and after
        setpoint = next(p.setpoint_hz for p in protocol.phases if p.name == "force")
        return {
            "state": summary["final_state"],
            "message": summary["message"],
            "pid": summary["pid"],
            "setpoint": setpoint,
            "entry": 50_000 if seg else None,
            "rows": keep,
            "min_df": float(r[:, kn.C_DF].min()),
            "min_gap": float(r[:, kn.C_GAP].min()),
            "final_coarse": float(r[-1, kn.C_COARSE]),
            "events": [e["kind"] for e in res.events],
            "crash": summary["crash_limit_crossed"],
        }

    return shared.get("protocol-iii", compute)


def test_protocol_iii_approaches_by_woodpecker_lands_and_tunes_the_pid(protocol_iii, probe, marks):
    p = protocol_iii
    assert p["state"] == "done", p["message"]
    assert 25e-6 < p["final_coarse"] < 30e-6  # tens of stick-slip steps toward the sample, never past it
    assert "contact_detected" in p["events"] and "contact_threshold" in p["events"]
    assert not p["crash"] and p["min_df"] > probe.crash_limit_hz
    assert p["min_gap"] > marks.repulsive_gap_m  # never into hard contact
    pid = p["pid"]
    assert pid is not None and pid["slope_hz_per_m"] < 0  # tuned on the recorded curve (Fig. 20b)
    assert pid["phase_margin_deg"] == pytest.approx(90.0, abs=1.0)
    assert pid["response_time_s"] > 0.1  # paper Section VII-B: response time above 0.1 s


def test_force_control_is_entered_bumplessly(protocol_iii):
    rows, i = protocol_iii["rows"], protocol_iii["entry"]
    ctrl = rows[:, kn.C_CTRL]
    assert np.all(ctrl[:i] == 2) and np.all(ctrl[i:] == 3)  # the selector: controller 2, then force control
    u, ref = rows[:, kn.C_U], rows[:, kn.C_REF]
    before = np.abs(np.diff(u[i - 5000 : i]))  # the last 0.1 s of controller 2 alone
    step = abs(u[i] - u[i - 1])
    assert step <= before.max()  # no larger than the sample-to-sample changes of the loop anyway
    assert step < 1e-3  # V
    assert abs(ref[i] - ref[i - 1]) < 1e-9  # the memory function: the reference carries on
    # nor in the first 10 ms (the PID's proportional kick): the voltage then moves no more than under either loop
    # alone (force control, tuned with the PLL in its model, passes more of the 0.02 Hz noise to the reference
    # than controller 2 holding still: its own jitter, 1 to 2 s after the entry, is the other yardstick)
    during = np.abs(np.diff(u[i + 50_000 : i + 100_000]))
    assert np.abs(np.diff(u[i : i + 500])).max() <= 1.5 * max(before.max(), during.max())


def test_force_control_holds_the_delta_f_setpoint(protocol_iii, probe, sim_default):
    rows, i = protocol_iii["rows"], protocol_iii["entry"]
    t, df = rows[:, kn.C_T], rows[:, kn.C_DF]
    assert t[-1] - t[i] >= 3.0 - 1e-3  # the force phase ran its 3 s
    last = t >= t[-1] - 1.0
    sp = protocol_iii["setpoint"]
    assert sp == -0.2
    assert abs(df[last].mean() - sp) < 0.03  # Hz
    # the residual is the measurement noise (rms 0.02 Hz at the PLL output), not a loop oscillation
    assert 0.5 * probe.noise_hz_rms < df[last].std() < 1.5 * probe.noise_hz_rms
    assert sim_default.probe.noise


@pytest.mark.parametrize("idle_s", [60.0, 300.0])
def test_a_landing_long_after_start_lands_despite_the_delta_f_drift(paper_design, sim_default, marks, idle_s):
    """The PLL's slow drift (2 mHz/s, up to 0.57 Hz) is zeroed before the first extension.

    Without the zeroing phase a landing 60 s after start went through the
    detection and contact thresholds too late and ended in the global abort
    (Delta-f +5 Hz, the tip 9.6 nm from the sample).
    """
    sim = Simulator(paper_design, config=sim_default)
    sim.set_reference("hold", value=0.0)
    sim.advance(int(idle_s / sim.dt))
    assert abs(sim.delta_f_hz) > 0.1  # the drift the landing has to remove
    sim.reset_min_gap()
    sup = land(sim)
    assert sup.state == "landed", sup.message
    assert sim.min_gap_m > marks.repulsive_gap_m
    assert abs(sim.delta_f_hz) < 0.2  # held in the force region, read against the zeroed baseline
