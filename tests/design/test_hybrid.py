"""The hybrid controller as objects: read from a document, changed by hand, run by the simulator, back to a document."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from afm.design import HybridController, load_design, model_from_doc
from afm.plans import load_plan
from afm.plans.supervisor import Supervisor
from afm.simulation import Simulator
from afm.synthesis.pid import tune_force_pid


@pytest.fixture(scope="module")
def hybrid() -> HybridController:
    return HybridController.from_document(load_design())


def _half_gain(h: HybridController) -> HybridController:
    c2 = h.c2
    return replace(h, c2=replace(c2, Cc=0.5 * c2.Cc, Dcy=0.5 * c2.Dcy, Dcr=0.5 * c2.Dcr, name="c2 at half gain"))


def test_a_document_read_as_objects_is_the_same_document(hybrid):
    doc = hybrid.document
    assert hybrid.changed_by_hand() == [] and hybrid.to_document() is doc
    assert hybrid.c2.order == doc.c2.order and set(hybrid.compensators) == {"c1", "c2"}
    assert hybrid.force_pid.kp_m_per_hz == doc.force_pid.kp_m_per_hz
    assert (hybrid.hinf is None) == (doc.hinf is None)


def test_a_controller_changed_by_hand_has_no_document(hybrid):
    mine = _half_gain(hybrid)
    assert mine.changed_by_hand() == ["c2"]
    with pytest.raises(ValueError, match="c2 changed by hand"):
        mine.to_document()
    cp = replace(hybrid.compensators["c1"], ky=2.0 * hybrid.compensators["c1"].ky)
    assert replace(hybrid, compensators={**hybrid.compensators, "c1": cp}).changed_by_hand() == ["compensator of c1"]
    with pytest.raises(ValueError, match="compensators must be given for the controllers they drive"):
        replace(hybrid, compensators={"c2": cp})


def _records(design, **kw) -> np.ndarray:
    sim = Simulator(design, **kw)
    sim.switch_to("c2")  # controller 2 online: its matrices make the records
    sim.set_reference("hold", value=50e-9)
    return sim.advance(20_000)[2].data.copy()


def test_the_simulator_runs_the_objects_as_it_runs_the_document(hybrid):
    doc = hybrid.document
    assert np.array_equal(_records(hybrid), _records(doc))
    mine = _half_gain(hybrid)
    soft = _records(mine)
    # the objects run, not the document's: the same records as the document with its c2 replaced
    assert np.array_equal(soft, _records(doc, controllers={"c2": mine.c2}))
    assert not np.array_equal(soft, _records(doc))


def test_the_force_pid_is_tuned_on_the_controller_2_that_runs(hybrid):
    # the PID drives controller 2's reference: a c2 changed by hand changes the loop the PID is tuned on
    doc, mine = hybrid.document, _half_gain(hybrid)
    sim = Simulator(mine)
    run = Supervisor(sim, load_plan("protocol-iii"), stop_before_force=True, keep_records=False).run(400.0)
    tuned = next(e["detail"] for e in run.events if "PID tuned" in e["message"])
    fp = doc.spec.force_pid

    def tune(c2):
        return tune_force_pid(
            c2, model_from_doc(doc.c2.nominal), tuned["slope_hz_per_m"],
            pll_time_constant_s=tuned["pll_time_constant_s"], response_time_target_s=fp.response_time_target_s,
            response_time_min_s=fp.response_time_min_s, phase_margin_deg=fp.phase_margin_deg,
        )  # fmt: skip

    assert tuned["kp_m_per_hz"] == pytest.approx(tune(mine.c2).kp_m_per_hz, rel=1e-9)
    assert tuned["kp_m_per_hz"] != pytest.approx(tune(hybrid.c2).kp_m_per_hz, rel=1e-3)
