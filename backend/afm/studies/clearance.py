"""The identification plan's clearance: how often noise alone says "too close", and how close a real sample gets.

The identification experiments (:mod:`afm.identification.experiments`) begin
with ``clearance``: controller 1 extends the fine stage over the
experiments' range while the probe watches; Delta-f at the detection level
for the exit's hold means the sample is within the range and the plan stops
(``too-close``). The PLL's output noise is correlated over its lag, so the
hold decides how often noise alone stops a run whose sample is beyond the
range, and how much closer a sample within it lets the tip come. This study
runs the plan many times, as the live loop does (the loop idles a while,
then the plan from the retracted state, each run with its own noise), and
records each run's outcome, the clearance's duration, the longest stretch
of the measured Delta-f below the level and the closest gap.

Usage::

    python -m afm.studies.clearance --n 400                       # the sample 1 um away (the service's start)
    python -m afm.studies.clearance --n 400 --hold-s 0.005        # the hold the plan had before
    python -m afm.studies.clearance --n 1000 --hold-s inf         # no too-close exit: the noise's longest stretches
    python -m afm.studies.clearance --n 20 --gap-m 0.5e-6         # a sample within the range
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from afm.design.document import load_design
from afm.identification.experiments import PLAN, TOO_CLOSE_PHASE
from afm.plans.plan import ExitRule, Plan, load_plan, with_exit_hold
from afm.plans.supervisor import Supervisor
from afm.simulation import kernel as kn
from afm.simulation.config import SimConfig, load_sim_config
from afm.simulation.engine import Simulator
from afm_shared.schemas import DesignDocument

#: the loop idles ``(seed % 7) x`` this long before each run (s): runs start at other drift phases
IDLE_STEP_S = 3.1
CLEARANCE_PHASE = "clearance"


def clearance_exit(plan: Plan, signal: str = "delta_f_hz") -> ExitRule:
    """The clearance's exit on ``signal``: on ``delta_f_hz`` the too-close rule, on ``time_in_phase_s`` its limit."""
    (rule,) = [e for ph in plan.phases if ph.name == CLEARANCE_PHASE for e in ph.exits if e.when.signal == signal]
    return rule


def with_hold(plan: Plan, hold_s: float) -> Plan:
    """The plan with the clearance's Delta-f exit held ``hold_s`` (``inf``: the exit never fires)."""
    return with_exit_hold(plan, hold_s, lambda ph, e: ph.name == CLEARANCE_PHASE and e.when.signal == "delta_f_hz")


def longest_below_s(values: np.ndarray, level: float, dt_s: float) -> float:
    """The longest stretch of consecutive ``values`` at or below ``level`` (s).

    Examples
    --------
    >>> longest_below_s(np.array([0.0, -0.2, -0.2, 0.0, -0.3]), -0.1, 1e-3)
    0.002
    """
    below = np.concatenate(([0], (values <= level).astype(np.int8), [0]))
    edges = np.flatnonzero(np.diff(below))
    return float((edges[1::2] - edges[::2]).max(initial=0) * dt_s)


def run_once(design: DesignDocument, config: SimConfig, plan: Plan, seed: int) -> dict:
    """One live-like run of the plan (idle, then the plan from retracted); its outcome and its clearance."""
    sim = Simulator(design, None, config.model_copy(update={"seed": seed}))
    sim.advance(round((seed % 7) * IDLE_STEP_S / sim.dt) + 10)
    run = Supervisor(sim, plan).run()
    r = run.records
    phase = r[:, kn.C_PHASE].astype(int)
    names = run.phase_names
    seen = [names[i] for i in dict.fromkeys(phase.tolist()) if i < len(names)]
    c = phase == names.index(CLEARANCE_PHASE)
    level = clearance_exit(plan).when.value
    return {
        "seed": seed,
        "after_clearance": seen[seen.index(CLEARANCE_PHASE) + 1] if seen[-1] != CLEARANCE_PHASE else None,
        "clearance_s": float(r[c, kn.C_T][-1] - r[c, kn.C_T][0]),
        "run_s": float(r[-1, kn.C_T] - r[0, kn.C_T]),
        "longest_below_level_s": longest_below_s(r[c, kn.C_DF], level, sim.dt * sim.decimation),
        "closest_gap_m": float(r[:, kn.C_GAP].min()),
    }


def summarise(runs: Sequence[dict]) -> dict:
    """Outcomes and the spread of each figure over ``runs``."""

    def spread(key: str) -> dict:
        v = np.array([r[key] for r in runs])
        return {"min": float(v.min()), "median": float(np.median(v)), "p99": float(np.percentile(v, 99)),
                "max": float(v.max())}  # fmt: skip

    complete = [r for r in runs if r["after_clearance"] not in (TOO_CLOSE_PHASE, "withdraw")]
    return {
        "n": len(runs),
        "too_close": sum(r["after_clearance"] == TOO_CLOSE_PHASE for r in runs),
        "clearance_timed_out": sum(r["after_clearance"] == "withdraw" for r in runs),
        "clearance_s": spread("clearance_s"),
        "run_s_of_complete_runs": (
            {"min": min(r["run_s"] for r in complete), "max": max(r["run_s"] for r in complete)} if complete else None
        ),
        "longest_below_level_s": spread("longest_below_level_s"),
        "closest_gap_m": spread("closest_gap_m"),
    }


def main(argv: Sequence[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m afm.studies.clearance", description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=400, help="number of runs")
    ap.add_argument("--seed", type=int, default=0, help="seed of the first run (one seed per run)")
    ap.add_argument("--gap-m", type=float, default=None, help="the sample's initial gap (default: the sim file's)")
    ap.add_argument(
        "--hold-s", type=float, default=None, help="the too-close exit's hold, s (default: the plan's; inf: none)"
    )
    ap.add_argument("--threads", type=int, default=2, help="runs side by side (the loop releases the GIL)")
    a = ap.parse_args(argv)
    if a.n < 1 or a.threads < 1:
        ap.error("--n and --threads must be at least 1")
    if a.gap_m is not None and not (math.isfinite(a.gap_m) and a.gap_m > 0):
        ap.error(f"--gap-m must be a positive gap in m, not {a.gap_m}")
    if a.hold_s is not None and not a.hold_s >= 0:
        ap.error(f"--hold-s must be a hold time >= 0 s (or inf), not {a.hold_s}")
    design, config = load_design(), load_sim_config()
    if a.gap_m is not None:
        config = config.model_copy(update={"sample": config.sample.model_copy(update={"initial_gap_m": a.gap_m})})
    plan = load_plan(PLAN)
    if a.hold_s is not None:
        plan = with_hold(plan, a.hold_s)
    with ThreadPoolExecutor(a.threads) as ex:
        runs = list(ex.map(lambda s: run_once(design, config, plan, s), range(a.seed, a.seed + a.n)))
    out = {"initial_gap_m": config.sample.initial_gap_m, "hold_s": a.hold_s, **summarise(runs)}
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
