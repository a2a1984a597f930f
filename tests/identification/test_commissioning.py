"""From a stage's records to controllers that meet the paper's specs on that stage: identify, design, verify.

The stage is the hidden one of the emulator tests (``tests/hidden_stage.py``:
every resonance 1.2 x the bundled, a gain box of 18-26 nm/V, a 0.1 ms delay).
Its records come from the truth (``truth.py``); ``afm identify`` and ``afm
design --actuator`` see only the records and the file the first wrote. The
verdict is taken on the truth's own models, not on the identified box.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from afm.design import load_design, load_preset
from afm.design.build import analyse
from afm.design.document import controller_from_doc, default_design_path
from afm.model.actuator import load_actuator
from afm.model.plant import ModelSet, actuator_model
from tests.hidden_stage import FREQ_FACTOR, HIDDEN_BOX, HIDDEN_DELAY_S, hidden_actuator

from .truth import HiddenActuator, dynamics_record, hysteresis_record

pytestmark = pytest.mark.slow

BUNDLED = load_actuator()
STAGE = HiddenActuator(
    tuple(a.fundamental_hz * FREQ_FACTOR for a in BUNDLED.actuators),
    tuple(m.frequency_ratio for m in BUNDLED.modes),
    tuple(m.damping_ratio for m in BUNDLED.modes),
    tuple(m.participation for m in BUNDLED.modes),
    HIDDEN_BOX[0],
    HIDDEN_BOX[1],
    HIDDEN_DELAY_S,
)


def afm(*args: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "afm.cli", *args], capture_output=True, text=True, timeout=600, cwd=cwd
    )


def truth_models(folder) -> ModelSet:
    """The hidden stage's models: each of its stages at five gains of its box, at its one true delay."""
    params = load_actuator(hidden_actuator(folder))
    models = [
        actuator_model(params, a.fundamental_hz, k, HIDDEN_DELAY_S, actuator=i + 1)
        for i, a in enumerate(params.actuators)
        for k in np.linspace(*HIDDEN_BOX, 5)
    ]
    return ModelSet.of(models)


def test_a_design_on_the_identified_stage_meets_the_papers_specs_on_the_true_stage(tmp_path):
    records = []
    for i in range(len(STAGE.fundamentals_hz)):
        records.append(str(dynamics_record(tmp_path / f"dynamics-{i}.csv", STAGE, i, seed=11 + i)))
        records.append(str(hysteresis_record(tmp_path / f"hysteresis-{i}.csv", STAGE, i, seed=21 + i)))
    r = afm("identify", "--from", *records, "--out", "identified.json", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    identified = load_actuator(tmp_path / "identified.json")
    # stage 3 (7.1 kHz) puts its third mode at 37.8 kHz, beyond Nyquist: its fit is left out, and said to be
    for m, ratio, zeta in zip(identified.modes, STAGE.ratios, STAGE.damping, strict=True):
        assert abs(m.frequency_ratio / ratio - 1) < 0.03 and abs(m.damping_ratio / zeta - 1) < 0.30, (m, ratio, zeta)
    assert "stage 3" in r.stdout and "beyond the record's excited band" in r.stdout, r.stdout
    r = afm(
        "design", "--preset", "paper", "--actuator", "identified.json", "--out", "design.json", "--quiet", cwd=tmp_path
    )
    print(r.stdout)
    assert r.returncode == 0, r.stdout + r.stderr  # 0: c1 and c2 meet every spec on the identified box

    doc = load_design(tmp_path / "design.json")
    assert doc.actuator == identified  # designed on what was identified
    for name in ("c1", "c2"):
        nominal = getattr(doc, name).nominal
        assert (nominal.static_gain_m_per_v, nominal.delay_s) == (
            identified.nominal.static_gain_m_per_v,
            identified.nominal.delay_s,
        )

    spec = load_preset("paper")
    truth = truth_models(tmp_path)
    dt = 1.0 / spec.implementation.sample_rate_hz
    for name in ("c1", "c2"):
        _, check, _ = analyse(
            truth, controller_from_doc(getattr(doc, name)), getattr(spec, name).specs, spec.analysis_steps, dt
        )
        failing = [(truth[i].label(), check.reasons[i]) for i in np.flatnonzero(~check.passes)]
        assert not failing, f"{name} misses the paper's specs on the true stage: {failing}"

    # the designed loops closed on the records' measured responses: as robust as the model says, on every stage
    r = afm("validate", "design.json", "--from", *records, "--out", "validation.json", cwd=tmp_path)
    print(r.stdout)
    assert r.returncode == 0, r.stdout + r.stderr
    loops = json.loads((tmp_path / "validation.json").read_text())["loops"]
    assert [(x["stage"], x["controller"]) for x in loops] == [
        (f"stage {i}", c) for i in range(1, len(STAGE.fundamentals_hz) + 1) for c in ("c1", "c2")
    ]
    for x in loops:
        assert x["measured_distance"] > 0.2, x  # |S| below 14 dB over the measured band
        assert abs(x["measured_distance"] - x["model_distance"]) < 0.05, x  # the model explains the loop
        assert not x["overstated"], x


def test_validation_needs_a_dynamics_record_and_says_so(tmp_path):
    hysteresis = hysteresis_record(tmp_path / "hysteresis.csv", STAGE, 0, seed=1)
    r = afm("validate", str(default_design_path()), "--from", str(hysteresis), cwd=tmp_path)
    assert r.returncode == 2 and "no dynamics record" in r.stderr and "Traceback" not in r.stderr, r.stderr
