"""Identification on hidden actuators: the fit finds what the records' truth was, and refuses records that cannot tell.

Targets (issue "Commission your own AFM"): fundamental within 3 %, static
gain range within 5 %, delay within 20 us, damping within 30 %.
"""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys

import numpy as np
import pytest

from afm.design import load_design
from afm.identification import IdentificationError, identify, read_record, read_records
from afm.identification.experiments import run_on_simulator
from afm.identification.records import write_record
from afm.model.actuator import load_actuator, parse_actuator
from afm.simulation.config import load_sim_config

from .truth import HiddenActuator, dynamics_record, hysteresis_record

HIDDEN = {
    # stiffer and more damped than the bundled stage, a longer delay, a softer gain range
    "three stages, 2.6-3.6 kHz": HiddenActuator(
        (3100.0, 2600.0, 3600.0), (1.0, 2.4, 4.9), (0.03, 0.02, 0.012), (0.8, 0.12, 0.08), 10e-9, 27e-9, 140e-6
    ),
    # softer and lightly damped, another mode shape, a short delay, a stiffer gain range
    "two stages, 1.8-2.1 kHz": HiddenActuator(
        (1800.0, 2100.0), (1.0, 3.1, 6.0), (0.015, 0.01, 0.008), (0.9, 0.07, 0.03), 15e-9, 40e-9, 60e-6
    ),
}


def _records(tmp, hidden: HiddenActuator, seed: int) -> list:
    paths = []
    for i in range(len(hidden.fundamentals_hz)):
        paths.append(dynamics_record(tmp / f"dynamics-{i}.csv", hidden, i, seed=seed + i))
        paths.append(hysteresis_record(tmp / f"hysteresis-{i}.csv", hidden, i, seed=seed + 100 + i))
    return paths


@pytest.fixture(scope="module", params=list(HIDDEN), ids=list(HIDDEN))
def identified(request, tmp_path_factory):
    hidden = HIDDEN[request.param]
    folder = tmp_path_factory.mktemp("records")
    paths = _records(folder, hidden, seed=7)
    return hidden, paths, identify(read_records(paths), load_actuator())


def test_the_identified_model_is_the_hidden_one_within_the_targets(identified):
    hidden, _, result = identified
    a = result.actuator
    found = [x.fundamental_hz for x in a.actuators]
    assert len(found) == len(hidden.fundamentals_hz)
    # stages are listed by name, the truth by index: "stage 1", "stage 2", ...
    for x in a.actuators:
        true = hidden.fundamentals_hz[int(x.name.split()[-1]) - 1]
        assert abs(x.fundamental_hz / true - 1) < 0.03, (x, true)
    assert abs(a.static_gain_m_per_v.min / hidden.slope_min_m_per_v - 1) < 0.05
    assert abs(a.static_gain_m_per_v.max / hidden.slope_max_m_per_v - 1) < 0.05
    assert a.delay_s.min - 20e-6 < hidden.delay_s < a.delay_s.max + 20e-6
    for m, ratio, zeta, part in zip(a.modes, hidden.ratios, hidden.damping, hidden.participation, strict=True):
        assert abs(m.frequency_ratio / ratio - 1) < 0.03
        assert abs(m.damping_ratio / zeta - 1) < 0.30
        assert abs(m.participation - part) < 0.02
    # the nominal model is the paper's choice: the stiffest stage, the softest gain, the longest delay
    assert a.actuators[a.nominal.actuator - 1].fundamental_hz == max(found)
    assert a.nominal.static_gain_m_per_v == a.static_gain_m_per_v.min and a.nominal.delay_s == a.delay_s.max
    assert a.limits == load_actuator().limits  # not identified: the base file's


