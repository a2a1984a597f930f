"""A retract that says where it ends: with hysteresis the stage keeps a remanent extension at 0 V.

Physics of the play operators: ``y_i`` decreases only while ``y_i > u + r_i`` and then becomes ``u + r_i``,
so with ``u >= 0`` nothing brings it below ``min(y_i, r_i)``. A 0..100 V amplifier cannot remove the
remanence ``sum_i w_i min(y_i, r_i)``; a bipolar drive can. The retract therefore ends as far back as the
drive goes, and the end state reports where that is (measured, true, remanence).
"""

from __future__ import annotations

import numpy as np
import pytest

from afm.design.document import models_from_doc
from afm.plans import load_plan
from afm.plans.runs import run_plan
from afm.simulation import kernel as kn
from afm.simulation.hysteresis import hysteresis_for_gain, hysteresis_output, remanence_m


def _drive(h, u_seq, out=None):
    out = np.zeros(h.thresholds_v.size) if out is None else out
    z = 0.0
    for u in u_seq:
        z = hysteresis_output(float(u), h.thresholds_v, h.weights_m_per_v, out)
    return z, out


def test_no_unipolar_drive_removes_the_remanence_a_bipolar_one_does():
    h = hysteresis_for_gain(24.4e-9, 0.4, 12.4e-9, 32.4e-9, 8, 10.0)
    z0, out = _drive(h, np.concatenate([np.linspace(0, 60, 600), np.linspace(60, 0, 600)]))
    floor = float(h.weights_m_per_v @ np.minimum(out, h.thresholds_v))
    assert z0 == pytest.approx(floor) == pytest.approx(remanence_m(h, out)) and z0 > 50e-9  # 55.8 nm
    rng = np.random.default_rng(0)
    k = np.arange(4000)
    tries = {
        "decaying alternation 0..100 V": 50 + 50 * np.cos(k * 0.05) * np.exp(-k / 800),
        "full-range cycling": 50 - 50 * np.cos(k * 0.02),
        "decaying alternation near 0 V": 10 * (1 + np.cos(k * 0.3)) * np.exp(-k / 600) / 2,
        "random 0..100 V": rng.uniform(0, 100, k.size),
    }
    for name, seq in tries.items():
        z, _ = _drive(h, np.concatenate([seq, [0.0]]), out.copy())
        assert z >= floor * (1 - 1e-12), name  # never below the remanence with u >= 0
    # a bipolar drive (down to -r_max and back, decaying) does remove it
    bip = 12 * np.cos(k * 0.3) * np.exp(-k / 500)
    z, _ = _drive(h, np.concatenate([bip, [0.0]]), out.copy())
    assert abs(z) < 0.02 * floor


@pytest.fixture(scope="module")
def protocol_i_ends(paper_design, sim_default):
    ms = list(models_from_doc(paper_design))
    out = []
    for m in (ms[0], ms[47], ms[89]):  # box minimum gain, mid-box, box maximum gain
        _res, s = run_plan(paper_design, load_plan("protocol-i"), m, sim_default, decimation=200)
        out.append((m, s))
    return out


def test_protocol_i_ends_retracted_where_the_stage_really_is(protocol_i_ends):
    for m, s in protocol_i_ends:
        e = s["end_state"]
        assert s["final_state"] == "done", s["message"]
        assert e["at_lower_voltage_limit"] and e["u_v"] == 0.0  # as far back as the amplifier goes
        # the stage is not at 0: it sits on its remanence, and the summary says so, truthfully
        assert e["z_true_m"] == pytest.approx(e["remanence_m"], abs=2e-9), m.label()
        assert abs(e["z_m"] - e["z_true_m"]) < 6e-9  # the reading (5 nm steps, 1 nm noise) agrees
        assert s["retracted"] is True and e["fine_retracted"] is True
    rem = [s["end_state"]["remanence_m"] for _m, s in protocol_i_ends]
    assert rem[0] < 5e-9 < 40e-9 < rem[1] < rem[2] < 80e-9  # 2.0, 56 and 60 nm: each plant its own


def test_without_hysteresis_the_retract_reaches_0(paper_design, sim_default):
    cfg = sim_default.model_copy(update={"hysteresis": sim_default.hysteresis.model_copy(update={"enabled": False})})
    _res, s = run_plan(paper_design, load_plan("protocol-i"), None, cfg, decimation=200)
    e = s["end_state"]
    assert e["remanence_m"] == 0.0 and abs(e["z_true_m"]) < 3e-9 and s["retracted"]


def test_fine_retracted_is_false_while_the_stage_is_out(paper_design, sim_default):
    from afm.simulation.engine import Simulator

    m = list(models_from_doc(paper_design))[89]
    sim = Simulator(paper_design, m, sim_default.model_copy(update={"probe": sim_default.probe.model_copy(
        update={"enabled": False})}))  # fmt: skip
    sim.set_reference("hold", value=600e-9)
    sim.advance(round(0.3 / sim.dt))
    assert not sim.fine_retracted and sim.retract_floor_m < sim.z_m - 400e-9
    sim.retract()
    sim.advance(round(0.3 / sim.dt))
    st = sim.retract_state()
    assert st["fine_retracted"] and st["at_lower_voltage_limit"]
    assert st["remanence_m"] > 30e-9 and st["z_true_m"] == pytest.approx(st["remanence_m"], abs=2e-9)


def test_controller_1_taking_over_at_rest_keeps_the_stage_retracted(paper_design, sim_default):
    """The hand-over after a fast withdraw: as they are, c1's states push the stage back out; at rest they do not."""
    from afm.simulation.engine import Simulator

    cfg = sim_default.model_copy(
        update={
            "hysteresis": sim_default.hysteresis.model_copy(update={"enabled": False}),
            "probe": sim_default.probe.model_copy(update={"enabled": False}),
        }
    )

    def out_swing(take_over) -> float:
        sim = Simulator(paper_design, config=cfg)
        sim.set_reference("hold", value=600e-9)
        sim.advance(round(0.15 / sim.dt))
        sim.retract()  # controller 2, reference 0: the fast withdraw
        sim.advance(round(0.015 / sim.dt))
        assert sim.fine_retracted
        take_over(sim)
        _s, _n, rec = sim.advance(round(0.3 / sim.dt))
        return float(rec.data[:, kn.C_ZTRUE].max())

    def as_they_are(sim):
        sim.switch_to("c1")
        sim.set_reference("hold", value=0.0)

    assert out_swing(as_they_are) > 50e-9  # measured 72 nm: the supervisor's hand-over today
    assert out_swing(lambda sim: sim.hold_retracted()) < 5e-9
