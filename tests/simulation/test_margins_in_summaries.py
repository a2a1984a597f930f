"""Margins you can read: every run summary says how close the tip came to touching the sample.

``min_true_gap_m`` (smallest true gap, every sample), ``touch_gap_m`` (amplitude + a0: below it the
oscillation touches the sample once per cycle), ``margin_m`` = their difference, ``touched``.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from afm.plans import load_plan
from afm.plans.runs import run_plan
from afm.plans.summary import SPREAD_KEYS, margins, spreads, summarize
from afm.studies.robustness import ModelPoint, _analyse_chunk, report_markdown, summarize_set

# its tests share expensive runs (module fixtures, `shared`): one worker runs them in turn, the other
# runs other tests meanwhile instead of waiting on the lock of a result being computed
pytestmark = pytest.mark.xdist_group("sim-margins-in-summaries")

KEYS = ("min_true_gap_m", "touch_gap_m", "margin_m", "touched")


@pytest.fixture(scope="module")
def landing(paper_design, sim_default, shared):
    def compute():
        res, s = run_plan(paper_design, load_plan("protocol-ii"), None, sim_default, decimation=50)
        return res, s

    return shared.get("margins-landing-nominal", compute)


def test_a_run_summary_reports_the_margin_to_the_sample(landing, probe):
    res, s = landing
    assert s["final_state"] == "done" and s["landing_time_s"] is not None
    assert s["touch_gap_m"] == pytest.approx(probe.periodic_contact_gap_m) == pytest.approx(20.165e-9)
    assert s["margin_m"] == pytest.approx(s["min_true_gap_m"] - s["touch_gap_m"], abs=1e-18)
    assert s["touched"] is (s["margin_m"] < 0)
    # the true minimum comes from every sample, the record is decimated: never larger than the record's
    assert s["min_true_gap_m"] <= s["min_gap_m"] and s["min_gap_m"] - s["min_true_gap_m"] < 2e-9
    # the landing stops near the -0.4 Hz threshold (28.7 nm): 300 live-like Protocol II landings stopped 24.3-32.3 nm
    # from the sample, 18 of them beyond 30 nm (the noise met the threshold early)
    assert 19e-9 < s["min_true_gap_m"] < 34e-9
    # controller 1 enters unexplored ground at the crash guard's speed (0.68 um/s): 0.9 um to detection, then the
    # final speed until the measured Delta-f holds -0.1 Hz 50 ms (90 grid models 1.42-4.03 s, 1000 random up to 4.45 s)
    assert s["detection_time_s"] is not None and 0.5 < s["detection_time_s"] < 5.0
    # without the simulator (a result alone), the record and the bundled probe give the same names
    again = summarize(res)
    assert set(KEYS) <= set(again) and again["touch_gap_m"] == s["touch_gap_m"]
    assert again["min_true_gap_m"] == s["min_gap_m"] and again["end_state"] is None


def test_margin_helpers():
    m = margins(20.0e-9, 20.165e-9)
    assert m["touched"] is True and m["margin_m"] == pytest.approx(-0.165e-9)
    assert margins(None, 20e-9) == {"min_true_gap_m": None, "touch_gap_m": 20e-9, "margin_m": None, "touched": False}
    runs = [{"detection_time_s": t, "min_true_gap_m": g, "margin_m": g - 20e-9, "max_switch_jump_v": 0.01}
            for t, g in ((0.1, 22e-9), (0.2, 21e-9), (None, 25e-9))]  # fmt: skip
    sp = spreads(runs)
    assert set(sp) == set(SPREAD_KEYS)
    assert sp["detection_time_s"] == {"min": 0.1, "median": pytest.approx(0.15), "max": 0.2, "n": 2}
    assert sp["min_true_gap_m"]["median"] == pytest.approx(22e-9)


def test_the_cli_summary_has_the_margins_and_their_spread(tmp_path):
    out = tmp_path / "mc"
    r = subprocess.run(
        [sys.executable, "-m", "afm.cli", "simulate", "protocol-ii", "--models", "montecarlo:2", "--seed", "3",
         "--decimation", "200", "--quiet", "--out", str(out)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    agg = json.loads((out / "summary.json").read_text())
    assert agg["n_runs"] == 2 and "margin to the touch gap" in r.stdout
    seeds = [run["seed"] for run in agg["runs"]]
    assert len(set(seeds)) == 2 and agg["base_seed"] == 1  # each run its own noise
    for run in agg["runs"]:
        assert set(KEYS) <= set(run)
        assert run["margin_m"] == pytest.approx(run["min_true_gap_m"] - run["touch_gap_m"], abs=1e-18)
        assert run["end_state"]["fine_retracted"] is run["retracted"]
    sp = agg["spread"]
    assert set(sp) == set(SPREAD_KEYS) and sp["margin_m"]["n"] == 2
    assert sp["min_true_gap_m"]["min"] == min(run["min_true_gap_m"] for run in agg["runs"])
    assert agg["n_touched"] == sum(run["touched"] for run in agg["runs"])


def test_the_robustness_study_reports_margins_per_run_and_their_spread(paper_design):
    pts = [ModelPoint(3000.0, 20e-9, 1e-4), ModelPoint(2000.0, 30e-9, 2e-4)]
    rows = _analyse_chunk(paper_design.model_dump_json(), pts, True, 5, 0)
    for row in rows:
        for key in ("protocol_i", "landing"):
            assert set(KEYS) <= set(row[key])
            assert row[key]["margin_m"] == pytest.approx(row[key]["min_true_gap_m"] - row[key]["touch_gap_m"])
    assert rows[0]["landing"]["seed"] != rows[1]["landing"]["seed"]
    s = summarize_set(rows)["landing"]
    assert s["spread"]["margin_m"]["n"] == 2 and s["fraction_touched"] in (0.0, 0.5, 1.0)
    assert s["spread"]["detection_time_s"]["min"] > 0
    study = {"design": "paper", "seed": 5, "n": 2, "widen": 0.0, "summary": {"box": summarize_set(rows)},
             "models": {"box": rows}}  # fmt: skip
    md = report_markdown(study)
    assert "Margin to the sample (min true gap - touch gap 20.165 nm" in md and "touched in" in md
