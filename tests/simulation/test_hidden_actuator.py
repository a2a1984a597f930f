"""The simulator takes a hidden actuator: a stage the design (and an identification) does not see.

``actuator_file`` in ``afm-sim/1`` and ``--actuator`` on ``afm target-emulator`` (issue 13): the simulated
plant is that file's nominal model and its hysteresis' local slopes stay inside that file's gain range, while
the controllers, limits and guard are the design's. The emulator's side: tests/targets/test_hidden_stage.py.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from afm.errors import ModelFileError
from afm.simulation import kernel as kn
from afm.simulation.config import load_sim_config
from afm.simulation.engine import Simulator
from tests.hidden_stage import FREQ_FACTOR, HIDDEN_BOX, HIDDEN_DELAY_S, HIDDEN_GAIN, hidden_actuator


def sim_file(folder: Path, actuator: Path | str, linear: bool = False) -> Path:
    cfg = load_sim_config()
    cfg = cfg.linear() if linear else cfg
    path = folder / "sim.json"
    path.write_text(json.dumps({**cfg.model_dump(mode="json"), "actuator_file": str(actuator)}))
    return path


def test_the_simulator_runs_the_hidden_stage_not_the_designs(paper_design, tmp_path):
    cfg = load_sim_config(sim_file(tmp_path, hidden_actuator(tmp_path), linear=True))
    sim = Simulator(paper_design, config=cfg, crash_guard=False)  # the guard would pace the approach
    nominal = paper_design.c2.nominal
    assert sim.model.fundamental_hz == pytest.approx(nominal.fundamental_hz * FREQ_FACTOR)
    assert sim.model.static_gain_m_per_v == HIDDEN_GAIN and sim.model.delay_s == HIDDEN_DELAY_S
    # holding 0.5 um takes the hidden stage's voltage (the loop's integrator finds it), not the design's
    sim.set_reference("hold", value=0.5e-6)
    _, _, rec = sim.advance(25_000)
    u = rec.column(kn.C_U)[-1]
    assert rec.column(kn.C_ZTRUE)[-1] == pytest.approx(0.5e-6, rel=1e-3)
    assert u == pytest.approx(0.5e-6 / HIDDEN_GAIN, rel=0.01)
    assert abs(u - 0.5e-6 / nominal.static_gain_m_per_v) > 10.0  # V: 25 V here, 40 V on the design's model


def test_the_hidden_stages_hysteresis_stays_in_its_own_box(paper_design, tmp_path):
    sim = Simulator(paper_design, config=load_sim_config(sim_file(tmp_path, hidden_actuator(tmp_path))))
    lo, hi = HIDDEN_BOX
    assert lo * (1 - 1e-9) <= sim.hyst.slope_min < sim.hyst.slope_max <= hi * (1 + 1e-9)


def test_a_model_given_by_the_caller_is_simulated_as_given(paper_design, grid, tmp_path):
    cfg = load_sim_config(sim_file(tmp_path, hidden_actuator(tmp_path)))
    m = grid.models[0]
    assert Simulator(paper_design, m, cfg).model is m


def test_settings_naming_a_bad_actuator_file_are_refused_naming_it(tmp_path):
    with pytest.raises(ModelFileError, match=r"actuator_file: .*missing\.json"):
        load_sim_config(sim_file(tmp_path, tmp_path / "missing.json"))
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "afm-actuator/1"}')
    with pytest.raises(ModelFileError, match="actuator_file"):
        load_sim_config(sim_file(tmp_path, bad))
