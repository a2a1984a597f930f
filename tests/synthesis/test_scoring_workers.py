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
    with scoring_map(lambda x, reject_above: (os.getpid(), float(x[0]) + reject_above), 2) as score:
        out = score([np.array([float(i)]) for i in range(40)], np.arange(40.0))
        workers = set(multiprocessing.active_children())
    assert [v for _, v in out] == [2.0 * i for i in range(40)]  # each score in its candidate's place, with its bound
    pids = {pid for pid, _ in out}
    assert here not in pids and 1 <= len(pids) <= 2
    assert {p.pid for p in workers} >= pids
    assert not any(p.is_alive() for p in workers)  # ended with the search


def test_one_worker_scores_in_this_process():
    with scoring_map(lambda x, reject_above: (os.getpid(), x + reject_above), 1) as score:
        assert score([1.0, 2.0], np.array([10.0, 20.0])) == [(os.getpid(), 11.0), (os.getpid(), 22.0)]


def _pid_or(x, _reject_above):
    """A candidate's 'score': its scorer's pid, or what a negative candidate asks for."""
    if x[0] == -1.0:
        raise RuntimeError(f"candidate {x[0]:g} cannot be scored")
    if x[0] == -9.0:
        os.kill(os.getpid(), signal.SIGKILL)  # as the out-of-memory killer would
    return float(os.getpid())


def test_an_error_in_a_worker_reaches_the_search_and_the_workers_still_end():
    with pytest.raises(RuntimeError, match="candidate -1 cannot"), scoring_map(_pid_or, 2) as score:
        pids = {int(v) for v in score([np.zeros(1)] * 8, np.full(8, np.inf))}
        score([np.zeros(1), -np.ones(1)], np.full(2, np.inf))
    assert pids and not any(alive(pid) for pid in pids)


def test_a_worker_killed_fails_the_search_instead_of_leaving_it_waiting_and_the_others_end():
    with pytest.raises(SynthesisError, match="ended abruptly"), scoring_map(_pid_or, 2) as score:
        pids = {int(v) for v in score([np.zeros(1)] * 8, np.full(8, np.inf))}
        score([np.zeros(1), np.full(1, -9.0), np.zeros(1)], np.full(3, np.inf))
    assert pids and not any(alive(pid) for pid in pids)
