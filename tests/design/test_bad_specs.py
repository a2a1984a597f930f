"""Bad design specs are refused before anything runs, with the problem named."""

import copy
import json

import pytest

from afm.design import load_preset, load_spec, parse_spec, run_design
from afm.design.build import check_implementation, spec_actuator
from afm.errors import SpecError
from afm.model.actuator import default_actuator_path
from afm_shared.schemas import DesignSpec, ImplementationSpec


@pytest.fixture(scope="module")
def paper_raw():
    return load_preset("paper").model_dump(mode="json")


def _mutated(raw, path, value):
    d = copy.deepcopy(raw)
    node = d
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return d


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        (("c1", "blocks", 0, "poles"), [-20.0, 0.0, -220.0, -5000.0], "pole at 0"),
        (("c1", "blocks", 0, "poles"), [-20.0, 300.0, -220.0, -5000.0], "open left half plane"),
        (("c1", "blocks", 0, "poles"), [-20.0, -20.0, -220.0, -5000.0], "duplicate pole"),
        (("c1", "blocks", 0, "poles"), [-20.0, "NaN", -220.0, -5000.0], "finite"),
        (("c1", "blocks", 0, "poles"), [{"re": 5.0, "im": 2.0}, -300.0], "open left half plane"),
        # near the float range: refused by name (their moduli overflowed: a 500 from the service, found by the fuzz)
        (("c1", "blocks", 0, "poles"), [-20.0, -300.0, -1.7e308, {"re": -1.6e308, "im": 1.7e308}], r"beyond 1e\+09"),
        (("c1", "blocks", 0, "poles"), [{"re": -1.7e308, "im": 1.7e308}, {"re": -1.6e308, "im": 1.7e308}], "beyond"),
        (("c1", "blocks", 0, "poles"), [-20.0, -2e9], r"poles\[1\]: pole -2e\+09 is beyond 1e\+09 rad/s"),
        (("c1", "blocks", 0, "observer_range_rad_s"), [30.0, 1e12], "observer_range_rad_s"),
        (("c1", "blocks", 0, "poles"), [-20.0], "at least 2 are needed"),
        (("c1", "blocks", 0, "poles"), [-1.0 * i for i in range(1, 9)], "above max_order"),
        (("c1", "blocks", 0, "observers"), [-700.0], "needs 2 observer state"),
        (("c1", "blocks", 0, "observers"), [-700.0, -700.0], "duplicate pole"),
        (("c1", "blocks", 0, "model"), "worst", "first synthesis"),
        (("c1", "specs", "overshoot_max_pct"), -5, "c1.specs.overshoot_max_pct"),
        (("c1", "specs", "settling_time_max_s"), "slow", "c1.specs.settling_time_max_s"),
        (("c2", "blocks", 0, "poles", 0), {"search": "real", "min_rad_s": 3000, "max_rad_s": 300}, "must be below"),
        (("c2", "nominal", "delay_s"), -1e-4, "c2.nominal.delay_s"),
        # a model point is bounded as a model file's values are (a block on a 1e300 Hz model designed before)
        (("c2", "nominal", "delay_s"), 0.25, "c2.nominal.delay_s"),
        (("c2", "nominal", "static_gain_m_per_v"), 12.4, "c2.nominal.static_gain_m_per_v"),
        (
            ("c1", "blocks", 1, "model"),
            {"fundamental_hz": 1e300, "static_gain_m_per_v": 1e-8, "delay_s": 1e-4},
            r"^spec: c1.blocks.1.model.point.fundamental_hz: Input should be less than or equal to 1000000$",
        ),
        # a mistake is reported against the form it is written in, not as every form's complaints
        (
            ("c1", "blocks", 1, "model"),
            "worse",
            r"^spec: c1.blocks.1.model.name: Input should be 'nominal' or 'worst'$",
        ),
        (
            ("c1", "blocks", 1, "model"),
            3,
            r"^spec: c1.blocks.1.model: a block's model is \"nominal\", \"worst\" or a model",
        ),
        (
            ("c1", "blocks", 0, "poles", 1),
            {"re": -3, "imag": 4},
            r"^spec: c1.blocks.0.poles.1.pair.im: Field required; c1.blocks.0.poles.1.pair.imag: Extra inputs",
        ),
        (
            ("c1", "blocks", 0, "poles", 1),
            {"search": "real", "min_rad_s": 5},
            r"^spec: c1.blocks.0.poles.1.search.max_rad_s: Field required$",
        ),
        (("c1", "blocks", 0, "poles", 1), [1, 2], r"^spec: c1.blocks.0.poles.1: a pole is a number .* or \{\"search\""),
        (("c1", "blocks", 0, "poles", 1), True, r"^spec: c1.blocks.0.poles.1: a pole is a number"),
        (("compensators", "poles"), [-5e4, -5e4], "duplicate pole"),
        (("force_pid", "slope_hz_per_m"), 0.0, "non-zero"),
        (("c1", "unknown_field"), 3, "c1.unknown_field"),
        # numpy refused it mid-job, as an internal error of the synthesis (seed + iteration beyond 2**32 - 1)
        (("c2", "search", "seed"), 2**32, r"c2\.search\.seed: Input should be less than or equal to 4294967285"),
    ],
)
def test_bad_spec_is_refused_with_the_field_named(paper_raw, path, value, message):
    with pytest.raises(SpecError, match=message):
        parse_spec(_mutated(paper_raw, path, value))