def test_every_fit_says_how_sure_it_is(identified):
    hidden, _, result = identified
    for d in result.dynamics:
        assert d.residual_rms < 0.1  # relative complex error over the coherent bins
        assert 0 < d.delay_ci_s < 5e-6 and abs(d.delay_s - hidden.delay_s) < 3 * d.delay_ci_s + 1e-6
        for m in d.modes:
            assert 0 < m.frequency_ci_hz < 0.01 * m.frequency_hz and 0 < m.damping_ci < 0.3 * m.damping_ratio
    evidence = result.evidence()
    assert len(evidence["dynamics"]) == len(evidence["hysteresis"]) == len(hidden.fundamentals_hz)
    assert json.loads(json.dumps(evidence)) == evidence  # plain JSON data


def test_the_cli_writes_a_model_the_product_loads_and_the_evidence(identified, tmp_path):
    _, paths, result = identified
    out = tmp_path / "identified.json"
    r = subprocess.run(
        [sys.executable, "-m", "afm.cli", "identify", "--from", *map(str, paths), "--out", str(out),
         "--report", str(tmp_path / "evidence")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "static gain" in r.stdout and "delay" in r.stdout
    model = parse_actuator(json.loads(out.read_text()), source=str(out))
    assert model == result.actuator  # the command and the library give the same model
    for name in ("frequency_responses.png", "hysteresis.png"):
        png = tmp_path / "evidence" / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert json.loads((tmp_path / "evidence" / "evidence.json").read_text()) == result.evidence()


HIDDEN_ONE = HIDDEN["three stages, 2.6-3.6 kHz"]


def test_a_measured_voltage_with_noise_still_gives_the_gain_range(tmp_path):
    # a voltage read back by an ADC (20 mV rms) rather than the command: its wiggles are not reversals
    records = [
        read_record(hysteresis_record(tmp_path / f"h{i}.csv", HIDDEN_ONE, i, seed=40 + i, u_noise_v=0.02))
        for i in range(2)
    ]
    records.append(read_record(dynamics_record(tmp_path / "d.csv", HIDDEN_ONE, 0, seed=50)))
    a = identify(records, load_actuator()).actuator
    assert abs(a.static_gain_m_per_v.min / HIDDEN_ONE.slope_min_m_per_v - 1) < 0.05
    assert abs(a.static_gain_m_per_v.max / HIDDEN_ONE.slope_max_m_per_v - 1) < 0.05


def test_a_record_without_enough_excitation_is_refused_not_fitted(tmp_path):
    p = dynamics_record(tmp_path / "weak.csv", HIDDEN_ONE, 0, seed=1, rms_v=0.002)  # under the encoder's step
    with pytest.raises(IdentificationError, match="too little excitation or too much noise"):
        identify([read_record(p)], load_actuator())


def test_a_mode_beyond_the_excited_band_is_named_not_guessed(tmp_path):
    # the multisine reaches 22 kHz: the third mode of a 5 kHz stage (24.5 kHz) is beyond it
    fast = HiddenActuator((5000.0,), (1.0, 2.4, 4.9), (0.03, 0.02, 0.012), (0.8, 0.12, 0.08), 10e-9, 27e-9, 140e-6)
    p = dynamics_record(tmp_path / "fast.csv", fast, 0, seed=2)
    with pytest.raises(IdentificationError, match=r"2 resonance peak\(s\) in the excited band .* 3 modes asked"):
        identify([read_record(p)], load_actuator())
    two = identify([read_record(p)], load_actuator(), n_modes=2)  # what the band shows can be fitted
    assert abs(two.actuator.actuators[0].fundamental_hz / 5000.0 - 1) < 0.03
    assert "no hysteresis record" in two.notes[0]


def test_stages_whose_modes_disagree_give_no_model(tmp_path):
    # two stages of different references (mode 2 at 2.4 x and at 3.1 x their fundamentals) passed off as one:
    # each fit is good, together they do not say where mode 2 is
    a, b = HIDDEN["three stages, 2.6-3.6 kHz"], HIDDEN["two stages, 1.8-2.1 kHz"]
    records = [read_record(dynamics_record(tmp_path / "a.csv", a, 0, seed=3))]
    other = read_record(dynamics_record(tmp_path / "b.csv", b, 0, seed=4))
    records.append(dataclasses.replace(other, stage="stage 2"))
    with pytest.raises(IdentificationError, match=r"mode 2 is not identifiable from these records.*median ratio 2\.75"):
        identify(records, load_actuator())


def test_a_saturated_record_is_refused_naming_the_limit(tmp_path):
    p = dynamics_record(tmp_path / "ok.csv", HIDDEN_ONE, 0, seed=3)
    r = read_record(p)
    top = np.quantile(r.z_m, 0.9)
    clipped = write_record(tmp_path / "clipped.csv", "dynamics", "stage 1", r.time_s, r.u_v, np.minimum(r.z_m, top))
    read_record(p)  # the record as measured passes: its quantised extremes are not a pile-up
    with pytest.raises(
        IdentificationError, match=r"z_m sits at .* times as often as at the next level .* saturated record"
    ):
        read_record(clipped)


def _play(u: np.ndarray, half_width_v: float) -> np.ndarray:
    """The play operator: the output follows the voltage only once it is more than the half width away."""
    out = np.empty_like(u)
    held = u[0]
    for k, v in enumerate(u):
        held = min(max(held, v - half_width_v), v + half_width_v)
        out[k] = held
    return out


def test_a_hysteresis_record_that_dwells_where_its_ramps_turn_is_not_taken_for_a_clipped_one(tmp_path):
    # triangles between the same extremes; at each turn the position holds its last quantised level while the voltage
    # goes back through the play: far more often there than on the next level, as a clip would be
    u = np.concatenate([np.linspace(0.0, 10.0, 1000), np.linspace(10.0, 0.0, 1000)] * 3)
    z = np.round(20e-9 * _play(u, 0.5) / 1e-9) * 1e-9
    t = np.arange(z.size) * 1e-4
    record = read_record(write_record(tmp_path / "hysteresis.csv", "hysteresis", "stage 1", t, u, z))
    assert record.experiment == "hysteresis" and record.z_m.max() == z.max()
    with pytest.raises(IdentificationError, match="saturated record"):  # the same samples as a dynamics record
        read_record(write_record(tmp_path / "dynamics.csv", "dynamics", "stage 1", t, u, z))
    # clipped, the position stays on its last level while the voltage still rises towards the turn: refused
    clipped = write_record(tmp_path / "clipped.csv", "hysteresis", "stage 1", t, u, np.minimum(z, 150e-9))
    with pytest.raises(IdentificationError, match=r"z_m stays at 1\.5e-07 m while u_v goes on rising by 2\.\d+ V"):
        read_record(clipped)


@pytest.mark.parametrize(
    ("experiment", "constant", "message"),
    [
        ("dynamics", "z", "z_m never changes"),
        ("hysteresis", "z", "z_m never changes"),
        ("hysteresis", "u", "u_v never changes"),
    ],
)
def test_a_record_that_excited_or_measured_nothing_is_refused_naming_the_column(
    tmp_path, experiment, constant, message
):
    t = np.arange(300) * 1e-3
    ramp = np.linspace(0.0, 1.0, t.size)
    u, z = (ramp, np.full(t.size, 5e-9)) if constant == "z" else (np.full(t.size, 2.0), ramp * 1e-7)
    p = write_record(tmp_path / "flat.csv", experiment, "stage 1", t, u, z)
    with pytest.raises(IdentificationError, match=f"{message}: nothing was excited or measured"):
        read_record(p)


@pytest.mark.parametrize("u_noise_v", [0.0, 0.2, 0.5])
def test_a_lab_hysteresis_record_with_a_noisy_voltage_passes_and_is_refused_once_clipped(tmp_path, u_noise_v):
    # the voltage as a lab measures it (its monitor output, noisy): the highest reading of a dwell is noise above
    # its first one (at 0.2 V rms, 2.3-2.9 levels' worth in three of five records: refused before the allowance)
    for seed in range(5):
        r = read_record(hysteresis_record(tmp_path / "h.csv", HIDDEN_ONE, 0, seed=seed, u_noise_v=u_noise_v))
        lo, hi = r.z_m.min(), r.z_m.max()
        clipped = write_record(
            tmp_path / "c.csv", "hysteresis", r.stage, r.time_s, r.u_v, np.minimum(r.z_m, lo + 0.9 * (hi - lo))
        )
        with pytest.raises(IdentificationError, match=r"while u_v goes on rising by .* saturated record"):
            read_record(clipped)


def test_the_simulated_instruments_hysteresis_record_passes_and_refused_once_clipped_at_either_end(tmp_path):
    records, _ = run_on_simulator(load_sim_config(), load_design(), tmp_path)
    (h,) = [r for r in records if r.experiment == "hysteresis"]  # read back and checked: it passed
    lo, hi = h.z_m.min(), h.z_m.max()
    for name, z, way in (
        ("top", np.minimum(h.z_m, lo + 0.9 * (hi - lo)), "rising"),
        ("bottom", np.maximum(h.z_m, lo + 0.1 * (hi - lo)), "falling"),
    ):
        p = write_record(tmp_path / f"{name}.csv", "hysteresis", h.stage, h.time_s, h.u_v, z)
        with pytest.raises(IdentificationError, match=f"while u_v goes on {way} by .* saturated record"):
            read_record(p)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("time_s,u_v,z_m\n0,1,2\n", "'# format: afm-record-csv/1' expected"),
        ("# format: afm-record-csv/1\n# experiment: chirp\ntime_s,u_v,z_m\n", "must be dynamics or hysteresis"),
        ("# format: afm-record-csv/1\n# experiment: dynamics\ntime_s,volts,z_m\n", "columns must be time_s, u_v"),
        ("# format: afm-record-csv/1\n# experiment: dynamics\ntime_s,u_v,z_m\n0,1,x\n", "line 4: three numbers"),
        ("# format: afm-record-csv/1\n# experiment: dynamics\ntime_s,u_v,z_m\n0,1,2\n", "at least 200 are needed"),
    ],
)
def test_bad_record_files_are_refused_naming_the_problem(tmp_path, text, message):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(IdentificationError, match=re.escape(message)):
        read_record(p)


