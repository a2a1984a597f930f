"""Safety rules that hold whatever the protocol: crash limit, global abort, travel limit, coarse-step
interlock, approach and protocol watchdogs, the operator's retract."""

from __future__ import annotations

import numpy as np
import pytest

from afm.errors import AFMError
from afm.plans import load_plan, parse_plan
from afm.plans.supervisor import Supervisor
from afm.simulation import kernel as kn
from afm.simulation.config import CoarseCfg
from afm.simulation.engine import Simulator


def _with_gap(config, gap_m: float):
    return config.model_copy(update={"sample": config.sample.model_copy(update={"initial_gap_m": gap_m})})


def _back_within(sim, seconds: float = 0.5) -> bool:
    """Controller 1 holding 0 brings the stage back within ``seconds``: its take-over after the fast
    withdraw of controller 2 first pushes the stage out again (~70 nm on the nominal model, ~0.1 s)."""
    end = sim.time_s + seconds
    while not sim.fine_retracted and sim.time_s < end:
        sim.advance(500)
    return sim.fine_retracted


def _drive_c2_toward_the_sample(design, config, gap0: float, target_gap: float, seconds: float):
    """Controller 2 held at a reference that would put the tip at ``target_gap``; returns the sim and its rows.

    The crash guard is taken away (it would hold the tip back long before): these tests show what the rules
    behind it do on their own.
    """
    sim = Simulator(design, config=_with_gap(config, gap0), crash_guard=False)
    sim.switch_to("c2")
    sim.set_reference("hold", value=gap0 - target_gap)
    blocks, statuses = [], []
    while sim.time_s < seconds:
        status, _, rec = sim.advance(2000)
        blocks.append(rec.data)
        statuses.append(status)
    return sim, np.vstack(blocks), statuses


def test_the_crash_limit_retracts_within_the_sample_that_crosses_it(paper_design, sim_default, marks, probe):
    # aim into the adhesive well between the inflection and the minimum: Delta-f ends beyond the crash limit
    target = 0.5 * (marks.inflection_gap_m + marks.minimum_gap_m)
    sim, r, statuses = _drive_c2_toward_the_sample(paper_design, sim_default, 300e-9, target, 0.1)
    assert statuses.count(kn.CRASHED) == 1
    df, flags = r[:, kn.C_DF], r[:, kn.C_FLAGS].astype(int)
    crossed = np.nonzero(df <= probe.crash_limit_hz)[0]
    assert crossed.size, "the test never reached the crash limit"
    i = int(crossed[0])
    assert flags[i] & kn.F_CRASH  # the very sample that crossed
    assert not np.any(flags[:i] & kn.F_CRASH) and np.all(r[:i, kn.C_REF] == pytest.approx(300e-9 - target))
    after = r[i:]
    assert np.all(after[:, kn.C_CTRL] == 2)  # controller 2 online ...
    assert np.all(after[:, kn.C_REF] == 0.0)  # ... with reference 0, from that sample on
    assert np.all(after[:, kn.C_FLAGS].astype(int) & kn.F_RETRACT)
    # and it withdrew: the amplifier at 0 V within 65 ms (what is left is the hysteresis' remanent extension)
    assert sim.fine_retracted and r[-1, kn.C_GAP] > 200e-9
    assert sim.switches[-1] == {"time_s": sim.switches[-1]["time_s"], "from": "c2", "to": "c2", "jump_v": 0.0,
                                "safety": True}  # fmt: skip


def test_the_global_abort_trips_when_the_crash_limit_is_out_of_the_way(paper_design, sim_default, marks, probe):
    sim = Simulator(paper_design, config=_with_gap(sim_default, 300e-9), crash_guard=False)
    sim.set_safety(crash_df=-100.0)  # only the |Delta-f| guard is left
    sim.switch_to("c2")
    sim.set_reference("hold", value=300e-9 - 10e-9)  # 10 nm gap: hard contact, Delta-f far positive
    rows = []
    while sim.time_s < 0.2:
        status, _, rec = sim.advance(2000)
        rows.append(rec.data)
        if status == kn.CRASHED:
            break
    r = np.vstack(rows)
    assert status == kn.CRASHED and abs(sim.delta_f_hz) >= probe.abort_abs_hz
    assert r[-1, kn.C_FLAGS].astype(int) & kn.F_CRASH and r[-1, kn.C_REF] == 0.0
    assert r[:, kn.C_GAP].min() > 0  # caught before the tip went through the sample


