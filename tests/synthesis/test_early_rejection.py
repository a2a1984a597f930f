"""A candidate that cannot beat the member it would replace is scored only until that is known.

Differential evolution keeps a trial only if it scores no more than its target; the search's
objective stops a stability stage once the failures it has seen score above the target's score.
These tests take the paper preset's real search and check that nothing else changes: every
candidate cut short does lose, with a score no higher than its full one, every other candidate
scores exactly its full score, and the design is the one made with every candidate scored in full.
"""

from __future__ import annotations

import collections
import math

import numpy as np
import pytest

import afm.synthesis.robustify as robustify
from afm.design import load_preset, run_design
from afm.design.document import dumps_design
from afm.synthesis.robustify import Objective


@pytest.fixture(scope="module")
def paper_search():
    """The paper preset designed in this process: its document, every score of its searches with the
    score it had to beat and the candidate's full score (every model), and how many models each step
    analysis of a candidate took (a count per number of models)."""
    calls = []
    scores, analysis = Objective.scores, robustify.step_analysis
    analysed: collections.Counter = collections.Counter()

    def recording(self, xs, reject_above):
        got = scores(self, xs, reject_above)
        calls.extend(zip(reject_above, got, scores(self, xs, np.full(len(xs), math.inf)), strict=True))
        return got

    def counted(*args, **kwargs):
        an = analysis(*args, **kwargs)
        analysed[an.n_models] += 1
        return an

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Objective, "scores", recording)
        mp.setattr(robustify, "step_analysis", counted)
        doc = run_design(load_preset("paper"), workers=1).to_document()
    return dumps_design(doc), calls, analysed


@pytest.mark.slow
def test_a_candidate_cut_short_loses_as_its_full_score_would_and_any_other_scores_in_full(paper_search):
    _, calls, _ = paper_search
    bounded = [c for c in calls if np.isfinite(c[0])]
    assert len(bounded) > 0.8 * len(calls)  # every generation's trials are scored against their targets
    cut_short = 0
    for bound, got, full in bounded:
        if got <= bound:  # kept: its score is the full one, to the last bit
            assert got == full
        else:  # rejected: rightly, and its score a lower bound
            assert bound < got <= full
            cut_short += got < full
    # a good part of the search is cut short (1618 of its 6208 scores on the development machine)
    assert cut_short > 1000


@pytest.mark.slow
def test_a_candidate_whose_first_models_step_worse_than_its_target_is_not_analysed_on_the_others(paper_search):
    _, _, analysed = paper_search
    first, n = robustify.STEP_SCREEN, 90
    # every step analysis on the first models of the grid ended there or went on to the others; those that
    # ended there rejected their candidate (25 of 86 on the development machine), and the design is the same
    assert analysed[first] > 0 and analysed[n - first] < analysed[first]


@pytest.mark.slow
def test_the_design_is_the_one_made_with_every_candidate_scored_in_full(paper_search, monkeypatch):
    # no target's score ever known: no candidate can be cut short
    monkeypatch.setattr(robustify._TargetScores, "targets", lambda self, population_scores: None)
    assert dumps_design(run_design(load_preset("paper"), workers=1).to_document()) == paper_search[0]
