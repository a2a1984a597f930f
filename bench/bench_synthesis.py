"""Synthesis benchmarks: the paper preset end to end; the 90-model analysis vs python-control.

The paper preset is timed as ``afm design`` runs it (its candidates scored by one process per
core, :func:`afm.synthesis.robustify.scoring_map`) and in one process, in turn with the peer's
analysis within each round.

The peer is the straightforward python-control way of the same analysis:
per model ``ss``, closed loop, ``step_response`` on a 0.4 s grid of 4001
points and ``step_info`` (5 % band).
"""

from __future__ import annotations

import collections
import time

import control
import numpy as np
from common import counting, timed, timed_in_turn, write

from afm.analysis import step_analysis
from afm.children import usable_cores
from afm.design import controller_from_doc, load_design, load_preset, models_from_doc, run_design
from afm.model.controller import closed_loop


def python_control_analysis(grid, ctl) -> list[dict]:
    t = np.linspace(0.0, 0.4, 4001)
    out = []
    for m in grid:
        sys = closed_loop(m, ctl)[0, 0]
        resp = control.step_response(sys, T=t)
        out.append(control.step_info(resp.outputs, T=resp.time, SettlingTimeThreshold=0.05))
    return out


def eigenvalue_work() -> dict:
    """One paper-preset design, with the seconds it spends in LAPACK's eigenvalue solver counted.

    The search checks every candidate it scores for stability on the corner models of the box, in
    continuous time and as implemented (discrete time, the true delay), and the survivors on the rest of
    the grid: eigenvalues of stacks of 12x12 to 29x29 closed loops, solved by LAPACK (``numpy.linalg.eigvals``,
    the only eigenvalue solver the design calls for them). Each check stops once the candidate is known to
    lose to the member it would replace (:class:`afm.synthesis.robustify.Objective`): what is left is the
    checks of the candidates the search may keep and the failures that reject the others. Only a search
    that scores fewer candidates (another search, another design) takes it away. It bounds this design
    from below.

    Returns
    -------
    dict
        ``design_s`` the design's wall time with the counting on (a few microseconds per call more),
        ``eigvals_s`` and ``eigvals_calls`` the time and calls inside the solver, ``by_shape`` the
        same per stack shape (``"36x25x25"``: 36 matrices of 25x25 in one call), most time first.
    """
    solver = np.linalg.eigvals
    seconds: collections.Counter = collections.Counter()
    calls: collections.Counter = collections.Counter()
    np.linalg.eigvals = counting(solver, lambda a: "x".join(str(n) for n in np.shape(a)), seconds, calls)
    try:
        t0 = time.perf_counter()
        run_design(load_preset("paper"))
        design_s = time.perf_counter() - t0
    finally:
        np.linalg.eigvals = solver
    return {
        "design_s": design_s,
        "eigvals_s": sum(seconds.values()),
        "eigvals_calls": sum(calls.values()),
        "by_shape": {k: {"s": v, "calls": calls[k]} for k, v in seconds.most_common()},
    }


def main(quick: bool = False) -> dict:
    doc = load_design()
    grid = models_from_doc(doc)
    ctl = controller_from_doc(doc.c1)
    step_analysis(grid, ctl, horizon_s=0.4, n_steps=4000)  # compile the kernel
    ours = timed(lambda: step_analysis(grid, ctl, horizon_s=0.4, n_steps=4000), repeat=5 if quick else 20)
    workers = usable_cores()  # what `afm design` and the service's design jobs use
    # in turn within each round: the design's ratio to python-control's analysis is taken in the same minutes;
    # five rounds, as this VM's speed changes within a minute (one of three rounds took 1.5x another, 2026-12-25)
    t = timed_in_turn(
        {
            "preset": lambda: run_design(load_preset("paper"), workers=workers),
            "one_process": lambda: run_design(load_preset("paper"), workers=1),
            "python_control": lambda: python_control_analysis(grid, ctl),
        },
        repeat=1 if quick else 5,
    )
    peer = t["python_control"]
    res = {
        "paper_preset_end_to_end": t["preset"],
        "paper_preset_workers": workers,
        "paper_preset_one_process": t["one_process"],
        "step_analysis_90_models": ours,
        "python_control_step_analysis_90_models": peer,
        "analysis_speedup_vs_python_control": peer["median_s"] / ours["median_s"],
        "paper_preset_eigenvalue_work": eigenvalue_work(),
    }
    write("synthesis", res)
    return res


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(main(quick="--quick" in sys.argv), indent=1))
