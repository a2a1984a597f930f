"""Distinct nonlinear plants: each model keeps its own gain under hysteresis, each run its own noise.

The 90 grid models with every effect on used to be one plant (one hysteresis spanning the whole gain box
replaced every model's gain, and every run had the same noise seed): detection at 97 ms on all 90.
"""

from __future__ import annotations

import numpy as np
import pytest

from afm.design.document import models_from_doc
from afm.plans import load_plan
from afm.plans.plan import parse_plan
from afm.plans.runs import config_for_run, run_plan, run_seed
from afm.simulation import kernel as kn
from afm.simulation.engine import Simulator
from afm.simulation.hysteresis import (
    _virgin_fraction,
    hysteresis_for_gain,
    prandtl_ishlinskii,
    static_curve,
    virgin_secant,
)
from tests.parallel import map_runs

# its tests share expensive runs (module fixtures, `shared`): one worker runs them in turn, the other
# runs other tests meanwhile instead of waiting on the lock of a result being computed
pytestmark = pytest.mark.xdist_group("sim-distinct-plants")

GMIN, GMAX = 12.4e-9, 32.4e-9


def _approach_only():
    """Protocol II's approach (controller 1 to 1 um) up to the detection (-0.1 Hz for 5 ms), then its retract."""
    raw = load_plan("protocol-ii").model_dump(mode="json")
    approach, retract = raw["phases"][0], raw["phases"][-1]
    for e in approach["exits"]:
        e["next"] = "retract"
    retract["exits"][0]["when"]["value"] = 0.05
    raw.update(name="protocol-ii-approach", phases=[approach, retract])
    return parse_plan(raw, "protocol-ii approach")


def _slopes(h, u_peak: float, du: float = 0.01) -> np.ndarray:
    u = np.concatenate([np.arange(0, u_peak, du), np.arange(u_peak, 0, -du), np.arange(0, u_peak, du)])
    return np.diff(static_curve(h, u)) / np.diff(u)


@pytest.fixture(scope="module")
def grid(paper_design):
    return list(models_from_doc(paper_design))


@pytest.fixture(scope="module")
def approaches(paper_design, sim_default, grid, shared):
    """The approach of Protocol II on the 90 grid models, every effect on, run i with the seed of index i."""

    proto = _approach_only()

    def one(i, m):
        res, s = run_plan(paper_design, proto, m, config_for_run(sim_default, i), decimation=1000)
        return {
            "gain": m.static_gain_m_per_v,
            "detection_s": s["detection_time_s"],
            "state": s["final_state"],
            "peak_u_v": float(res.records[:, kn.C_U].max()),
        }

    def compute():
        return map_runs(one, grid)

    return shared.get("approach-grid-seeded", compute)


def test_every_grid_model_gets_its_own_hysteresis_around_its_gain_inside_the_box(paper_design, sim_default, grid):
    hc = sim_default.hysteresis
    assert (hc.slope_spread, hc.reference_excursion_m) == (0.4, 1e-6)  # the bundled rule
    spans = set()
    for m in grid:
        g = m.static_gain_m_per_v
        h = hysteresis_for_gain(g, hc.slope_spread, GMIN, GMAX, hc.n_operators, hc.max_threshold_v)
        slopes = _slopes(h, 100.0)
        lo, hi = slopes.min(), slopes.max()
        assert GMIN * (1 - 1e-9) <= lo <= g <= hi <= GMAX * (1 + 1e-9), m.label()  # around g, inside the box
        assert hi - lo <= hc.slope_spread * g * (1 + 1e-9)
        # the average slope from rest over the 1 um approach is the model's gain (exact unless clipped)
        u_ref = 1e-6 / g
        p = _virgin_fraction(h.thresholds_v, u_ref)
        sec = virgin_secant(h, u_ref)
        assert abs(sec - g) <= hc.slope_spread * p * (1 - p) * g * (1 + 1e-9), m.label()
        if g - hc.slope_spread * g * p > GMIN and g + hc.slope_spread * g * (1 - p) < GMAX:
            assert sec == pytest.approx(g, rel=1e-9), m.label()
        spans.add((round(lo * 1e15), round(hi * 1e15)))
    assert len(spans) == 6  # one span per static gain of the grid: six distinct plants' statics
    # the engine uses it: the simulator's hysteresis is its model's
    for m in (grid[0], grid[45], grid[89]):
        sim = Simulator(paper_design, m, sim_default)
        ref = hysteresis_for_gain(
            m.static_gain_m_per_v, hc.slope_spread, GMIN, GMAX, hc.n_operators, hc.max_threshold_v
        )
        assert np.array_equal(sim.hyst.weights_m_per_v, ref.weights_m_per_v)


def test_the_rule_in_numbers_and_beyond_the_box():
    """The numbers of the hysteresis module's docstring; a model beyond the box keeps its gain as an edge."""

    def span(g):
        h = hysteresis_for_gain(g, 0.4, GMIN, GMAX, 8, 10.0)
        return round(h.slope_min * 1e9, 2), round(h.slope_max * 1e9, 2)

    assert span(22.4e-9) == (14.59, 23.55)
    assert span(12.4e-9) == (12.4, 12.75)
    assert span(32.4e-9) == (21.84, 32.4)
    assert span(9.0e-9)[0] == 9.0 and span(40e-9)[1] == 40.0  # beyond the box: slopes up to its own gain
    # the old box-wide span, for comparison: its remanence after a long excursion is 114 nm
    old = prandtl_ishlinskii(GMIN, GMAX, 8, 10.0)
    assert old.weights_m_per_v @ old.thresholds_v == pytest.approx(114.3e-9, rel=1e-3)
    with pytest.raises(ValueError):
        hysteresis_for_gain(0.0, 0.4, GMIN, GMAX, 8, 10.0)


def test_the_90_grid_models_with_every_effect_are_distinct_plants(approaches):
    assert len(approaches) == 90 and all(a["state"] == "done" for a in approaches)
    det = np.array([a["detection_s"] for a in approaches])
    gain = np.array([a["gain"] for a in approaches])
    assert len(set(np.round(det, 6))) >= 80  # no longer one plant: detection times differ from run to run
    assert det.max() - det.min() > 0.02  # was 97 ms on all 90
    # the gain matters: the same approach (the crash guard sets its speed) takes less voltage on a stiffer model
    peak = np.array([a["peak_u_v"] for a in approaches])
    means = [peak[gain == g].mean() for g in np.unique(gain)]
    assert means[0] > 1.5 * means[-1]
    assert np.corrcoef(gain, peak)[0, 1] < -0.8


def test_per_run_seeds_are_reproducible_and_distinct(paper_design, sim_default, grid):
    seeds = [run_seed(sim_default.seed, i) for i in range(90)]
    assert len(set(seeds)) == 90 and seeds == [run_seed(sim_default.seed, i) for i in range(90)]
    assert run_seed(2, 0) != run_seed(1, 0)
    assert config_for_run(sim_default, 7).seed == run_seed(sim_default.seed, 7)
    proto = _approach_only()
    m = grid[45]

    def detection(index):
        return run_plan(paper_design, proto, m, config_for_run(sim_default, index), decimation=1000)[1][
            "detection_time_s"
        ]

    first = detection(3)
    assert detection(3) == first  # the same run index: the same noise, the same result
    assert len({first, detection(4), detection(5)}) > 1  # other indices: other noise
