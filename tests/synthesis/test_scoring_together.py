"""A search scores a generation at once: the candidates' controllers built, checked and analysed together.

Each candidate must score as it would alone, so that the search takes the same path: these tests take
the generations of a real (small) design and score every candidate again by itself.
"""

from __future__ import annotations

import numpy as np
import pytest

from afm.design import run_design
from afm.design.spec import DesignSpec
from afm.synthesis.robustify import Objective
from tests.service.conftest import small_spec


@pytest.fixture(scope="module")
def generations():
    """Every call of Objective.scores of a small paper design (two iterations: the nominal model, then the grid):
    the candidates' bounds, their scores, and their scores each alone; and how many candidates' steps were
    analysed in one stack at most."""
    calls, stacked = [], []
    scores, together = Objective.scores, Objective._steps_together

    def recording(self, xs, reject_above):
        got = scores(self, xs, reject_above)
        # each candidate again, by itself, while the search's blocks are those of this generation
        alone = [scores(self, [x], np.array([bound]))[0] for x, bound in zip(xs, reject_above, strict=True)]
        calls.append((np.array(reject_above, dtype=float), got, alone))
        return got

    def counted(self, built, on):
        out = together(self, built, on)
        stacked.append(len(out))
        return out

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Objective, "scores", recording)
        mp.setattr(Objective, "_steps_together", counted)
        run_design(DesignSpec.model_validate(small_spec(maxiter=3, popsize=6, max_iterations=2)), workers=1)
    return calls, max(stacked)


@pytest.mark.slow
def test_each_candidate_of_a_generation_scores_as_it_does_alone(generations):
    calls, _ = generations
    assert max(len(got) for _, got, _ in calls) > 20  # whole generations were scored together
    kept = 0
    for bounds, got, alone in calls:
        for bound, score, by_itself in zip(bounds, got, alone, strict=True):
            if score <= bound:  # kept: the same score to the last bit
                assert by_itself == score
                kept += 1
            else:  # rejected, alone too (the bound may differ: which loops are checked first is learnt)
                assert by_itself > bound
    assert kept > 50


@pytest.mark.slow
def test_the_first_synthesis_analyses_the_steps_of_a_generation_in_one_stack(generations):
    _, stacked = generations
    assert stacked > 20
