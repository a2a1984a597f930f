"""Injected faults on the simulated AFM, every sample: the tip ends retracted or regulated, never in hard contact.

Each scenario runs the product's own protocols (Protocol II's landing,
Protocol III's landing and force control, a characterisation sweep) with a
fault from the simulation settings, started mid-phase, and checks what the
loop did, what the supervisor reported, and the *true* tip-sample gap of the
simulator (which no controller sees) on every sample from the fault on: it
never goes below the hard-contact point of the probe's curve (18.2 nm, where
Delta-f is back to 0), the depth from which the tip is pressed into the sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from afm.plans.runs import run_plan
from afm.plans.supervisor import Supervisor
from afm.simulation import kernel as kn
from afm.simulation.engine import SensorSupervision, Simulator
from tests.faults.conftest import after, landed_sweep, phase_at, protocol_iii_from, with_faults

DT = 2e-5
#: what each fault kind is: the sensor that fails
SENSOR_OF = {"position_nan": "position", "position_stuck": "position", "delta_f_nan": "delta_f",
             "delta_f_stuck": "delta_f"}  # fmt: skip
PHASE_OF = {"landing": "characterise", "force": "force", "sweep": "sweep"}


@dataclass
class Outcome:
    state: str
    message: str
    events: list[dict]
    switches: list[dict]
    rows: np.ndarray  # every sample from the fault's start on
    phase_names: list[str]

    def kinds(self) -> list[str]:
        return [e["kind"] for e in self.events if e["kind"] not in ("protocol_phase", "switch")]

    @property
    def min_gap_m(self) -> float:
        return float(self.rows[:, kn.C_GAP].min())

    @property
    def final_phase(self) -> str:
        return self.phase_names[int(self.rows[-1, kn.C_PHASE])]

    def first(self, kind: str) -> dict:
        return next(e for e in self.events if e["kind"] == kind)


@pytest.fixture(scope="module")
def scenario(paper_design, sim_config, protocol_ii, protocol_iii, fault_times, landing_baseline, force_baseline,
             sweep_baseline):  # fmt: skip
    """``scenario(where, *faults)``: run ``where`` (landing, force, sweep) with faults starting at ``fault_times``."""
    baselines = {"landing": landing_baseline, "force": force_baseline, "sweep": sweep_baseline.result}

    def run(where: str, *faults: dict) -> Outcome:
        t0 = fault_times[where]
        assert phase_at(baselines[where], t0) == PHASE_OF[where]  # the fault hits the phase it is about
        faults = [{"start_s": t0, **f} for f in faults]
        config = with_faults(sim_config, *faults)
        if where == "sweep":
            res = landed_sweep(paper_design, config).result
        else:
            res, _ = run_plan(paper_design, protocol_ii if where == "landing" else protocol_iii, None, config)
        assert np.all(np.isfinite(res.records)), "an invalid reading must never reach the record as NaN"
        return outcome(res, t0)

    return run


def outcome(res, t0: float) -> Outcome:
    """What happened from ``t0`` on."""
    events = [e for e in res.events if e["time_s"] >= t0]
    switches = [s for s in res.switches if s["time_s"] >= t0]
    return Outcome(res.state, res.message, events, switches, after(res, t0), res.phase_names)


def assert_retracted(out: Outcome) -> None:
    """The retract sequence completed: controller 1 holds the fine stage at 0, the voltage at its lower limit."""
    last = out.rows[-1]
    assert out.final_phase == "retracted", (out.final_phase, out.message)
    assert last[kn.C_CTRL] == 1 and last[kn.C_REF] == 0.0
    assert last[kn.C_U] <= 0.5 and not int(last[kn.C_FLAGS]) & kn.F_RETRACT


# --- sensor faults ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("where", ["landing", "force", "sweep"])
@pytest.mark.parametrize("kind", list(SENSOR_OF))
def test_a_sensor_fault_withdraws_open_loop_then_re_arms_into_the_retract(scenario, where, kind, hard_contact_m,
                                                                         paper_design):  # fmt: skip
    duration = 0.3
    out = scenario(where, {"kind": kind, "duration_s": duration})
    rules = SensorSupervision.for_actuator(paper_design.actuator)
    t0 = out.rows[0, kn.C_T]
    # reported once, as a fault naming the sensor, and no safety limit was needed
    assert out.kinds().count("fault") == 1 and "limit_hit" not in out.kinds()
    fault = out.first("fault")
    assert fault["detail"]["sensors"] == [SENSOR_OF[kind]]
    assert out.state == "fault" and ("Delta-f sensor" if "delta_f" in kind else "position sensor") in out.message
    latency = fault["time_s"] - t0  # events carry the loop's time after the sample that raised them
    if kind.endswith("_nan"):
        assert latency == pytest.approx(DT)  # the very sample
    elif kind == "delta_f_stuck":
        assert latency == pytest.approx(rules.delta_f_stuck_s + DT, abs=1.5 * DT)
    else:  # once the drive has moved the stage by two encoder steps (the force loop regulates on until then)
        assert 0 < latency < duration
    # from detection to re-arm: flagged, controllers frozen, the voltage falling open loop at the bounded rate
    flagged = (out.rows[:, kn.C_FLAGS].astype(int) & kn.F_SENSOR) != 0
    i0, i1 = int(np.argmax(flagged)), len(flagged) - int(np.argmax(flagged[::-1]))
    assert out.rows[i0, kn.C_T] == pytest.approx(fault["time_s"] - DT) and flagged[i0:i1].all()
    u = out.rows[i0:i1, kn.C_U]
    assert np.all(np.diff(u) <= 0) and np.diff(u).min() >= -rules.slew_v_per_s * DT * (1 + 1e-9)
    assert u[-1] == 0.0
    # a ramp, not a step: the stage moves away and does not ring back toward the sample (one encoder step at most)
    z_true = out.rows[i0:i1, kn.C_ZTRUE]
    assert np.max(z_true - np.minimum.accumulate(z_true)) < 5e-9
    # re-armed once the readings were valid again for 50 ms, bumplessly, then retracted on controller 1
    rearm = next(e for e in out.events if e["kind"] == "retract" and e["detail"].get("origin") == "safety")
    assert rearm["time_s"] == pytest.approx(t0 + duration + rules.rearm_s, abs=2 * DT)
    assert [s["jump_v"] for s in out.switches if s.get("rearm")] == [pytest.approx(0.0, abs=0.05)]
    assert_retracted(out)
    assert out.min_gap_m > hard_contact_m


def test_a_sensor_fault_that_outlasts_the_withdraw_keeps_the_voltage_at_its_lower_limit(scenario, hard_contact_m):
    out = scenario("force", {"kind": "delta_f_nan", "duration_s": 1.0})
    flagged = (out.rows[:, kn.C_FLAGS].astype(int) & kn.F_SENSOR) != 0
    held = out.rows[flagged & (out.rows[:, kn.C_T] < out.rows[0, kn.C_T] + 1.0)]
    assert held[-1, kn.C_T] - held[0, kn.C_T] > 0.99  # withdrawn for as long as the reading was not a number
    assert np.all(held[held[:, kn.C_T] > held[0, kn.C_T] + 0.1, kn.C_U] == 0.0)
    assert_retracted(out)
    assert out.min_gap_m > hard_contact_m


def test_a_withdraw_by_a_voltage_step_would_ring_the_tip_back_toward_the_sample(paper_design, sim_config,
                                                                               protocol_iii, fault_times):  # fmt: skip
    """Why the withdraw is a ramp: the same fault with an unbounded slew (a step to 0 V) swings the stage back."""
    protocol = protocol_iii
    config = with_faults(sim_config, {"kind": "delta_f_nan", "start_s": fault_times["force"], "duration_s": 0.05})
    ring_back = {}
    for name, slew in (("ramp", None), ("step", 1e9)):
        sim = Simulator(paper_design, config=protocol.scenario.apply(config))
        if slew is not None:
            sim._sfp[kn.SF_SLEW] = slew
        res = Supervisor(sim, protocol).run()
        flagged = res.records[(res.records[:, kn.C_FLAGS].astype(int) & kn.F_SENSOR) != 0]
        z = flagged[:, kn.C_ZTRUE]
        ring_back[name] = float(np.max(z - np.minimum.accumulate(z)))
    assert ring_back["ramp"] < 5e-9 < 100e-9 < ring_back["step"]


# --- spikes, a particle, the amplifier -------------------------------------------------------------------------------


def force_holds(out: Outcome, probe, setpoint_hz: float = -0.2) -> None:
    """Force control went on to the end of the protocol, Delta-f back at the setpoint."""
    assert out.state == "done" and out.final_phase == "force" and out.kinds() == ["protocol_done"]
    assert out.rows[-1, kn.C_CTRL] == 3
    assert out.rows[-25000:, kn.C_DF].mean() == pytest.approx(setpoint_hz, abs=0.02)


def tripped(out: Outcome, trip: str) -> dict:
    """The loop retracted by itself on ``trip`` (one limit_hit) and the retract sequence completed."""
    hits = [e for e in out.events if e["kind"] == "limit_hit"]
    assert [h["detail"]["trip"] for h in hits] == [trip], out.events
    assert_retracted(out)
    return hits[0]


@pytest.mark.parametrize(
    ("fault", "outcome"),
    [
        ({"kind": "position_spike", "magnitude": 1e-6}, "glitch"),  # would go past the travel limit
        ({"kind": "position_spike", "magnitude": -1e-6}, "glitch"),  # unhandled, it pressed the tip to 14 nm
        ({"kind": "position_spike", "magnitude": -90e-9}, "absorbed"),  # below the glitch size
        ({"kind": "delta_f_spike", "magnitude": -2.0}, "crash"),  # crosses the crash limit
        ({"kind": "delta_f_spike", "magnitude": 6.0}, "abort"),  # beyond the global abort
        ({"kind": "delta_f_spike", "magnitude": -0.5}, "absorbed"),  # one sample: the PID hardly moves
        ({"kind": "delta_f_spike", "magnitude": 0.5}, "absorbed"),
        ({"kind": "delta_f_spike", "magnitude": 4.5}, "repulsion"),  # reads as hard contact under force control
    ],
)
def test_a_one_sample_spike_in_force_control_is_caught_or_absorbed(scenario, fault, outcome, probe, hard_contact_m):
    out = scenario("force", fault)
    t0 = out.rows[0, kn.C_T]
    if outcome == "absorbed":
        force_holds(out, probe)
    elif outcome == "glitch":
        fault = out.first("fault")
        assert fault["time_s"] == pytest.approx(t0 + DT) and fault["detail"]["sensors"] == ["position"]
        assert "jumped" in out.message
        assert_retracted(out)
    else:
        assert tripped(out, outcome)["time_s"] == pytest.approx(t0 + DT)  # in the very sample
    assert out.min_gap_m > hard_contact_m


def test_a_delta_f_spike_during_the_landing_ends_the_characterisation_at_once(scenario, hard_contact_m):
    """-0.5 Hz for one sample reads as the contact threshold: the protocol retracts, safe side, and finishes."""
    out = scenario("landing", {"kind": "delta_f_spike", "magnitude": -0.5})
    threshold = out.first("contact_threshold")
    assert threshold["time_s"] == pytest.approx(out.rows[0, kn.C_T]) and out.state == "done"
    assert out.final_phase == "retract" and out.rows[-1, kn.C_Z] < 200e-9
    assert out.min_gap_m > hard_contact_m


@pytest.mark.parametrize("height_m", [5e-9, 10e-9, 17.5e-9])
def test_a_dust_particle_under_the_regulated_tip_is_absorbed_by_force_control(scenario, height_m, probe,
                                                                             hard_contact_m, force_baseline,
                                                                             fault_times):  # fmt: skip
    """The true gap shrinks by the particle's height; the PLL sees the jump, the force loop backs off by as much."""
    out = scenario("force", {"kind": "dust_particle", "duration_s": 10.0, "magnitude": height_m})
    force_holds(out, probe)
    # at the end, against the same moment of the run without the particle: the tip rides on it
    z_without, z_with = force_baseline.records[-25000:, kn.C_ZTRUE].mean(), out.rows[-25000:, kn.C_ZTRUE].mean()
    assert z_without - z_with == pytest.approx(height_m, abs=1.5e-9)
    assert out.min_gap_m > hard_contact_m


