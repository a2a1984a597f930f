"""A design the loop could not hold at its rate is refused, by the service's side and by the target's own.

The controllers a target runs are discretised at the target's rate, while a
design job checked them at its spec's ``implementation.sample_rate_hz``.
Before, any stored design was loaded: a small-budget design job's c1 (its
first iteration only, unchecked as implemented) swung the "retracted" tip of
the simulated instrument between -905 and +2175 nm within a second.

The design refused here is :func:`tests.targets.conftest.wrong_sign_design`.
"""

from __future__ import annotations

import re
import time

import pytest

import afm.targets.remote as remote
from afm.design import load_design
from afm.targets.loop_process import LoopProcessTarget
from afm.targets.sim import SimTarget
from afm.targets.target import CommandRefused, TargetOffline, check_runs_at
from afm_shared.schemas import EventMsg
from tests.service.conftest import SIM_SPEED
from tests.targets.conftest import WIDE_LIMITS_REFUSAL, WRONG_SIGN_REFUSAL, wide_limits_design, wrong_sign_design


def test_the_check_refuses_an_unstable_controller_at_every_rate_and_passes_the_paper_design():
    for rate in (5e3, 50e3, 500e3):
        check_runs_at(load_design(), "paper-default", rate)  # stable as implemented on all 90 models
        with pytest.raises(CommandRefused, match=rf"c1 is unstable as implemented at {rate:g} Hz on 90 of its 90"):
            check_runs_at(wrong_sign_design(), "wrong-sign", rate)


def test_the_simulated_target_refuses_it_and_runs_on_with_its_design():
    target = SimTarget(load_design(), "paper-default", speed=SIM_SPEED)
    target.start()
    try:
        t0 = target.state().time_s
        with pytest.raises(CommandRefused, match=WRONG_SIGN_REFUSAL):
            target.load_design(wrong_sign_design(), "wrong-sign")
        deadline = time.monotonic() + 30
        while target.state().time_s <= t0:
            assert time.monotonic() < deadline, "the loop stood still"
            time.sleep(0.05)
        st = target.state()
        assert st.design_id == "paper-default" and st.mode == "retracted"
    finally:
        target.stop()


def _wait(what: str, check, timeout_s: float = 60.0):
    deadline = time.monotonic() + timeout_s
    while not (value := check()):
        assert time.monotonic() < deadline, f"{what}: not after {timeout_s:g} s"
        time.sleep(0.05)
    return value


def _load_once_online(target: LoopProcessTarget, design, design_id: str, timeout_s: float = 120.0) -> None:
    """``target.load_design`` over a link that is up. On a loaded machine the emulator may drop a link that went
    quiet for half a second (its watchdog: the tip retracts) and the link reconnects by itself; these tests look
    for a refusal, and a link lost meanwhile is not one, so the upload is tried again once the link is back."""
    deadline = time.monotonic() + timeout_s
    while True:
        _wait("the loop process online", lambda: target.online)
        try:
            return target.load_design(design, design_id)
        except TargetOffline:
            assert time.monotonic() < deadline, f"the link went offline at every upload for {timeout_s:g} s"


def _retracted_on(target: LoopProcessTarget, design_id: str) -> None:
    """The loop process runs ``design_id``, the tip retracted (read once the link is up)."""
    _wait(
        f"the loop process online, retracted, on {design_id}",
        lambda: target.online and (target.state().design_id, target.state().mode) == (design_id, "retracted"),
    )


def test_the_loop_process_refuses_it_even_when_the_services_check_is_taken_away(monkeypatch):
    target = LoopProcessTarget(load_design(), "paper-default")
    try:
        target.start()
        with pytest.raises(CommandRefused, match=WRONG_SIGN_REFUSAL):  # the service's side, before anything is sent
            _load_once_online(target, wrong_sign_design(), "wrong-sign")
        monkeypatch.setattr(remote, "check_runs_at", lambda *args: None)
        with pytest.raises(CommandRefused, match=WRONG_SIGN_REFUSAL):  # the target's own, in the other process
            _load_once_online(target, wrong_sign_design(), "wrong-sign")
        _retracted_on(target, "paper-default")
    finally:
        target.stop()


