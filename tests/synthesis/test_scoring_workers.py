"""The pole searches score a generation of candidates in forked processes that never outlive the search."""

from __future__ import annotations

import multiprocessing
import os
import signal

import numpy as np
import pytest

from afm.errors import SynthesisError
from afm.synthesis.robustify import scoring_map
from tests.processes import alive


def test_candidates_are_scored_in_forked_workers_in_order_and_the_workers_end_with_the_search():
    here = os.getpid()
    # the objective reaches the workers by fork, not by pickling: a lambda that could not be pickled serves
    with scoring_map(lambda x: (os.getpid(), float(x[0])), 2) as score:
        out = score(None, (np.array([float(i)]) for i in range(40)))
        workers = set(multiprocessing.active_children())
    assert [v for _, v in out] == [float(i) for i in range(40)]  # each score in its candidate's place
    pids = {pid for pid, _ in out}
    assert here not in pids and 1 <= len(pids) <= 2
    assert {p.pid for p in workers} >= pids
    assert not any(p.is_alive() for p in workers)  # ended with the search


def test_one_worker_scores_in_this_process():
    with scoring_map(lambda x: 0.0, 1) as score:
        assert score == 1  # scipy's own serial evaluation


def _pid_or(x):
    """A candidate's 'score': its scorer's pid, or what a negative candidate asks for."""
    if x[0] == -1.0:
        raise RuntimeError(f"candidate {x[0]:g} cannot be scored")
    if x[0] == -9.0:
        os.kill(os.getpid(), signal.SIGKILL)  # as the out-of-memory killer would
    return float(os.getpid())


def test_an_error_in_a_worker_reaches_the_search_and_the_workers_still_end():
    with pytest.raises(RuntimeError, match="candidate -1 cannot"), scoring_map(_pid_or, 2) as score:
        pids = {int(v) for v in score(None, [np.zeros(1)] * 8)}
        score(None, [np.zeros(1), -np.ones(1)])
    assert pids and not any(alive(pid) for pid in pids)


def test_a_worker_killed_fails_the_search_instead_of_leaving_it_waiting_and_the_others_end():
    with pytest.raises(SynthesisError, match="ended abruptly"), scoring_map(_pid_or, 2) as score:
        pids = {int(v) for v in score(None, [np.zeros(1)] * 8)}
        score(None, [np.zeros(1), np.full(1, -9.0), np.zeros(1)])
    assert pids and not any(alive(pid) for pid in pids)