def test_a_particle_taller_than_the_gap_trips_on_repulsion_without_pushing_further(scenario, force_baseline,
                                                                                  fault_times):  # fmt: skip
    """A particle that leaves 10 nm under the regulated tip: hard contact at once (Delta-f is back to 0 at 16 nm),
    which no loop can prevent; the force loop would push on (Delta-f rises toward 0 like far from the sample): the
    repulsion rule retracts first."""
    t0 = fault_times["force"]
    gap_before = force_baseline.records[np.searchsorted(force_baseline.records[:, kn.C_T], t0), kn.C_GAP]
    height = float(gap_before) - 10e-9
    out = scenario("force", {"kind": "dust_particle", "duration_s": 10.0, "magnitude": height})
    hit = tripped(out, "repulsion")
    assert hit["time_s"] - t0 < 0.01
    assert out.min_gap_m > gap_before - height - 1e-9  # no deeper than the particle itself put it


def test_a_dust_particle_during_the_landing_reaches_the_contact_threshold_early(scenario, hard_contact_m):
    out = scenario("landing", {"kind": "dust_particle", "duration_s": 10.0, "magnitude": 20e-9})
    assert out.state == "done" and "contact_threshold" in out.kinds() and "limit_hit" not in out.kinds()
    assert out.final_phase == "retract"
    assert out.min_gap_m > hard_contact_m


