"""Operator modes are plan data: each phase declares the mode the loop reports while it runs.

Files written before phases declared a mode are migrated from the phase names
of the product's own plans; any other phase must say its mode.
"""

from __future__ import annotations

import json
import time
import typing
from importlib import resources

import pytest

from afm.design import load_design
from afm.plans.plan import LEGACY_MODES, PhaseMode, PlanError, load_plan, parse_plan, preset_plans
from afm.plans.supervisor import RETRACT_PHASES
from afm.plans.sweep import sweep_plan
from afm.targets.sim import SimTarget
from afm_shared.schemas import SweepRequest
from afm_shared.schemas.loop import LoopMode, LoopState


def _raw(name: str) -> dict:
    return json.loads(load_plan(name).model_dump_json(exclude_none=True))


def test_every_bundled_plan_declares_the_mode_of_each_phase_in_its_file():
    for name in preset_plans():
        raw = json.loads((resources.files("afm") / "data" / "protocols" / f"{name}.json").read_text())
        assert all("mode" in ph for ph in raw["phases"]), name  # in the file, not filled in by the migration


def test_a_phase_mode_is_a_loop_mode_but_the_loops_own_fault_and_offline():
    assert set(typing.get_args(PhaseMode)) == set(typing.get_args(LoopMode)) - {"fault", "offline"}
    assert set(LEGACY_MODES.values()) <= set(typing.get_args(PhaseMode))


def test_the_supervisors_retracts_and_the_sweep_declare_their_modes():
    assert {p.name: p.mode for p in RETRACT_PHASES} == {
        "safety-retract": "retracting",
        "retracted": "retracted",
        "sensor-withdraw": "retracting",
    }
    sweep = sweep_plan(SweepRequest(omega_rad_s=5.0, range_m=200e-9, cycles=1), 0.9e-6, 1.0e-6)
    assert [(p.name, p.mode) for p in sweep.phases] == [
        ("move", "sweeping"),
        ("sweep", "sweeping"),
        ("back", "sweeping"),
        ("hold", "in_contact_region"),
    ]


@pytest.mark.parametrize("name", ["protocol-i", "protocol-ii", "protocol-iii"])
def test_a_file_written_before_modes_is_migrated_to_the_modes_the_bundled_plan_declares(name):
    declared = _raw(name)
    old = json.loads(json.dumps(declared))
    for ph in old["phases"]:
        del ph["mode"]
    assert [p.mode for p in parse_plan(old).phases] == [ph["mode"] for ph in declared["phases"]]


def test_a_phase_the_migration_does_not_know_must_declare_its_mode():
    raw = _raw("protocol-ii")
    raw["phases"][1]["name"] = "my-approach"
    raw["phases"][0]["exits"][0]["next"] = "my-approach"
    del raw["phases"][1]["mode"]
    with pytest.raises(PlanError, match=r"'my-approach' declare no mode.*one of approaching, landing"):
        parse_plan(raw)
    raw["phases"][1]["mode"] = "crashed"
    with pytest.raises(PlanError, match="mode"):
        parse_plan(raw)
    raw["phases"][1]["mode"] = "fault"  # the loop's own: no plan declares it
    with pytest.raises(PlanError, match="mode"):
        parse_plan(raw)


def _wait(target: SimTarget, pred, timeout_s: float = 60.0) -> LoopState:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        st = target.state()
        if pred(st):
            return st
        time.sleep(0.01)
    raise AssertionError(f"not reached in {timeout_s} s; last state: mode {st.mode}, phase {st.phase}")


def test_the_live_loop_reports_the_mode_a_users_phase_declares(tmp_path):
    # phase names the product never used: the mode can only come from the plan
    plan = {
        "format": "afm-protocol/1",
        "name": "names-of-my-own",
        "start": "creep",
        "phases": [
            {
                "name": "creep",
                "mode": "approaching",
                "controller": "c1",
                "reference": {"kind": "hold", "value": 50e-9},
                "exits": [{"when": {"signal": "time_in_phase_s", "op": ">=", "value": 0.2}, "next": "wander"}],
            },
            {"name": "wander", "mode": "landing", "controller": "c2", "reference": {"kind": "hold", "value": 60e-9}},
        ],
    }
    path = tmp_path / "mine.json"
    path.write_text(json.dumps(plan))
    target = SimTarget(load_design(), "paper-default")
    target.start()
    try:
        target.land(str(path))
        st = _wait(target, lambda s: s.phase == "wander")
        assert st.mode == "landing"
        target.retract("test")
        st = _wait(target, lambda s: s.mode == "retracted")
        assert st.phase == "retracted"
    finally:
        target.stop()
