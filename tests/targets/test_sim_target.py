"""The loop runner (SimTarget): its thread does the loop and nothing slow; what an owner adapts, what it lands."""

from __future__ import annotations

import os
import threading
import time

import pytest

from afm.design import load_design
from afm.plans import tuning
from afm.targets.sim import SimTarget
from tests.service.conftest import SIM_SPEED

#: how long the wrapped tuning sleeps before the real one: long enough that a loop blocked by it would stand still
SLOW_S = 0.5


def test_the_pid_tuning_runs_off_the_loop_thread_and_the_loop_advances_meanwhile(monkeypatch):
    target = SimTarget(load_design(), "paper-default", speed=SIM_SPEED)
    real_tune = tuning.tune_on_curve
    seen: dict = {}
    events: list[dict] = []

    def slow_tune(*args):
        # the real tuning, made slower: the loop's own time must go on while it runs
        seen["thread"] = threading.current_thread().name
        seen["policy"] = os.sched_getscheduler(0)  # started by a real-time loop thread, it must not inherit that
        seen["loop_t0"] = target.state().time_s
        time.sleep(SLOW_S)
        seen["loop_t1"] = target.state().time_s
        return real_tune(*args)

    monkeypatch.setattr(tuning, "tune_on_curve", slow_tune)
    target.subscribe(events.append)
    target.start()
    try:
        target.land()
        deadline = time.monotonic() + 120
        while not any("PID tuned" in e.get("message", "") for e in events):
            assert time.monotonic() < deadline, f"no tuning in 120 s; mode {target.state().mode}"
            time.sleep(0.05)
        assert seen["thread"].startswith("afm-sim-tuning"), seen["thread"]
        assert seen["policy"] == os.SCHED_OTHER, seen
        # a loop that waited on the tuning would not have moved at all in those 0.5 s of wall time
        assert seen["loop_t1"] - seen["loop_t0"] > 0.2 * SLOW_S, seen
        assert target.state().mode == "in_contact_region"
    finally:
        target.stop()


def test_the_pace_is_the_speed_asked_and_never_faster():
    """``speed`` simulated seconds per wall-clock second: never ahead of it; behind only by counted misses."""
    with pytest.raises(ValueError, match="speed must be a positive number"):
        SimTarget(load_design(), "paper-default", speed=0)
    target = SimTarget(load_design(), "paper-default", speed=4.0)
    t0 = time.monotonic()
    target.start()
    try:
        time.sleep(1.0)
        st, wall = target.state(), time.monotonic() - t0
        stats = target.stats()
    finally:
        target.stop()
    # the loop computes what is due at each tick: at most one tick (1 ms) ahead of the pace
    assert st.time_s <= 4.0 * (wall + target.tick_s) + 1e-3, (st.time_s, wall)  # + the 10 warm-up samples
    # faster than real time, unless the machine held the loop back: then its misses say so
    assert st.time_s > wall or stats.deadline_misses > 0, (st.time_s, wall, stats)
    assert target.health()["sim_speed"] == 4.0


def test_the_loop_runner_adapts_every_simulator_it_builds_and_lands_only_the_plans_it_was_given():
    from afm.plans.plan import load_plan
    from afm.targets.target import CommandRefused

    built = []

    def adapt(sim):
        built.append(sim)
        sim.set_safety(-0.9, 4.0)  # what an upload would change: the target runs these limits
        return {"c1": 0.0, "c2": 1e-12}

    design = load_design()
    target = SimTarget(design, "paper-default", adapt=adapt, protocols={"mine": load_plan("protocol-ii")})
    assert built == [target.sim] and target.adaptation == {"c1": 0.0, "c2": 1e-12}
    assert target.state().limits.crash_delta_f_hz == -0.9  # the snapshot shows the adapted simulator
    with pytest.raises(CommandRefused, match=r"protocol 'protocol-iii' was not uploaded \(uploaded: mine\)"):
        target.land("protocol-iii")
    # another design: built again, adapted by the new hook, and the new plans replace the old
    target.load_design(
        design, "again", adapt=lambda sim: {"c1": 2.0, "c2": 2.0}, protocols={"other": load_plan("protocol-ii")}
    )
    assert len(built) == 1 and target.adaptation == {"c1": 2.0, "c2": 2.0} and target.state().design_id == "again"
    with pytest.raises(CommandRefused, match=r"uploaded: other\)"):
        target.land("mine")


def test_a_fault_retract_is_reported_whether_or_not_the_tip_had_to_move():
    target = SimTarget(load_design(), "paper-default")
    events: list[dict] = []
    target.subscribe(events.append)
    # retracted and idle: nothing moves, the fault is reported all the same
    assert target.retract_as_fault("link lost: test", "the target's watchdog", "link_lost") is False
    assert events[-1]["kind"] == "fault" and events[-1]["message"] == "link lost: test; the tip was already retracted"
    assert events[-1]["detail"] == {"reason": "link_lost"}
    # approaching: the retract sequence takes over, as a fault, and the state says so before the call returns
    target.land()
    assert target.state().mode == "approaching"
    assert target.retract_as_fault("link lost: again", "the target's watchdog", "link_lost") is True
    st = target.state()
    assert st.mode == "retracting" and st.last_fault == "link lost: again; tip retracted by the target's watchdog"