def test_a_detection_the_characterisation_cannot_confirm_is_retried_and_the_tip_lands(paper_design, sim_config,
                                                                                     marks):  # fmt: skip
    """A particle of 300 nm under the approaching tip (gone 0.3 s after it is detected) makes Protocol III detect 300 nm
    before the sample, farther than its growing sine reaches (detection + 200 nm); the same happens when noise on the
    electrostatic tail crosses the detection threshold early. The plan withdraws under controller 1 and extends again,
    without a coarse step: the tip lands on the real sample, and the PID is tuned on the second characterisation.
    The particle stays 2 s: the crash guard slows the tip to 61 nm/s where it is first felt (1.4 s), and the plan's
    detection (-0.1 Hz held 50 ms) comes 0.6 s later, 45 nm further; one gone by 1.7 s is never detected."""
    config = with_faults(sim_config, {"kind": "dust_particle", "start_s": 0.3, "duration_s": 2.0, "magnitude": 300e-9})
    res, _ = run_plan(paper_design, protocol_iii_from(1e-6), None, config)
    kinds = [e["kind"] for e in res.events if e["kind"] not in ("protocol_phase", "switch")]
    assert res.state == "done", res.message
    assert kinds[:4] == ["contact_detected", "limit_hit", "contact_detected", "contact_threshold"], kinds
    first, second = (e["detail"]["z_m"] for e in res.events if e["kind"] == "contact_detected")
    assert second - first > 250e-9  # the first detection was the particle, the second the sample
    phases = [e["detail"].get("phase") for e in res.events if e["kind"] == "protocol_phase"]
    assert phases[phases.index("characterise") + 1] == "retry" and "coarse" not in phases
    assert np.all(res.records[:, kn.C_COARSE] == res.records[0, kn.C_COARSE])
    assert res.records[:, kn.C_GAP].min() > marks.periodic_contact_gap_m
    # the characterisation's samples, and only they, carry the recording flag the UI draws Delta-f(z) from
    flagged = (res.records[:, kn.C_FLAGS].astype(np.int64) & kn.F_RECORD) != 0
    codes = res.records[:, kn.C_PHASE].astype(int)
    assert {res.phase_names[c] for c in np.unique(codes[flagged])} == {"characterise", "retreat"}
    assert not flagged[np.isin(codes, [res.phase_names.index(p) for p in ("extend", "retry", "landed", "force")])].any()


