"""The identification experiments the product runs on its own instrument: plan, records, fit, design.

The instrument's stage is hidden from everything but the simulated
instrument (``--actuator`` of the emulator, ``actuator_file`` of the
simulation settings): its modes moved, damped otherwise and weighted
otherwise than the bundled, the stiffest stage of the file replaced by the
softest, another gain box and delay. The truth it is compared with comes
from the file and the simulator's hysteresis rule, which ``afm identify``
never reads: it sees the records of its experiments only.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from afm.design import load_design, load_preset
from afm.design.build import analyse
from afm.design.document import controller_from_doc
from afm.identification.experiments import PLAN, records_from_samples, run_on_simulator
from afm.identification.records import IdentificationError
from afm.model.actuator import load_actuator
from afm.model.plant import ModelSet, actuator_model
from afm.plans.plan import Excitation, PlanError, load_plan, parse_plan
from afm.plans.supervisor import Supervisor, sim_margins
from afm.simulation.config import load_sim_config
from afm.simulation.engine import Simulator
from tests.targets.conftest import clean_env, emulator, service

from .own_stage import own_stage, truth

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "commissioning.py"


def afm(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "afm.cli", *args], capture_output=True, text=True, timeout=600, cwd=cwd
    )


def assert_identified(identified_file: Path, true: dict) -> None:
    """The issue's accuracy: fundamental 3 %, static-gain range 5 %, delay 20 us, damping 30 %."""
    a = load_actuator(identified_file)
    assert abs(a.actuators[0].fundamental_hz / true["fundamental_hz"] - 1) < 0.03, a.actuators
    lo, hi = true["slopes"]
    g = a.static_gain_m_per_v
    assert abs(g.min / lo - 1) < 0.05 and abs(g.max / hi - 1) < 0.05, (g, lo, hi)
    assert a.delay_s.min - 20e-6 <= true["delay_s"] <= a.delay_s.max + 20e-6, a.delay_s
    for m, (ratio, zeta, _) in zip(a.modes, true["modes"], strict=True):
        assert abs(m.frequency_ratio / ratio - 1) < 0.03 and abs(m.damping_ratio / zeta - 1) < 0.30, (m, ratio, zeta)


