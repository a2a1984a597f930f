"""Fault scenarios on the simulated AFM: settings with injected faults, and fault-free baselines to place them.

A fault is scheduled on the simulator's clock. The run with a fault is the
fault-free run, sample for sample, until the fault starts (same seed, same
chunks), so a baseline run tells where each phase is: a scenario starts its
fault in the middle of the phase it is about, and checks that it did.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from afm.plans import load_plan, parse_plan
from afm.plans.plan import Plan
from afm.plans.runs import land, run_plan
from afm.plans.supervisor import RunResult, Supervisor
from afm.plans.sweep import sweep_center, sweep_plan
from afm.simulation import kernel as kn
from afm.simulation.config import FaultCfg, SimConfig, load_sim_config
from afm.simulation.engine import Simulator
from afm.simulation.probe import CurveLandmarks, curve_landmarks, delta_f_table, load_probe
from afm_shared.schemas import SweepRequest

#: the sweep of the sweep scenarios: 2 cycles of 100 nm at 5 rad/s (2.5 s)
SWEEP = SweepRequest(omega_rad_s=5.0, amplitude_m=100e-9, cycles=2)


def with_faults(config: SimConfig, *faults: dict) -> SimConfig:
    return config.model_copy(update={"faults": [FaultCfg(**f) for f in faults]})


def protocol_iii_from(gap_m: float) -> Plan:
    """Protocol III (woodpecker approach, landing, PID tuning, 3 s of force control) from ``gap_m``."""
    raw = load_plan("protocol-iii").model_dump(mode="json")
    raw["scenario"]["initial_gap_m"] = gap_m
    return parse_plan(raw)


def phase_window(res: RunResult, phase: str) -> tuple[float, float]:
    """First and last recorded time of ``phase``."""
    r = res.records
    t = r[r[:, kn.C_PHASE] == res.phase_names.index(phase), kn.C_T]
    assert t.size, f"phase {phase} never ran"
    return float(t[0]), float(t[-1])


def phase_at(res: RunResult, t: float) -> str:
    r = res.records
    return res.phase_names[int(r[np.searchsorted(r[:, kn.C_T], t), kn.C_PHASE])]


def after(res: RunResult, t: float) -> np.ndarray:
    """The recorded rows from time ``t`` on."""
    return res.records[res.records[:, kn.C_T] >= t - 1e-9]


@dataclass
class SweepRun:
    sim: Simulator
    landing: Supervisor
    result: RunResult
    min_gap_m: float  # smallest true gap of the sweep run, over every sample


def landed_sweep(design, config: SimConfig) -> SweepRun:
    """Land (Protocol III up to the landed hold), then one characterisation sweep (:data:`SWEEP`)."""
    sim = Simulator(design, config=config)
    landing = land(sim)
    assert landing.state == "landed", landing.message
    center = sweep_center(SWEEP, landing.threshold_z, sim.fine_travel)
    sim.reset_min_gap()
    res = Supervisor(sim, sweep_plan(SWEEP, center, sim.z_ref_m)).run()
    return SweepRun(sim, landing, res, sim.min_gap_m)


@pytest.fixture(scope="session")
def sim_config() -> SimConfig:
    """The bundled settings: every effect on (hysteresis, saturation, delay, noise, drift, quantisation)."""
    return load_sim_config()


@pytest.fixture(scope="session")
def probe():
    return load_probe()


@pytest.fixture(scope="session")
def marks(probe) -> CurveLandmarks:
    return curve_landmarks(probe, delta_f_table(probe))


@pytest.fixture(scope="session")
def hard_contact_m(marks) -> float:
    """Where Delta-f is back to 0 below its minimum (18.2 nm): from there on the tip is pressed into the sample."""
    return marks.repulsive_gap_m


@pytest.fixture(scope="session")
def protocol_ii():
    return load_plan("protocol-ii")


@pytest.fixture(scope="session")
def protocol_iii():
    """From 3 um: three woodpecker cycles, then the landing and 3 s of force control (10.4 s in all)."""
    return protocol_iii_from(3e-6)


@pytest.fixture(scope="session")
def landing_baseline(paper_design, protocol_ii, sim_config) -> RunResult:
    res, _ = run_plan(paper_design, protocol_ii, None, sim_config)
    assert res.state == "done", res.message
    return res


@pytest.fixture(scope="session")
def force_baseline(paper_design, protocol_iii, sim_config) -> RunResult:
    res, _ = run_plan(paper_design, protocol_iii, None, sim_config)
    assert res.state == "done" and res.protocol == "protocol-iii", res.message
    return res


@pytest.fixture(scope="session")
def sweep_baseline(paper_design, sim_config) -> SweepRun:
    run = landed_sweep(paper_design, sim_config)
    assert run.result.state == "landed", run.result.message  # the sweep ends in its final hold
    return run


@pytest.fixture(scope="session")
def fault_times(landing_baseline, force_baseline, sweep_baseline) -> dict[str, float]:
    """When to start a fault: mid-characterisation (landing), 1 s into force control, mid-sweep."""
    c0, c1 = phase_window(landing_baseline, "characterise")
    f0, _ = phase_window(force_baseline, "force")
    s0, s1 = phase_window(sweep_baseline.result, "sweep")
    return {"landing": round(0.5 * (c0 + c1), 3), "force": round(f0 + 1.0, 3), "sweep": round(0.5 * (s0 + s1), 3)}