def test_a_loop_process_started_with_it_runs_the_fallback_and_says_why():
    """A service starting with it stored as the loop's design (loaded at another rate): the bundled one runs."""
    events: list[dict] = []
    target = LoopProcessTarget(wrong_sign_design(), "wrong-sign", fallback=lambda: (load_design(), "paper-default"))
    # what the state names when the refusal is told (offline still: the fallback is not uploaded yet)
    target.subscribe(lambda e: events.append({**e, "state": target.state()}))
    try:
        target.start()
        _wait("the loop process online", lambda: target.online)
        st = target.state()
        assert st.design_id == "paper-default" and st.mode == "retracted"
        (refused,) = [e for e in events if e["kind"] == "design_refused"]
        assert re.match(WRONG_SIGN_REFUSAL, refused["message"])
        assert refused["message"].endswith("the live loop starts with design paper-default instead")
        assert (refused["state"].mode, refused["state"].design_id) == ("offline", "paper-default")
        # as the service streams it: a kind its clients read (the UI dropped events of kinds the schema lacked)
        EventMsg.model_validate({k: v for k, v in refused.items() if k != "state"})
    finally:
        target.stop()


def test_without_a_design_the_loop_could_hold_nothing_is_uploaded():
    target = LoopProcessTarget(wrong_sign_design(), "wrong-sign")  # no fallback
    try:
        target.start()
        reason = _wait("the link saying why", lambda: target.last_error)
        assert re.match("nothing uploaded: " + WRONG_SIGN_REFUSAL, reason), reason
        assert not target.online and target.child.poll() is None  # the child runs no loop: its tip held retracted
    finally:
        target.stop()


def test_the_emulator_refuses_it_as_its_first_design_when_the_services_check_is_taken_away(monkeypatch):
    """Before, an emulator with no loop yet built one from whatever was uploaded first: this design diverged."""
    monkeypatch.setattr(remote, "check_runs_at", lambda *args: None)
    target = LoopProcessTarget(wrong_sign_design(), "wrong-sign")
    try:
        target.start()
        reason = _wait("the link saying why", lambda: target.last_error)
        assert re.match("the target refused the design wrong-sign: " + WRONG_SIGN_REFUSAL, reason), reason
        assert not target.online and target.child.poll() is None
    finally:
        target.stop()


def test_a_design_whose_model_widens_the_stages_limits_is_refused_by_the_simulated_target():
    """An inline actuator model with +-1000 V and 1 mm: the loop would have clipped and tripped there, not at the
    stage's 0..100 V and 1.5 um (an attacker's design job, then a load, set the live loop's limits so)."""
    target = SimTarget(load_design(), "paper-default", speed=SIM_SPEED)
    with pytest.raises(CommandRefused, match="design wide: its actuator model " + WIDE_LIMITS_REFUSAL):
        target.load_design(wide_limits_design(), "wide")
    lim = target.state().limits
    assert (target.state().design_id, lim.u_min_v, lim.u_max_v, lim.fine_travel_m) == ("paper-default", 0, 100, 1.5e-6)


def test_the_emulator_refuses_an_upload_whose_safety_limits_widen_its_stages():
    """The service cannot know a board's stage: the target refuses (here the emulator, in the loop process)."""
    target = LoopProcessTarget(load_design(), "paper-default")
    try:
        target.start()
        with pytest.raises(CommandRefused, match="design wide: the upload's safety limits " + WIDE_LIMITS_REFUSAL):
            _load_once_online(target, wide_limits_design(), "wide")
        _retracted_on(target, "paper-default")
        lim = target.state().limits
        assert (lim.u_max_v, lim.fine_travel_m) == (100, 1.5e-6)
    finally:
        target.stop()