@pytest.mark.parametrize("duration_s", [0.03, 1.0])
def test_an_amplifier_clamped_in_force_control_trips_before_it_can_step_back(scenario, duration_s, hard_contact_m):
    """The output falls to 5 V: a trip within 0.1 ms; left alone, its recovery would step the voltage back up."""
    out = scenario("force", {"kind": "amplifier_clamp", "duration_s": duration_s, "magnitude": 5.0})
    hit = tripped(out, "amplifier")
    assert hit["time_s"] - out.rows[0, kn.C_T] == pytest.approx(1e-4 + DT, abs=1.5 * DT)
    assert out.min_gap_m > hard_contact_m


def test_an_amplifier_clamped_during_the_approach_trips_on_saturation(paper_design, sim_config, protocol_ii,
                                                                     hard_contact_m):  # fmt: skip
    """Capped at 20 V from the start, the stage never reaches the sample: after 0.1 s at the cap, retracted."""
    config = with_faults(sim_config, {"kind": "amplifier_clamp", "start_s": 0.0, "duration_s": 5.0, "magnitude": 20.0})
    res, _ = run_plan(paper_design, protocol_ii, None, config)
    out = outcome(res, 0.0)
    hit = tripped(out, "saturation")
    # held at the cap from the first sample of the last stretch of saturated samples before the trip
    rows = out.rows[out.rows[:, kn.C_T] < hit["time_s"]]
    capped = ((rows[:, kn.C_FLAGS].astype(int) & kn.F_SAT) != 0) & (rows[:, kn.C_U] == 20.0)
    start = len(capped) - int(np.argmin(capped[::-1]))
    assert capped[start:].all() and hit["time_s"] - rows[start, kn.C_T] == pytest.approx(0.1 + DT, abs=1.5 * DT)
    assert out.rows[:, kn.C_U].max() <= 20.0 and out.min_gap_m > hard_contact_m