RECKLESS = {
    "format": "afm-protocol/1",
    "name": "reckless",
    "start": "push",
    "scenario": {"initial_gap_m": 300e-9, "probe": True},
    "phases": [{"name": "push", "mode": "landing", "controller": "c2", "reference": {"kind": "hold", "value": 300e-9}}],
}


def test_a_protocol_that_pushes_into_the_sample_is_held_back_by_the_crash_guard(paper_design, sim_default, probe):
    """A hold at the sample itself: the guard slows the tip once the probe feels the sample and freezes it."""
    sim = Simulator(paper_design, config=parse_plan(RECKLESS).scenario.apply(sim_default))
    sup = Supervisor(sim, parse_plan(RECKLESS))
    sup.start()
    limited = False
    while sim.time_s < 2.0:
        sup.step(1000)
        limited |= bool(sim.ist[kn.LIMITED])
        assert sim.min_gap_m > probe.periodic_contact_gap_m + 1e-9  # never touched
    assert sup.state == "running" and limited  # no trip: the guard holds the tip back
    assert sim.guard_state in ("feels", "frozen") and sim.delta_f_estimate_hz > sim.guard.guard_hz


def test_a_crash_in_a_protocol_ends_retracted_with_controller_1_at_0(paper_design, sim_default):
    """The supervisor's side of a trip: a protocol that pushes on (a hold 30 nm past the contact point)."""
    raw = RECKLESS
    sim = Simulator(paper_design, config=parse_plan(raw).scenario.apply(sim_default), crash_guard=False)
    res = Supervisor(sim, parse_plan(raw)).run(max_time_s=2.0)
    # without the crash guard controller 2 rushes through the well faster than the PLL (17.5 ms) can show
    # it: the |Delta-f| guard catches the repulsion instead (probe.py explains the physics)
    assert res.state == "fault" and "global abort" in res.message
    assert [e["kind"] for e in res.events].count("limit_hit") == 1
    assert sim.online == "c1" and sim.z_ref_m == 0.0 and sim.fine_retracted and not sim.retracting
    assert res.records[:, kn.C_GAP].min() > -5e-9  # caught within nanometres of hard contact, as documented


def test_the_coarse_stage_never_steps_toward_the_sample_with_the_fine_stage_extended(paper_design, sim_default):
    cfg = _with_gap(sim_default, 100e-6)
    sim = Simulator(paper_design, config=cfg)
    sim.set_reference("hold", value=500e-9)
    sim.advance(round(1.0 / sim.dt))  # into unexplored ground at the crash guard's speed
    assert sim.z_m > 400e-9 and not sim.fine_retracted
    assert sim.coarse_step(+1) is False
    assert sim.ist[kn.COARSE_REFUSED] == 1
    sim.advance(round(0.01 / sim.dt))
    assert sim.coarse_m == 0.0 and not sim.coarse_moving
    # once the fine stage is back at 0 the same step is accepted: ~0.8 um, smaller than the fine travel
    sim.set_reference("hold", value=0.0)
    sim.advance(round(0.3 / sim.dt))
    assert sim.fine_retracted
    assert sim.coarse_step(+1) is True
    sim.advance(round(0.01 / sim.dt))
    step = cfg.coarse.step_m
    assert step * (1 - 5 * cfg.coarse.step_jitter) < sim.coarse_m < step * (1 + 5 * cfg.coarse.step_jitter)
    assert sim.coarse_m < sim.fine_travel


def test_a_coarse_step_is_refused_when_the_stage_is_disabled(paper_design, sim_default):
    sim = Simulator(paper_design, config=sim_default.model_copy(update={"coarse": CoarseCfg(enabled=False)}))
    with pytest.raises(AFMError, match="disabled"):
        sim.coarse_step(+1)


def test_a_protocol_that_steps_coarse_with_the_fine_stage_out_faults_and_retracts(paper_design, sim_default):
    raw = {
        "format": "afm-protocol/1",
        "name": "careless",
        "start": "out",
        "scenario": {"initial_gap_m": 100e-6},
        "phases": [
            {
                "name": "out",
                "mode": "approaching",
                "controller": "c1",
                "reference": {"kind": "hold", "value": 600e-9},
                "exits": [{"when": {"signal": "z_m", "op": ">=", "value": 550e-9, "hold_s": 0.01}, "next": "step"}],
            },
            {
                "name": "step",
                "mode": "approaching",
                "controller": "c1",
                "reference": {"kind": "hold", "value": 600e-9},
                "actions": [{"action": "coarse_step", "direction": 1}],
            },
        ],
    }
    p = parse_plan(raw)
    sim = Simulator(paper_design, config=p.scenario.apply(sim_default))
    res = Supervisor(sim, p).run(max_time_s=3.0)
    assert res.state == "fault" and "coarse step refused" in res.message
    assert sim.coarse_m == 0.0 and sim.online == "c1" and sim.z_ref_m == 0.0 and _back_within(sim)


