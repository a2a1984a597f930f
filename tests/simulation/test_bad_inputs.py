"""Bad input is refused before anything runs, with the problem named; a diverging run is reported, not recorded."""

from __future__ import annotations

import copy
import json
import math
import re

import numpy as np
import pytest

from afm.design import load_design
from afm.errors import DesignFileError, ModelFileError
from afm.plans import PlanError, load_plan, parse_plan, preset_plans
from afm.plans.runs import run_plan
from afm.plans.supervisor import Supervisor
from afm.simulation import kernel as kn
from afm.simulation.config import load_sim_config, parse_sim_config
from afm.simulation.engine import Simulator


def _mutated(raw: dict, path: tuple, value) -> dict:
    d = copy.deepcopy(raw)
    node = d
    for k in path[:-1]:
        node = node[k]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return d


_DELETE = object()


@pytest.fixture(scope="module")
def p2_raw():
    return load_plan("protocol-ii").model_dump(mode="json")


# --- protocols ------------------------------------------------------------------------------------------------


def test_the_presets_are_the_papers_three_protocols():
    assert preset_plans() == ["protocol-i", "protocol-ii", "protocol-iii"]
    for name in preset_plans():
        assert load_plan(name).name == name


def test_an_unknown_protocol_is_refused_with_the_choices(tmp_path):
    with pytest.raises(PlanError, match="unknown protocol 'protocol-iv'; presets: protocol-i, protocol-ii"):
        load_plan("protocol-iv")
    with pytest.raises(PlanError, match="does not exist"):
        load_plan(tmp_path / "mine.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(PlanError, match="cannot read protocol file"):
        load_plan(bad)
    bad.write_text("[1, 2]")
    with pytest.raises(PlanError, match="must be a JSON object"):
        load_plan(bad)


def test_a_users_protocol_file_runs_like_a_preset(tmp_path, p2_raw):
    path = tmp_path / "mine.json"
    path.write_text(json.dumps({**p2_raw, "name": "mine"}))
    assert load_plan(path).name == "mine"


def test_unknown_phases_are_refused(p2_raw):
    p = parse_plan(p2_raw)
    with pytest.raises(PlanError, match="unknown phase 'landing'"):
        p.phase("landing")
    cases = [
        (("start",), "landing", "start phase 'landing' is not defined"),
        (("phases", 0, "exits", 0, "next"), "landing", "exit to unknown phase 'landing'"),
        (("phases", 1, "name"), "approach", "phase names must be unique"),
    ]
    for path, value, message in cases:
        with pytest.raises(PlanError, match=message):
            parse_plan(_mutated(p2_raw, path, value))
    raw = _mutated(p2_raw, ("phases", 0, "actions"), [{"action": "tune_pid", "from_phases": ["nowhere"]}])
    with pytest.raises(PlanError, match="action uses unknown phase 'nowhere'"):
        parse_plan(raw)


@pytest.mark.parametrize(
    ("path", "value", "named"),
    [
        (("phases", 1, "reference", "omega_rad_s"), math.nan, "omega_rad_s"),
        (("phases", 1, "reference", "omega_rad_s"), 0.0, "omega_rad_s"),
        (("phases", 1, "reference", "omega_rad_s"), math.inf, "omega_rad_s"),
        (("phases", 1, "reference", "max_amplitude_m"), 2e-6, "max_amplitude_m"),
        (("phases", 1, "reference", "amplitude_rate_m_per_s"), -1e-8, "amplitude_rate_m_per_s"),
        (("phases", 1, "reference", "center", "offset_m"), math.inf, "offset_m"),
        (("phases", 1, "reference", "kind"), "triangle", "kind"),
        (("phases", 1, "reference", "omega_rad_s"), _DELETE, "needs omega_rad_s"),
        (("phases", 0, "reference", "value"), math.nan, "value"),
        (("phases", 0, "exits", 0, "when", "value"), math.inf, "value"),
        (("phases", 0, "exits", 0, "when", "hold_s"), -0.1, "hold_s"),
        (("phases", 0, "exits", 0, "when", "signal"), "force_n", "signal"),
        (("phases", 0, "exits", 0, "when", "op"), "<", "op"),
        (("phases", 0, "controller"), "c3", "controller"),
        (("phases", 0, "max_visits"), 0, "max_visits"),
        (("phases", 0, "name"), "Approach now", "name"),
        (("phases", 0, "colour"), "red", "colour"),
        (("watchdog_s",), 0.0, "watchdog_s"),
        (("watchdog_s",), math.nan, "watchdog_s"),
        (("scenario", "initial_gap_m"), -1e-6, "initial_gap_m"),
        (("format",), "afm-protocol/0", "format"),
        # a position is a number or anchored: a mistake is named in the form it is written in, and only there
        (("phases", 0, "reference", "value"), {"anchor": "z_at_entri"}, r"value\.anchored\.anchor: Input should be "),
        (("phases", 0, "reference", "value"), "far", r"reference\.value: a number is expected, not the string 'far'$"),
        (
            ("phases", 0, "exits", 0, "when", "value"),
            {"anchor": "detection_z", "offset": 1},
            r"when\.value\.anchored\.offset: Extra inputs are not permitted$",
        ),
        # true is no number (pydantic would take it for 1 rad/s, 1 visit)
        (("phases", 1, "reference", "omega_rad_s"), True, r"omega_rad_s: a number is expected, not true or false$"),
        (("phases", 0, "max_visits"), True, r"max_visits: an integer is expected, not true or false$"),
    ],
)
def test_a_bad_protocol_parameter_is_named(p2_raw, path, value, named):
    with pytest.raises(PlanError, match=named) as err:
        parse_plan(_mutated(p2_raw, path, value), "mine.json")
    assert str(err.value).startswith("mine.json: ")


def test_bad_ramps_and_force_phases_are_refused(p2_raw):
    ramp = {"kind": "ramp", "end": 0.0, "rate_m_per_s": 0.0}
    with pytest.raises(PlanError, match="non-zero rate"):
        parse_plan(_mutated(p2_raw, ("phases", 2, "reference"), ramp))
    with pytest.raises(PlanError, match="rate_m_per_s"):
        parse_plan(_mutated(p2_raw, ("phases", 2, "reference"), {**ramp, "rate_m_per_s": 10.0}))
    force = {"name": "force", "controller": "force", "setpoint_hz": math.nan}
    good = {**ramp, "rate_m_per_s": -1e-7}
    parse_plan(_mutated(p2_raw, ("phases", 2, "reference"), good))
    with pytest.raises(PlanError, match="setpoint_hz"):
        parse_plan(_mutated(p2_raw, ("phases", 2), force))
    with pytest.raises(PlanError, match="needs setpoint_hz"):
        parse_plan(_mutated(p2_raw, ("phases", 2), {**force, "setpoint_hz": None}))
    # one complaint, in the user's words: not one per form of the union, nor true taken for +1 Hz
    with pytest.raises(PlanError, match=r"setpoint_hz: a value in Hz or 'current', not 'curent'$"):
        parse_plan(_mutated(p2_raw, ("phases", 2), {**force, "setpoint_hz": "curent"}))
    with pytest.raises(PlanError, match=r"setpoint_hz: a number is expected, not true or false$"):
        parse_plan(_mutated(p2_raw, ("phases", 2), {**force, "setpoint_hz": True}))
    with pytest.raises(PlanError, match="takes its reference from the PID"):
        parse_plan(_mutated(p2_raw, ("phases", 2), {**force, "setpoint_hz": -0.2, "reference": good}))


@pytest.mark.parametrize("setpoint_hz", [-3.0, -0.45, 0.0, 1.0])
def test_a_force_setpoint_outside_the_probes_safe_range_is_refused_before_anything_runs(
    paper_design, sim_default, setpoint_hz
):
    """Protocol III's force phase at a setpoint the loop would refuse an operator (-0.4..-0.1 Hz, the probe file)."""
    raw = load_plan("protocol-iii").model_dump(mode="json")
    force = next(i for i, p in enumerate(raw["phases"]) if p["controller"] == "force")
    p = parse_plan(_mutated(raw, ("phases", force, "setpoint_hz"), setpoint_hz))
    message = rf"phase 'force': force setpoint {setpoint_hz:g} Hz is outside the probe's safe range -0\.4\.\.-0\.1 Hz"
    sim = Simulator(paper_design, config=sim_default)
    with pytest.raises(PlanError, match=message):
        Supervisor(sim, p)
    assert sim.time_s == 0.0
    with pytest.raises(PlanError, match=message):
        run_plan(paper_design, p, None, sim_default)


def test_a_force_phase_at_the_current_delta_f_outside_the_safe_range_faults_instead_of_regulating(
    paper_design, sim_default
):
    """'current' is read when the phase starts: in free space (about 0 Hz) the PID would push the tip toward
    the repulsive side, deeper than any landing goes; the run retracts with the reason instead."""
    plan = parse_plan(
        {
            "name": "force-from-free-space",
            "start": "hold",
            "phases": [
                {
                    "name": "hold",
                    "controller": "c2",
                    "reference": {"kind": "hold", "value": 0.2e-6},
                    "exits": [{"when": {"signal": "time_in_phase_s", "op": ">=", "value": 0.05}, "next": "force"}],
                },
                {"name": "force", "controller": "force", "setpoint_hz": "current"},
            ],
        }
    )
    res, summary = run_plan(paper_design, plan, None, sim_default, max_time_s=1.0)
    assert res.state == "fault", (res.state, res.message)
    assert re.search(r"phase 'force': its force setpoint 'current' reads -?[0-9.e-]+ Hz, outside the probe's "
                     r"safe range -0\.4\.\.-0\.1 Hz", res.message), res.message  # fmt: skip
    ctrl = res.records[:, kn.C_CTRL]
    assert not np.any(ctrl == kn.CTRL_FORCE)  # never regulated
    assert res.records[-1, kn.C_REF] == 0.0 and summary["touched"] is False


@pytest.mark.parametrize(
    "reference",
    [
        {"kind": "hold", "value": 2e-6},
        {"kind": "hold", "value": -1e-8},
        {"kind": "ramp", "start": 0.0, "rate_m_per_s": 1e-6, "end": 1.6e-6},
        {"kind": "sine", "center": 1.4e-6, "amplitude_m": 0.2e-6, "omega_rad_s": 1.0},
        {"kind": "growing_sine", "center": 0.1e-6, "omega_rad_s": 1.0, "amplitude_rate_m_per_s": 1e-7,
         "max_amplitude_m": 0.3e-6},
    ],
)  # fmt: skip
def test_a_reference_outside_the_fine_travel_is_refused_before_anything_runs(
    p2_raw, paper_design, sim_default, fine_travel, reference
):
    p = parse_plan(_mutated(p2_raw, ("phases", 0, "reference"), reference))
    with pytest.raises(PlanError, match=r"phase 'approach': reference .* nm is outside the fine travel 0\.\.1500 nm"):
        p.check_travel(fine_travel)
    sim = Simulator(paper_design, config=sim_default)
    with pytest.raises(PlanError, match="outside the fine travel"):
        Supervisor(sim, p)
    assert sim.time_s == 0.0
    with pytest.raises(PlanError, match="outside the fine travel"):
        run_plan(paper_design, p, None, sim_default)


def test_the_presets_stay_inside_the_fine_travel(fine_travel):
    for name in preset_plans():
        load_plan(name).check_travel(fine_travel)


# --- simulation settings --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sim_raw():
    return load_sim_config().model_dump(mode="json")


@pytest.mark.parametrize(
    ("path", "value", "named"),
    [
        (("sample_rate_hz",), math.nan, "sample_rate_hz"),
        (("sample_rate_hz",), math.inf, "sample_rate_hz"),
        (("sample_rate_hz",), 1e9, "sample_rate_hz"),
        (("sensor_noise", "rms_m"), math.inf, "sensor_noise.rms_m"),
        (("sensor_noise", "rms_m"), 1e-3, "sensor_noise.rms_m"),  # a unit slip (mm)
        (("hysteresis", "n_operators"), 1, "hysteresis.n_operators"),
        (("hysteresis", "max_threshold_v"), math.nan, "hysteresis.max_threshold_v"),
        (("drift", "period_s"), 0.0, "drift.period_s"),
        (("coarse", "step_m"), 2e-6, "coarse.step_m"),  # larger than the fine travel: the woodpecker would skip
        (("sample", "initial_gap_m"), 0.0, "sample.initial_gap_m"),
        (("sample", "initial_gap_m"), math.nan, "sample.initial_gap_m"),
        (("seed",), -1, "seed"),
        (("format",), "afm-sim/2", "format"),
        (("saturation", "on"), True, "saturation.on"),
        (("sensor_noise", "rms_m"), True, "sensor_noise.rms_m: a number is expected, not true or false"),
        (("extra",), 1, "extra"),
    ],
)
def test_a_bad_simulation_setting_is_named(sim_raw, path, value, named):
    with pytest.raises(ModelFileError, match=named.replace(".", r"\.")) as err:
        parse_sim_config(_mutated(sim_raw, path, value), "sim.json")
    assert str(err.value).startswith("sim.json: ")


def test_unreadable_simulation_settings_are_refused(tmp_path):
    with pytest.raises(ModelFileError, match="does not exist"):
        load_sim_config(tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(ModelFileError, match="cannot read"):
        load_sim_config(bad)
    bad.write_text("3")
    with pytest.raises(ModelFileError, match="must be a JSON object"):
        load_sim_config(bad)


# --- design documents -------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d["c2"].update(Ac=d["c2"]["Ac"][:-1]), "c2: Ac must be 5x5"),
        (lambda d: d["c1"].update(Bcu=[[1.0]]), "Bcu must be 5x1"),
        (lambda d: d.pop("force_pid"), "force_pid"),
        (lambda d: d.update(format="afm-design/0"), "format"),
        (lambda d: d["c1"].update(order=True), "c1.order: an integer is expected, not true or false"),
    ],
)
def test_a_design_file_of_the_wrong_shape_is_refused(tmp_path, paper_design, change, message):
    raw = paper_design.model_dump(mode="json")
    change(raw)
    path = tmp_path / "design.json"
    path.write_text(json.dumps(raw))
    with pytest.raises(DesignFileError, match=message):
        load_design(path)


# --- a diverging run ------------------------------------------------------------------------------------------------


def test_a_diverging_protocol_run_is_reported_and_keeps_only_finite_samples(unstable_design, sim_linear):
    res, summary = run_plan(unstable_design, load_plan("protocol-ii"), None, sim_linear)
    assert res.state == summary["final_state"] == "diverged"
    assert "non-finite" in summary["message"] and "c2 online" in summary["message"]
    assert res.records.shape[0] > 0 and np.all(np.isfinite(res.records))
    assert res.records[-1, kn.C_T] < 5.0  # it stopped there, long before the protocol's own limits
    assert any(e["kind"] == "fault" for e in res.events)
    json.dumps(summary, allow_nan=False)  # the summary is valid JSON: no NaN anywhere