def test_the_cli_exits_2_on_a_bad_record_with_the_message_and_writes_nothing(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("# format: afm-record-csv/1\n# experiment: dynamics\ntime_s,u_v,z_m\n0,1,x\n")
    r = subprocess.run(
        [sys.executable, "-m", "afm.cli", "identify", "--from", str(p), "--out", str(tmp_path / "o.json")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2 and "line 4: three numbers" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "o.json").exists()


def test_blank_lines_are_skipped_and_a_non_finite_value_is_named_by_its_line(tmp_path):
    rows = [f"{k * 1e-3},{k * 0.1},{k * 1e-9}" for k in range(300)]
    rows[100] = "0.1,10.0,nan"
    p = tmp_path / "nan.csv"
    p.write_text("# format: afm-record-csv/1\n# experiment: hysteresis\ntime_s,u_v,z_m\n\n" + "\n".join(rows) + "\n\n")
    with pytest.raises(IdentificationError, match="line 105: a value is not a finite number"):
        read_record(p)
    rows[100] = "0.1,10.0,1e-07"
    p.write_text("# format: afm-record-csv/1\n# experiment: hysteresis\ntime_s,u_v,z_m\n\n" + "\n".join(rows) + "\n\n")
    assert len(read_record(p)) == 300


def test_uneven_sampling_and_missing_files_are_refused(tmp_path):
    t = np.arange(300) * 1e-3
    t[150:] += 0.5e-3  # a logger that lost half a sample
    p = write_record(tmp_path / "jitter.csv", "hysteresis", "A", t, np.linspace(0, 30, 300), np.linspace(0, 3e-7, 300))
    with pytest.raises(IdentificationError, match="one sampling period"):
        read_record(p)
    with pytest.raises(IdentificationError, match="does not exist"):
        read_records([tmp_path / "nope.csv"])
