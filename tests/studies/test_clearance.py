"""The identification plan's clearance against the probe's noise (:mod:`afm.studies.clearance`).

The seeds are the runs with the longest stretches of noise below the
detection level among 1000 live-like runs with the sample 1 um away (the
service's start), found with the exit disabled: the plan's hold must leave
them far behind (the 5-ms hold it had stopped 3 of 400 such runs too-close).
"""

import math

import pytest

from afm.design.document import load_design
from afm.identification.experiments import PLAN
from afm.plans.plan import load_plan
from afm.simulation.config import load_sim_config
from afm.studies.clearance import clearance_exit, run_once, with_hold

pytestmark = pytest.mark.slow

#: the three longest stretches of 1000 runs (9.9, 9.7 and 9.5 ms): python -m afm.studies.clearance --hold-s inf
NOISIEST_SEEDS = (630, 30, 974)
#: the slowest clearance of those runs (2.74 s: the crash guard creeping where the probe feels the sample)
SLOWEST_SEED = 165


def too_close_hold_s(plan) -> float:
    return clearance_exit(plan).when.hold_s


@pytest.mark.parametrize("seed", NOISIEST_SEEDS)
def test_noise_alone_stays_below_the_detection_level_for_far_less_than_the_plans_hold(seed):
    plan = load_plan(PLAN)
    run = run_once(load_design(), load_sim_config(), with_hold(plan, math.inf), seed)
    assert run["after_clearance"] == "to-offset", run
    assert run["longest_below_level_s"] < 0.5 * too_close_hold_s(plan), run


def test_the_slowest_clearance_completes_well_within_its_time_limit():
    plan = load_plan(PLAN)
    run = run_once(load_design(), load_sim_config(), plan, SLOWEST_SEED)
    limit = clearance_exit(plan, "time_in_phase_s").when.value
    assert run["after_clearance"] == "to-offset" and run["clearance_s"] < 0.7 * limit, run
    assert run["closest_gap_m"] > 150e-9, run  # the range's top stays 200 nm from the sample


def test_with_hold_changes_only_the_clearances_delta_f_exit():
    plan = load_plan(PLAN)
    changed = with_hold(plan, 0.123)
    assert too_close_hold_s(changed) == 0.123 and too_close_hold_s(plan) != 0.123
    assert [p.model_dump() for p in changed.phases[1:]] == [p.model_dump() for p in plan.phases[1:]]
    assert too_close_hold_s(with_hold(plan, math.inf)) > 1e6