@pytest.mark.slow
@pytest.mark.parametrize("which", ["A", "B"])
def test_the_experiments_over_tcp_find_the_hidden_stage_and_a_design_on_it_meets_the_specs_on_the_truth(
    tmp_path, which
):
    stage = own_stage(tmp_path, which)
    true = truth(stage, which)
    with emulator(actuator=stage) as em:
        r = afm("identify", "--target", f"tcp://{em.address}", "--out", "identified.json",
                "--records-dir", "records", cwd=tmp_path)  # fmt: skip
        print(r.stdout)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "experiments:" in r.stdout and sorted(p.name for p in (tmp_path / "records").iterdir()) == [
            "dynamics.csv",
            "hysteresis.csv",
        ]
        assert_identified(tmp_path / "identified.json", true)
        # the README's walk-through on stage A: the service on that instrument, a design job on the model, land
        walk = _walk_through(tmp_path, em) if which == "A" else None
    if walk is not None:
        print(walk.stdout)
        assert walk.returncode == 0, walk.stdout + walk.stderr
        assert "landed with" in walk.stdout and "retracted" in walk.stdout, walk.stdout

    r = afm("design", "--preset", "paper", "--actuator", "identified.json", "--out", "design.json", "--quiet",
            cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr  # c1 and c2 meet every spec on the identified box
    doc = load_design(tmp_path / "design.json")
    spec = load_preset("paper")
    # the true stage at five gains of its true range, at its true delay: what the design never saw
    models = ModelSet.of(
        [actuator_model(true["params"], true["fundamental_hz"], k, true["delay_s"], actuator=1)
         for k in np.linspace(*true["slopes"], 5)]
    )  # fmt: skip
    for name in ("c1", "c2"):
        _, check, _ = analyse(
            models, controller_from_doc(getattr(doc, name)), getattr(spec, name).specs, spec.analysis_steps,
            1.0 / spec.implementation.sample_rate_hz,
        )  # fmt: skip
        failing = [(models[i].label(), check.reasons[i]) for i in np.flatnonzero(~check.passes)]
        assert not failing, f"{name} misses the paper's specs on the true stage: {failing}"


def _walk_through(tmp_path: Path, em) -> subprocess.CompletedProcess:
    """``examples/commissioning.py`` against ``afm serve`` on the emulator: design job, load, land, retract."""
    with service(tmp_path / "data", f"tcp://{em.address}") as svc:
        svc.wait_ready()
        return subprocess.run(
            [sys.executable, str(EXAMPLE), "identified.json", "--url", svc.url],
            capture_output=True, text=True, timeout=900, cwd=tmp_path,
            env={**clean_env(), "AFM_OPERATOR_TOKEN": svc.token},
        )  # fmt: skip


@pytest.mark.parametrize("which", ["A", "B"])
def test_the_experiments_on_the_simulator_find_its_hidden_stage(tmp_path, which):
    stage = own_stage(tmp_path, which)
    sim = tmp_path / "sim.json"
    sim.write_text(json.dumps({"format": "afm-sim/1", "actuator_file": str(stage)}))
    r = afm("identify", "--target", "sim", "--sim", str(sim), "--out", "identified.json", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert_identified(tmp_path / "identified.json", truth(stage, which))


def test_a_sample_within_the_range_stops_the_experiments_before_any_excitation_and_nothing_is_fitted(tmp_path):
    config = load_sim_config()
    config = config.model_copy(update={"sample": config.sample.model_copy(update={"initial_gap_m": 0.5e-6})})
    sim = Simulator(load_design(), config=config)
    run = Supervisor(sim, load_plan(PLAN)).run()
    visited = [e["detail"].get("phase") for e in run.events if e["kind"] == "protocol_phase"]
    assert "too-close" in visited and "dynamics" not in visited, visited
    assert not sim_margins(sim)["touched"] and sim_margins(sim)["margin_m"] > 0, sim_margins(sim)
    assert run.state == "done" and sim.fine_retracted
    r = run.records
    from afm.simulation import kernel as kn

    with pytest.raises(IdentificationError, match="withdraw the coarse stage"):
        records_from_samples(r[:, kn.C_T], r[:, kn.C_U], r[:, kn.C_Z], r[:, kn.C_PHASE], run.phase_names, tmp_path)

    close = tmp_path / "close.json"
    close.write_text(json.dumps({"format": "afm-sim/1", "sample": {"initial_gap_m": 0.5e-6}}))
    r = afm("identify", "--target", "sim", "--sim", str(close), "--out", "identified.json", cwd=tmp_path)
    assert r.returncode == 2 and "withdraw the coarse stage" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "identified.json").exists()


def test_a_record_with_samples_lost_is_refused_not_fitted(tmp_path):
    recs, _ = run_on_simulator(load_sim_config(), load_design(), tmp_path / "whole")
    assert [r.experiment for r in recs] == ["dynamics", "hysteresis"]
    sim = Simulator(load_design())
    run = Supervisor(sim, load_plan(PLAN)).run()
    r = run.records
    from afm.simulation import kernel as kn

    keep = np.ones(r.shape[0], bool)
    dyn = np.flatnonzero(np.asarray(run.phase_names)[r[:, kn.C_PHASE].astype(int)] == "dynamics")
    keep[dyn[dyn.size // 2 : dyn.size // 2 + 3]] = False  # three samples lost on the way
    r = r[keep]
    with pytest.raises(IdentificationError, match=r"dynamics\.csv: time_s must increase by one sampling period"):
        records_from_samples(r[:, kn.C_T], r[:, kn.C_U], r[:, kn.C_Z], r[:, kn.C_PHASE], run.phase_names, tmp_path)


def test_the_excitation_reaches_the_stage_and_a_retract_stops_it():
    from afm.simulation import kernel as kn

    w = Excitation(rms_v=1.0, f_min_hz=20.0, f_max_hz=22_000.0).waveform(2e-5)
    u = []
    for excited in (False, True):  # the same instrument (same seed), with and without the excitation
        sim = Simulator(load_design())
        sim.set_reference("hold", value=0.4e-6)
        sim.advance(20_000)
        sim.set_excitation(w if excited else None)
        sim.advance(w.size)  # one period to settle
        u.append(sim.advance(w.size)[2].data[:, kn.C_U])
    # what the excitation adds to the voltage the stage gets: its 1 V rms (the loop's reaction is slow)
    assert 0.9 < (u[1] - u[0]).std() < 1.2, (u[1] - u[0]).std()
    sim.retract()
    assert sim.excitation.size == 0
    with pytest.raises(ValueError, match="finite voltages"):
        sim.set_excitation(np.array([0.0, np.nan]))


@pytest.mark.parametrize(
    ("excitation", "message"),
    [
        ({"rms_v": 0.0, "f_min_hz": 20.0, "f_max_hz": 1e3}, "rms_v"),
        ({"rms_v": 6.0, "f_min_hz": 20.0, "f_max_hz": 1e3}, "rms_v"),
        ({"rms_v": 1.0, "f_min_hz": 21.0, "f_max_hz": 29.0}, "no line between f_min_hz 21 and f_max_hz 29"),
        ({"rms_v": 1.0, "f_min_hz": 2e3, "f_max_hz": 1e3}, "no line between"),
    ],
)
def test_a_bad_excitation_is_refused_naming_it(excitation, message):
    raw = load_plan(PLAN).model_dump(mode="json")
    phase = next(p for p in raw["phases"] if p["name"] == "dynamics")
    phase["excitation"] = {"kind": "multisine", **excitation}
    with pytest.raises(PlanError, match=message):
        parse_plan(raw, "plan")


def test_an_excitation_beyond_the_loops_nyquist_or_on_force_control_is_refused():
    with pytest.raises(PlanError, match="at or above the loop's Nyquist frequency 25000 Hz"):
        Excitation(rms_v=1.0, f_min_hz=20.0, f_max_hz=30_000.0).waveform(2e-5)
    raw = load_plan("protocol-iii").model_dump(mode="json")
    force = next(p for p in raw["phases"] if p["controller"] == "force")
    force["excitation"] = {"rms_v": 1.0, "f_min_hz": 20.0, "f_max_hz": 1e3}
    with pytest.raises(PlanError, match="force-control phase cannot carry an excitation"):
        parse_plan(raw, "plan")


def test_the_experiments_refuse_to_start_unless_the_tip_is_retracted(tmp_path):
    from afm.identification.experiments import run_on_target
    from afm.targets.sim import SimTarget
    from tests.service.conftest import SIM_SPEED

    target = SimTarget(load_design(), "paper-default", speed=SIM_SPEED)
    target.start()
    try:
        target.land("protocol-iii")
        with pytest.raises(IdentificationError, match="did not start the experiments: cannot land while approaching"):
            run_on_target(target, tmp_path)
        assert target.state().protocol == "protocol-iii"  # the landing goes on, untouched
    finally:
        target.stop()


def test_a_mode_beyond_the_loops_band_is_refused_with_the_way_out_and_fewer_modes_identify(tmp_path):
    """The bundled stage at the loop's 50 kHz: its third mode (31.5 kHz) lies beyond Nyquist, so it is not guessed."""
    r = afm("identify", "--target", "sim", "--out", "identified.json", cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "mode 3 is not identifiable" in r.stderr and "at the top of the record's excited band" in r.stderr
    assert "--modes 2" in r.stderr and not (tmp_path / "identified.json").exists()
    r = afm("identify", "--target", "sim", "--modes", "2", "--out", "identified.json", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    a = load_actuator(tmp_path / "identified.json")
    bundled = load_actuator()
    assert abs(a.actuators[0].fundamental_hz / bundled.actuators[2].fundamental_hz - 1) < 0.03  # the simulated stage 3
    assert abs(a.modes[1].frequency_ratio / bundled.modes[1].frequency_ratio - 1) < 0.03


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--target", "hardware"], "--target: target must be 'sim' or 'tcp://HOST:PORT'"),
        (["--target", "tcp://127.0.0.1:5020", "--sim", "s.json"], "--sim goes with --target sim"),
        (["--target", "sim", "--stage", "a\nb"], "--stage must be a name of 1 to 64 printable characters"),
        (["--target", "sim", "--records-dir", "file.txt"], "--records-dir file.txt exists and is not a folder"),
        (["--target", "sim", "--from", "r.csv"], "not allowed with argument"),
        ([], "one of the arguments --from --target is required"),
    ],
)
def test_identify_refuses_bad_options_naming_them(args, message, tmp_path):
    (tmp_path / "file.txt").write_text("")
    r = afm("identify", *args, "--out", "identified.json", cwd=tmp_path)
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_a_plan_whose_excitation_the_loop_cannot_sample_is_refused_before_it_runs():
    raw = load_plan(PLAN).model_dump(mode="json")
    next(p for p in raw["phases"] if p["name"] == "dynamics")["excitation"]["f_max_hz"] = 30_000.0
    plan = parse_plan(raw, "plan")  # valid as data: the rate is the loop's
    sim = Simulator(load_design())  # 50 kHz: Nyquist 25 kHz
    with pytest.raises(PlanError, match="at or above the loop's Nyquist frequency 25000 Hz"):
        Supervisor(sim, plan)
    assert sim.time_s == 0.0  # nothing ran