@pytest.mark.parametrize("gain", [0.0, 0.5])
def test_an_actuator_that_loses_its_gain_in_force_control_ends_retracted(scenario, gain, hard_contact_m):
    """The stage drops back at once: the position reading jumps; the loop withdraws open loop, then retracts."""
    out = scenario("force", {"kind": "actuator_gain", "duration_s": 10.0, "magnitude": gain})
    assert out.first("fault")["detail"]["sensors"] == ["position"]
    assert_retracted(out)
    assert out.min_gap_m > hard_contact_m


# --- no false alarm --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("ideal", [False, True])
def test_at_rest_and_in_motion_the_sensor_supervision_raises_no_false_alarm(paper_design, sim_config, ideal):
    """A 5 nm encoder at rest gives the same reading for seconds, a noiseless simulation repeats Delta-f: no fault."""
    config = sim_config.linear().model_copy(update={"quantisation": sim_config.quantisation}) if ideal else sim_config
    sim = Simulator(paper_design, config=config)
    statuses = set()
    for ref, seconds in ((0.0, 2.0), (500e-9, 3.0), (503e-9, 3.0), (0.0, 2.0)):  # rest, a move, 3 nm, back
        sim.set_reference("hold", value=ref)
        for _ in range(round(seconds / 0.1)):
            statuses.add(sim.advance(5000)[0])
    assert statuses == {kn.RAN} and sim.sensor_fault is None and sim.trip is None


def test_the_supervision_rules_follow_from_the_actuator(paper_design):
    rules = SensorSupervision.for_actuator(paper_design.actuator)
    assert rules.slew_v_per_s == pytest.approx(5e-9 * 2 * np.pi * 1500 / (2 * 32.4e-9))  # 727 V/s
    assert rules.stuck_dv_v == pytest.approx(2 * 5e-9 / 12.4e-9)  # two encoder steps at the smallest slope
    assert rules.position_jump_m == pytest.approx(100e-9)
    # the residual ringing of the withdraw stays within one encoder step on the worst model of the box
    assert 2 * 32.4e-9 * rules.slew_v_per_s / (2 * np.pi * 1500) == pytest.approx(5e-9)


def test_the_kernel_flags_are_the_telemetry_flags():
    from afm_shared.schemas.loop import (
        FLAG_CONTACT,
        FLAG_CRASH,
        FLAG_RECORDING,
        FLAG_RETRACTING,
        FLAG_SATURATED,
        FLAG_SENSOR_FAULT,
    )  # fmt: skip

    assert (kn.F_SAT, kn.F_CRASH, kn.F_CONTACT, kn.F_RETRACT, kn.F_RECORD, kn.F_SENSOR) == (
        FLAG_SATURATED, FLAG_CRASH, FLAG_CONTACT, FLAG_RETRACTING, FLAG_RECORDING, FLAG_SENSOR_FAULT,
    )  # fmt: skip
