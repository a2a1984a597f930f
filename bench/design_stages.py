"""Where the paper preset's design spends its time: each stage of a candidate's score, timed.

Usage: ``python bench/design_stages.py``. Wraps the functions the search's objective
(:class:`afm.synthesis.robustify.Objective`) calls, runs one paper-preset design, prints the
seconds and calls per stage, most first (candidates, for the whole scores and the builds of their
controllers; the stages nest: a radius includes its eigenvalues, a candidate's whole score every stage of it).
A diagnostic, not a benchmark: the wrappers add their own small cost.
"""

from __future__ import annotations

import collections
import functools
import time

import numpy as np
from common import counting

import afm.synthesis.robustify as rb
from afm.design import load_preset, run_design

SECONDS: collections.Counter = collections.Counter()
#: whether the step analyses are those of a generation on the nominal model (Objective._steps_together)
TOGETHER = [False]
CALLS: collections.Counter = collections.Counter()


def _timed(label, fn):
    return counting(fn, label, SECONDS, CALLS)


def _timed_by_result(label, fn):
    """``fn`` timed and counted under ``label(its result)``."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        SECONDS[label(out)] += time.perf_counter() - t0
        CALLS[label(out)] += 1
        return out

    return wrapper


def _per_candidate(label, fn):
    """``fn(self_or_candidates, ...)`` timed under ``label``, counting the candidates it takes (its list argument)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        SECONDS[label] += time.perf_counter() - t0
        CALLS[label] += len(out)
        return out

    return wrapper


def main() -> None:
    for name in ("controllers_poles", "compensators_are_stable", "stack_closed_loops", "check_specs"):
        setattr(rb, name, _timed(name, getattr(rb, name)))
    # a candidate's steps, by the models analysed: all of them, or the first robustify.STEP_SCREEN and then the others;
    # and those of a generation on the nominal model (the first synthesis), analysed together
    together = rb.Objective._steps_together

    def steps_together(self, built, on):
        TOGETHER[0] = True
        try:
            return together(self, built, on)
        finally:
            TOGETHER[0] = False

    rb.Objective._steps_together = steps_together
    rb.step_analysis = _timed_by_result(
        lambda an: "step_analysis of a generation's loops on one model" if TOGETHER[0]
        else f"step_analysis on {an.n_models} model(s)", rb.step_analysis)  # fmt: skip
    # a stability check of a candidate, stopped early or not (Objective._screen), by its stage and loops
    rb.Objective._screen = _timed(lambda self, key, stage, loops, *a: f"stability check: {key}, {len(loops)} loops",
                                  rb.Objective._screen)  # fmt: skip
    # the whole of a candidate's score: what the search's scoring processes share; the rest of the design runs in one
    rb.Objective.scores = _per_candidate("candidates' scores, whole (Objective.scores)", rb.Objective.scores)
    rb.esa_designs = _per_candidate("their controllers, built a generation at a time (esa_designs)", rb.esa_designs)
    eigvals = np.linalg.eigvals
    rb.np.linalg.eigvals = _timed(lambda a: f"eigvals {np.shape(a)}", eigvals)
    try:
        t0 = time.perf_counter()
        run_design(load_preset("paper"))
        total = time.perf_counter() - t0
    finally:
        rb.np.linalg.eigvals = eigvals
    print(f"paper preset design: {total:.2f} s")
    shown = [key for key, _ in SECONDS.most_common(25)]
    shown += [key for key in SECONDS if key.startswith("step_analysis") and key not in shown]
    for key in shown:
        print(f"{SECONDS[key]:8.2f} s {100 * SECONDS[key] / total:5.1f} % {CALLS[key]:7d} calls  {key}")


if __name__ == "__main__":
    main()