def _protocol_iii(**changes):
    raw = load_plan("protocol-iii").model_dump(mode="json")
    for phase, field, value in changes.get("phase", []):
        next(p for p in raw["phases"] if p["name"] == phase)[field] = value
    raw.update(changes.get("top", {}))
    return parse_plan(raw)


def test_the_approach_watchdog_stops_an_endless_woodpecker(paper_design, sim_default):
    """Protocol III from 300 um with at most 3 coarse steps allowed: no sample within reach -> fault, retracted."""
    p = _protocol_iii(phase=[("coarse", "max_visits", 3)])
    sim = Simulator(paper_design, config=p.scenario.apply(sim_default))
    sup = Supervisor(sim, p)
    res = sup.run()
    assert res.state == "fault" and "approach watchdog" in res.message
    assert sup.visits["coarse"] == 4  # the fourth entry is refused
    assert sup.current.name == "retracted" and sim.online == "c1" and sim.z_ref_m == 0.0 and sim.fine_retracted
    assert 3 * 0.7e-6 < sim.coarse_m < 3 * 0.9e-6  # three steps were made, no more
    assert res.records[-1, kn.C_T] < 10.0  # it stopped at once, not at the protocol's 3000 s watchdog


def test_the_protocol_watchdog_stops_a_protocol_that_runs_too_long(paper_design, sim_default):
    p = _protocol_iii(top={"watchdog_s": 2.0})
    sim = Simulator(paper_design, config=p.scenario.apply(sim_default))
    res = Supervisor(sim, p).run()
    assert res.state == "fault" and "protocol watchdog" in res.message
    assert 2.0 <= res.records[-1, kn.C_T] < 3.0
    assert sim.online == "c1" and sim.z_ref_m == 0.0 and sim.fine_retracted


def test_the_operators_retract_is_always_accepted_and_ends_retracted(paper_design, sim_default):
    p = load_plan("protocol-ii")
    sim = Simulator(paper_design, config=p.scenario.apply(sim_default))
    sup = Supervisor(sim, p)
    sup.start()
    while sup.current.name != "characterise":  # controller 2 near the sample, sine running
        sup.step(1000)
        assert sim.time_s < 3.0
    sup.step(round(0.3 / sim.dt))
    assert sim.online == "c2" and sim.z_m > 700e-9
    sup.retract("operator")
    sup.step(1)
    assert sup.state == "retracting" and sim.online == "c2" and sim.z_ref_m == 0.0  # fast withdraw first
    res = sup.run()
    assert res.state == "retracted" and sup.finished
    assert sup.current.name == "retracted" and sim.online == "c1" and sim.z_ref_m == 0.0 and _back_within(sim)
    kinds = [e["kind"] for e in res.events]
    assert kinds.count("retract") == 2  # requested, then done
    assert res.records[:, kn.C_DF].min() > sim.crash_df
    # a retract of a supervisor that never started is accepted too
    idle = Supervisor(Simulator(paper_design, config=sim_default), p)
    idle.retract("operator")
    assert idle.run().state == "retracted"


def test_a_protocol_started_after_an_unsupervised_trip_has_its_safety_rules_armed(paper_design, sim_default, marks):
    """The live loop may trip with no protocol running; the next protocol must not inherit a disarmed loop."""
    target = 0.5 * (marks.inflection_gap_m + marks.minimum_gap_m)
    sim, _, statuses = _drive_c2_toward_the_sample(paper_design, sim_default, 300e-9, target, 0.15)
    assert kn.CRASHED in statuses and sim.retracting
    raw = {
        "format": "afm-protocol/1",
        "name": "reckless",
        "start": "push",
        "phases": [
            {"name": "push", "mode": "landing", "controller": "c2", "reference": {"kind": "hold", "value": 300e-9}}
        ],
    }
    res = Supervisor(sim, parse_plan(raw)).run(max_time_s=2.0)
    assert res.state == "fault" and "tip retracted" in res.message  # tripped again, and retracted
    assert [e["kind"] for e in res.events].count("limit_hit") == 1
    assert res.records[:, kn.C_GAP].min() > -5e-9
