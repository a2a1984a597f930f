"""The sweeps of the paper's Fig. 19: 1 um, 200 nm and 150 nm ranges at 0.5 and 5 rad/s, up to the threshold.

The sizes are peak-to-peak ranges (``range_m`` = 2A; ``amplitude_m`` = A is
the other way to say it, see :mod:`afm.plans.sweep`). Every curve reaches
the contact threshold without touching (``margin_m`` > 0), and the
approach/retract branches of one detrended sweep separate by several sigmas
of its own free-space noise at 5 rad/s and stay within the noise at 0.5 rad/s.
Each number is checked on two noise seeds.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from pydantic import ValidationError

from afm.plans import PlanError
from afm.plans.sweep import (
    FIG19_RANGES_M,
    TOP_MARGIN_M,
    branches,
    hysteresis,
    sweep_center,
    sweep_plan,
)
from afm_shared.schemas import SweepRequest
from afm_shared.sweep_csv import read_sweep_csv
from tests.parallel import map_runs

# its tests share expensive runs (module fixtures, `shared`): one worker runs them in turn, the other
# runs other tests meanwhile instead of waiting on the lock of a result being computed
pytestmark = pytest.mark.xdist_group("sim-fig19-sweeps")

SEEDS = (2, 3)


def afm(*args):
    return subprocess.run(
        [sys.executable, "-m", "afm.cli", *map(str, args)], capture_output=True, text=True, timeout=900
    )


# --- the request: amplitude or peak-to-peak range -----------------------------------------------------------


@pytest.mark.parametrize("range_m", FIG19_RANGES_M)
def test_the_paper_ranges_are_accepted_as_peak_to_peak(range_m, fine_travel):
    req = SweepRequest(omega_rad_s=5.0, range_m=range_m, cycles=2)
    assert req.amplitude_m == pytest.approx(range_m / 2) and req.peak_to_peak_m == pytest.approx(range_m)
    assert req.size_given_as == "range_m"
    same = SweepRequest(omega_rad_s=5.0, amplitude_m=range_m / 2, cycles=2)
    assert same.amplitude_m == req.amplitude_m and same.size_given_as == "amplitude_m"
    # a dumped request validates again (the service stores and the TCP target sends the dump)
    assert SweepRequest.model_validate(req.model_dump()).amplitude_m == req.amplitude_m
    # centred on a landing whose -0.4 Hz reading is at 1.13 um: the top half an encoder step below it
    threshold = 1.13e-6
    center = sweep_center(req, threshold, fine_travel)
    assert center + req.amplitude_m == pytest.approx(threshold - TOP_MARGIN_M)
    assert center - req.amplitude_m == pytest.approx(threshold - TOP_MARGIN_M - range_m)
    plan = sweep_plan(req, center, 0.9e-6)
    sine = next(p for p in plan.phases if p.name == "sweep").reference
    assert sine.kind == "sine" and sine.amplitude_m == pytest.approx(range_m / 2) and sine.center == center


@pytest.mark.parametrize(
    ("raw", "field"),
    [
        ({"amplitude_m": 100e-9, "range_m": 200e-9}, "range_m"),  # both: refused even when consistent
        ({"amplitude_m": 100e-9, "range_m": 300e-9}, "amplitude_m"),
        ({}, "range_m"),
        ({"range_m": -1e-9}, "range_m"),
        ({"amplitude_m": -1e-9}, "amplitude_m"),
        ({"range_m": 0.0}, "range_m"),
        ({"range_m": math.nan}, "range_m"),
        ({"range_m": 2e-6}, "range_m"),  # more than the 1.5 um fine travel
        ({"amplitude_m": 1e-6}, "amplitude_m"),  # 2 um peak to peak
    ],
)
def test_a_bad_sweep_size_is_refused_naming_the_field(raw, field):
    with pytest.raises(ValidationError, match=field):
        SweepRequest(omega_rad_s=0.5, cycles=2, **raw)


def test_the_cli_names_the_option_of_a_range_that_does_not_fit(tmp_path):
    # the same refusal as below, after the landing, from the command line: its option, not the field
    r = afm("sweep", "--omega", "0.5", "--range", "1e-6", "--cycles", "1", "--out", tmp_path / "c.csv")
    assert r.returncode == 2 and "leaves the fine travel" in r.stderr, r.stderr
    assert "reduce --range 1000 nm or move --center" in r.stderr and "range_m" not in r.stderr
    assert not (tmp_path / "c.csv").exists()


def test_a_range_that_does_not_fit_below_the_threshold_is_refused_naming_range_m(fine_travel):
    # the default sample puts the -0.4 Hz point at 0.98 um: a 1 um range would go below 0
    req = SweepRequest(omega_rad_s=0.5, range_m=1e-6, cycles=1)
    with pytest.raises(PlanError, match=r"leaves the fine travel.*reduce range_m 1000 nm"):
        sweep_center(req, 0.98e-6, fine_travel)
    with pytest.raises(PlanError, match="reduce amplitude_m 500 nm"):
        sweep_center(SweepRequest(omega_rad_s=0.5, amplitude_m=500e-9, cycles=1), 0.98e-6, fine_travel)


def test_the_cli_refuses_both_sizes_and_a_missing_report(tmp_path):
    r = afm("sweep", "--omega", "5", "--amplitude", "1e-7", "--range", "2e-7", "--out", tmp_path / "c.csv")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    # named as the user gave them: the options, not the request's fields
    assert "give either --amplitude" in r.stderr and "or --range" in r.stderr and "range_m" not in r.stderr
    r = afm("sweep", "--omega", "-1", "--amplitude", "1e-7", "--out", tmp_path / "c.csv")
    assert r.returncode == 2 and "--omega: Input should be greater than 0" in r.stderr
    r = afm("sweep", "--paper-fig19")
    assert r.returncode == 2 and "--report" in r.stderr
    assert list(tmp_path.iterdir()) == []


# --- the hysteresis measure on known curves -----------------------------------------------------------------


def _curve(shift_hz, seed, n=40000):
    t = np.linspace(0, 20 * math.pi, n, endpoint=False)
    z = 100e-9 * np.sin(t - math.pi / 2)
    br = branches(t, z)
    df = -0.2 * (1 + np.tanh((z - 60e-9) / 20e-9)) + np.where(br == 1, -shift_hz, 0.0)
    return z, df + np.random.default_rng(seed).normal(0.0, 0.02, n), br


def test_hysteresis_is_the_branch_separation_in_sigmas_of_the_free_space_noise():
    for seed in range(3):
        h = hysteresis(*_curve(0.1, seed), force_level_hz=-0.1)
        assert h.noise_std_hz == pytest.approx(0.02, rel=0.1)
        assert h.separation_hz == pytest.approx(0.1, abs=0.02)
        assert h.separation_sigma == pytest.approx(5.0, rel=0.25)
        none = hysteresis(*_curve(0.0, seed), force_level_hz=-0.1)
        assert none.separation_sigma < 1.0


# --- the six sweeps of Fig. 19, on two noise seeds ------------------------------------------------------------


@pytest.fixture(scope="module")
def fig19(tmp_path_factory, shared):
    def one(_, seed):  # one CLI process per seed, side by side
        d = tmp_path_factory.mktemp(f"fig19-{seed}")
        r = afm("sweep", "--paper-fig19", "--seed", seed, "--report", d)
        assert r.returncode == 0, r.stderr
        doc = json.loads((d / "fig19.json").read_text())
        csvs = {s["csv"]: (d / s["csv"]).read_text() for s in doc["sweeps"]}
        return {"doc": doc, "png": (d / "fig19.png").stat().st_size, "csvs": csvs, "stdout": r.stdout}

    def run():
        return dict(zip(SEEDS, map_runs(one, SEEDS), strict=True))

    return shared.get("fig19-sweeps", run)


def _by(doc):
    return {(s["omega_rad_s"], round(s["range_m"] * 1e9)): s for s in doc["sweeps"]}


@pytest.mark.slow
def test_fig19_report_files_and_numbers(fig19):
    for seed in SEEDS:
        f = fig19[seed]
        assert f["png"] > 10000
        doc = f["doc"]
        assert doc["format"] == "afm-sweep-report/1" and "peak-to-peak" in doc["size_convention"]
        assert len(doc["sweeps"]) == 6 and set(_by(doc)) == {(w, r) for w in (0.5, 5.0) for r in (1000, 200, 150)}
        for s in doc["sweeps"]:
            for k in ("separation_hz", "noise_std_hz", "separation_sigma", "touch_gap_m", "min_true_gap_m", "margin_m"):
                assert math.isfinite(s[k]), k
            assert s["separation_sigma"] == pytest.approx(s["separation_hz"] / s["noise_std_hz"])
            assert s["seed"] == seed and s["size_given_as"] == "range_m"
        assert "sigma" in f["stdout"]


@pytest.mark.slow
def test_fig19_sweeps_span_the_range_and_reach_the_threshold_without_touching(fig19, probe):
    for seed in SEEDS:
        for (_, range_nm), s in _by(fig19[seed]["doc"]).items():
            assert s["z_ref_max_m"] - s["z_ref_min_m"] == pytest.approx(range_nm * 1e-9, rel=1e-3)
            # the top at the landing's threshold reading, or as deep as the crash guard lets a sweep go at speed
            # (what the landing explored, less the drift bound over the sweep): a few nm shallower at most
            top = s["threshold_z_m"] - TOP_MARGIN_M
            assert top - 8e-9 < s["z_ref_max_m"] <= top + 1e-12
            assert s["touch_gap_m"] == pytest.approx(probe.periodic_contact_gap_m)
            assert s["margin_m"] == pytest.approx(s["min_true_gap_m"] - s["touch_gap_m"])
            assert s["margin_m"] > 0  # never touched
            # down to the threshold: the raw Delta-f reaches at least 3/4 of the -0.4 Hz, short of the crash limit
            assert probe.crash_limit_hz < s["min_delta_f_hz"] < 0.75 * probe.contact_threshold_hz
            assert s["state"] in ("landed", "done")


@pytest.mark.slow
def test_fig19_hysteresis_in_sigmas_at_5_rad_s_and_not_at_0_5(fig19):
    """Measured on seeds 2 and 3 (and 1): 1 um 3.9-4.8 sigma at 5 rad/s, 0.65-0.87 at 0.5; 200 nm 2.1-3.8 / 0.7-1.0;
    150 nm 2.0-3.1 / 0.4-0.9. Only the 1 um range reaches 3 sigma with the 17.5 ms PLL lag (the next test): over
    seeds 1-10 its separation is 3.6-5.1 sigma (3.6-5.6 with the landing's former 5-ms detection hold), so a
    bound of 4 held for a few seeds only."""
    for seed in SEEDS:
        by = _by(fig19[seed]["doc"])
        for r in (1000, 200, 150):
            fast, slow = by[(5.0, r)]["separation_sigma"], by[(0.5, r)]["separation_sigma"]
            assert slow < 1.5, (seed, r, slow)  # within the noise at 0.5 rad/s
            assert fast > slow, (seed, r, fast, slow)
            assert fast >= (3.0 if r == 1000 else 1.5), (seed, r, fast)


@pytest.mark.slow
def test_fig19_hysteresis_at_5_rad_s_is_the_pll_lag(fig19):
    """The separation is what the PLL's delay makes of the sweep's own slope and speed (2 |dDelta-f/dz| v lag):
    measured (seed 1, 2026-12-24) 90.0 / 44.9 / 41.1 mHz against 90.4 / 65.8 / 57.7 mHz predicted for 1 um / 200 /
    150 nm. The small ranges cannot separate by more sigmas than the lag predicts (3.1-3.5), whatever the analysis."""
    for seed in SEEDS:
        for s in fig19[seed]["doc"]["sweeps"]:
            pred, meas = s["lag_separation_hz"], s["separation_hz"]
            if s["omega_rad_s"] == 5.0:
                assert 0.5 * pred < meas < 1.5 * pred, (seed, s["range_m"], meas, pred)
            else:  # ten times slower: the lag's share is below the noise, what is measured is the noise
                assert s["lag_separation_sigma"] < 0.75, (seed, s["range_m"], s["lag_separation_sigma"])


@pytest.mark.slow
def test_fig19_csv_metadata_carries_the_safety_figures(fig19):
    for seed in SEEDS:
        f = fig19[seed]
        for s in f["doc"]["sweeps"]:
            meta, cols = read_sweep_csv(f["csvs"][s["csv"]])
            for k in ("touch_gap_m", "min_true_gap_m", "margin_m", "range_m", "amplitude_m", "separation_sigma"):
                assert k in meta, k
            assert float(meta["margin_m"]) == pytest.approx(s["margin_m"], rel=1e-9)
            assert float(meta["touch_gap_m"]) == pytest.approx(s["touch_gap_m"], rel=1e-9)
            assert float(meta["range_m"]) == pytest.approx(2 * float(meta["amplitude_m"]))
            assert np.ptp(cols["z_ref_m"]) == pytest.approx(s["range_m"], rel=1e-3)
