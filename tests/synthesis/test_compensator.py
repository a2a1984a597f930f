"""The bumpless compensators' tracking loops of many controllers at once are those made one by one."""

from __future__ import annotations

import numpy as np
import pytest

from afm.errors import SpecError
from afm.model.controller import Controller
from afm.synthesis.compensator import design_compensator, tracking_loops
from afm.synthesis.esa import Assignment, controller_poles, controllers_poles, esa_design
from afm.synthesis.robustify import compensator_is_stable, compensators_are_stable


def _controllers(grid):
    """ESA controllers of two orders (3 and 5), their banks and gains, from a few candidates' poles."""
    nom, worst = grid[64], grid[89]
    rng = np.random.default_rng(3)
    out = []
    for k in range(12):
        obs = [-(10 ** rng.uniform(2, 3.5)), -(10 ** rng.uniform(2, 3.5))]
        if k % 2:
            out.append(esa_design([Assignment(nom, (-20.0, -300.0, -220.0, -(10 ** rng.uniform(3, 4))))], [(nom, obs)]))
        else:
            out.append(
                esa_design(
                    [Assignment(nom, (-20.0, -300.0, -220.0, -5000.0)), Assignment(worst, (-30.0, -520.0))],
                    [(nom, obs), (worst, [-(10 ** rng.uniform(1.5, 2.5)), -250.0])],
                )
            )
    return out


def _alone(ctl, poles):
    try:
        return design_compensator(ctl, poles).tracking_loop(ctl)
    except SpecError:
        return None


def test_tracking_loops_together_are_those_made_one_by_one_to_the_last_bit(grid):
    ctls = [ctl for ctl, _, _ in _controllers(grid)]
    # and one whose compensator pole is a pole of its own (the solve is singular: no compensator)
    ctls.insert(4, Controller(np.array([[-5.0e4, 0.0], [0.0, 0.0]]), np.array([[1.0], [-1.0]]),
                              np.array([[1.0], [1.0]]), np.array([[2.0, 30.0]]), np.array([[1.0]])))  # fmt: skip
    poles = (-5.0e4, -4.0e4)
    together = tracking_loops(ctls, poles)
    alone = [_alone(ctl, poles) for ctl in ctls]
    assert {a.shape for a in alone if a is not None} == {(4, 4), (6, 6)} and alone[4] is None
    assert all((a is None and b is None) or a.tobytes() == b.tobytes() for a, b in zip(together, alone, strict=True))
    assert compensators_are_stable(ctls, poles) == [compensator_is_stable(ctl, poles) for ctl in ctls]
    assert not compensators_are_stable(ctls, poles)[4]


@pytest.mark.parametrize("poles", [(-5.0e4, -5.0e4), (-5.0e4, 1.0), (-5.0e4,)])
def test_refused_compensator_poles_give_no_tracking_loop(grid, poles):
    ctls = [ctl for ctl, _, _ in _controllers(grid)[:3]]
    assert tracking_loops(ctls, poles) == [None] * 3
    assert compensators_are_stable(ctls, poles) == [False] * 3


def test_controller_poles_together_are_those_computed_one_by_one(grid):
    designs = [(bank, sol.K) for _, sol, bank in _controllers(grid)]
    together, alone = controllers_poles(designs), [controller_poles(bank, K) for bank, K in designs]
    assert {len(p) for p in alone} == {2, 4}
    assert all(np.array_equal(a, b) for a, b in zip(together, alone, strict=True))
