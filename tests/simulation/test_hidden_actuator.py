"""The simulator and the emulator take a hidden actuator: a stage the design (and an identification) does not see.

``actuator_file`` in ``afm-sim/1`` and ``--actuator`` on ``afm target-emulator`` (issue 13): the simulated
plant is that file's nominal model and its hysteresis' local slopes stay inside that file's gain range, while
the controllers, limits and guard are the design's.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from afm.errors import ModelFileError
from afm.model.actuator import default_actuator_path
from afm.simulation import kernel as kn
from afm.simulation.config import load_sim_config
from afm.simulation.engine import Simulator
from tests.targets.conftest import clean_env, emulator_and_service, wait_for

HIDDEN_GAIN = 20e-9  # m/V: the bundled nominal is 12.4 nm/V
HIDDEN_BOX = (18e-9, 26e-9)
FREQ_FACTOR = 1.2


def hidden_actuator(folder: Path) -> Path:
    """The bundled stage with other resonances (x1.2), another gain box and a shorter delay."""
    raw = json.loads(default_actuator_path().read_text())
    for a in raw["actuators"]:
        a["fundamental_hz"] *= FREQ_FACTOR
    raw["static_gain_m_per_v"] = {"min": HIDDEN_BOX[0], "max": HIDDEN_BOX[1], "count": 3}
    raw["nominal"] = {"actuator": raw["nominal"]["actuator"], "static_gain_m_per_v": HIDDEN_GAIN, "delay_s": 0.1e-3}
    path = folder / "hidden.json"
    path.write_text(json.dumps(raw))
    return path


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
    assert sim.model.static_gain_m_per_v == HIDDEN_GAIN and sim.model.delay_s == 0.1e-3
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


def test_the_emulator_refuses_a_bad_actuator_file_with_exit_2(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "afm.cli", "target-emulator", "--port", "0", "--actuator", str(tmp_path / "nope.json")],
        env=clean_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, r.stderr
    assert "nope.json" in r.stderr and "Traceback" not in r.stderr


def test_the_emulator_over_tcp_lands_the_designs_loop_on_the_hidden_stage(tmp_path):
    """The backend uploads the paper design (made for the bundled box); the emulated stage is stiffer and faster."""
    hidden = hidden_actuator(tmp_path)
    with emulator_and_service(tmp_path / "data", actuator=hidden) as (_, svc), svc.client("operator") as op:
        wait_for("online", lambda: op.get("/api/health").json()["target_online"], 90, 0.05)
        assert op.post("/api/loop/land").status_code == 202
        st = wait_for(
            "landed", lambda: (s := op.get("/api/loop").json())["mode"] == "in_contact_region" and s, 90, 0.05
        )
        assert st["contact_detected"]
        # the voltage that holds the landed position is the hidden stage's: u ~ z / 20 nm/V (the hysteresis'
        # average slope from rest is the stage's gain), not z / 12.4 nm/V
        assert st["u_v"] == pytest.approx(st["z_m"] / HIDDEN_GAIN, rel=0.15)
        assert st["u_v"] < 0.8 * st["z_m"] / 12.4e-9