def test_observer_pole_on_a_plant_pole_is_refused_at_synthesis(paper_raw):
    # -8000 rad/s is the Pade pole of the nominal model (Tr = 0.25 ms): the observer row would not exist
    d = _mutated(paper_raw, ("c1", "blocks", 0, "observers"), [-8000.0, -700.0])
    spec = parse_spec(d)
    with pytest.raises(SpecError, match="equals a plant pole"):
        run_design(spec)


def test_observer_pole_on_an_assigned_pole_is_refused_at_synthesis(paper_raw):
    d = _mutated(paper_raw, ("c1", "blocks", 0, "observers"), [-300.0, -700.0])
    with pytest.raises(SpecError, match="equals an observer pole"):
        run_design(parse_spec(d))


def _on_delays(paper_raw, delay_max_s: float, rate_hz: float, margin: float) -> DesignSpec:
    model = json.loads(default_actuator_path().read_text())
    model["delay_s"]["max"] = model["nominal"]["delay_s"] = delay_max_s
    spec = _mutated(paper_raw, ("implementation", "sample_rate_hz"), rate_hz)
    for name in ("c1", "c2"):
        spec[name]["stability_margin"] = margin
    return parse_spec(spec).designing_on(actuator_model=model)


def test_a_delay_line_beyond_the_implemented_check_is_refused_before_the_synthesis(paper_raw):
    # 10 ms at 500 kHz: the check's stacked loops asked 16.8 GiB ((90, 5010, 5010) doubles) before
    spec = _on_delays(paper_raw, 0.01, 500e3, 0.0)
    with pytest.raises(SpecError, match=r"^c1: a delay of 10 ms at 500000 Hz needs a delay line of 5001 samples"):
        run_design(spec)
    # the margin's delay counts too: 0.5 ms fits (252 samples), widened by 10 % of the range it does not (274)
    fits = _on_delays(paper_raw, 0.5e-3, 500e3, 0.0)
    check_implementation(fits, spec_actuator(fits))
    wide = _on_delays(paper_raw, 0.5e-3, 500e3, 0.1)
    refusal = r"0.545 ms at 500000 Hz needs a delay line of 274 samples .*at most 256.*margin widens the box's 0.5 ms"
    with pytest.raises(SpecError, match=refusal):
        check_implementation(wide, spec_actuator(wide))
    # without the true-delay check there is no delay line to build
    unchecked = spec.model_copy(update={"implementation": ImplementationSpec(check_true_delay=False)})
    check_implementation(unchecked, spec_actuator(unchecked))


def test_unreadable_spec_files_are_refused(tmp_path):
    with pytest.raises(SpecError, match="does not exist"):
        load_spec(tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(SpecError, match="not valid JSON"):
        load_spec(bad)
    bad.write_text(json.dumps([1]))
    with pytest.raises(SpecError, match="must be a JSON object"):
        load_spec(bad)


def test_unknown_preset_is_refused():
    with pytest.raises(SpecError, match="unknown preset 'nope'; available: paper"):
        load_preset("nope")


def test_inconsistent_model_file_in_a_spec_is_refused(paper_raw, tmp_path):
    act = tmp_path / "act.json"
    act.write_text(json.dumps({"format": "afm-actuator/1", "name": "x"}))
    with pytest.raises(Exception, match="actuators"):
        run_design(parse_spec(_mutated(paper_raw, ("actuator_file",), str(act))))
