"""The supervisor's seam: the simulator is a Loop (every member the seam names, it has)."""

from __future__ import annotations

import inspect
from dataclasses import replace

import numpy as np
import pytest

from afm.design import load_design
from afm.design.document import controller_from_doc
from afm.plans.loop import Loop
from afm.simulation.engine import Simulator


def test_the_simulator_has_every_member_the_loop_seam_names():
    sim = Simulator(load_design())
    names = set(Loop.__annotations__) | {n for n, _ in inspect.getmembers(Loop) if not n.startswith("_")}
    assert names >= {"advance", "retract", "switch_to", "set_reference", "set_exits", "coarse_step", "z_m"}
    assert not [n for n in sorted(names) if not hasattr(sim, n)]
    # and the methods take what the seam says they take
    for n in ("switch_to", "set_reference", "set_exits", "set_force_control", "set_pid", "advance", "coarse_step"):
        assert list(inspect.signature(getattr(Loop, n)).parameters)[1:] == list(
            inspect.signature(getattr(sim, n)).parameters
        ), n


def test_a_controller_made_by_hand_runs_in_place_of_the_documents():
    doc = load_design()
    c2 = controller_from_doc(doc.c2)
    mine = Simulator(doc, controllers={"c2": replace(c2, Cc=0.5 * c2.Cc)})
    theirs = Simulator(doc)
    assert np.allclose(mine.discrete[0].Cc, theirs.discrete[0].Cc)  # c1 untouched
    assert np.allclose(mine.discrete[1].Cc, 0.5 * theirs.discrete[1].Cc)
    with pytest.raises(ValueError, match="may replace c1 and c2, not c3"):
        Simulator(doc, controllers={"c3": c2})
