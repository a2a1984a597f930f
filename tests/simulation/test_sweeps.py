"""Force-distance sweeps (paper Section VII-A, Fig. 19): the loop area, the measured hysteresis, the CSV."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from pydantic import ValidationError

from afm.errors import RunIncomplete
from afm.plans import PlanError
from afm.plans.runs import land_and_sweep
from afm.plans.sweep import branches, loop_area, sweep_center, sweep_columns
from afm.simulation.config import CoarseCfg
from afm_shared.schemas import SWEEP_CSV_COLUMNS, SweepRequest
from afm_shared.sweep_csv import APPROACH, RETRACT, SweepCSVError, read_sweep_csv, write_sweep_csv

# its tests share expensive runs (module fixtures, `shared`): one worker runs them in turn, the other
# runs other tests meanwhile instead of waiting on the lock of a result being computed
pytestmark = pytest.mark.xdist_group("sim-sweeps")

AMPLITUDE_M = 200e-9


# --- loop_area on known curves ------------------------------------------------------------------------


def _loop(shift_hz: float, noise_hz: float, n: int = 4000, seed: int = 0):
    """One cycle of z = A sin(wt) over a tanh-shaped curve; the retract branch shifted by ``shift_hz``."""
    t = np.linspace(0, 2 * math.pi, n, endpoint=False)
    z = AMPLITUDE_M * np.sin(t - math.pi / 2)
    br = branches(t, z)
    df = -0.2 * (1 + np.tanh(z / 80e-9)) + np.where(br == RETRACT, -shift_hz, 0.0)
    df = df + np.random.default_rng(seed).normal(0.0, noise_hz, n)
    return z, df, br


def test_loop_area_is_the_enclosed_area():
    z, df, br = _loop(shift_hz=0.01, noise_hz=0.0)
    span = z.max() - z.min()
    assert loop_area(z, df, br) == pytest.approx(0.01 * span, rel=0.03)
    # the shoelace area of the same closed curve
    shoelace = 0.5 * abs(np.sum(z * np.roll(df, -1) - np.roll(z, -1) * df))
    assert loop_area(z, df, br) == pytest.approx(shoelace, rel=0.05)


def test_loop_area_of_coinciding_noisy_branches_is_the_noise_not_a_loop():
    """Two branches equal within the noise: their area must be far below that of a loop as wide as the noise."""
    areas = [loop_area(*_loop(shift_hz=0.0, noise_hz=0.02, seed=s)) for s in range(5)]
    span = 2 * AMPLITUDE_M
    assert max(areas) < 0.1 * 0.02 * span  # integrating |difference| bin by bin gives ~0.2 x 0.02 x span here
    assert loop_area(*_loop(shift_hz=0.02, noise_hz=0.02)) == pytest.approx(0.02 * span, rel=0.15)


def test_branches_follow_the_reference_direction():
    t = np.linspace(0, 4 * math.pi, 2001)
    z = np.sin(t - math.pi / 2)
    br = branches(t, z)
    rising = np.gradient(z, t) > 1e-3
    falling = np.gradient(z, t) < -1e-3
    assert np.all(br[rising] == APPROACH) and np.all(br[falling] == RETRACT)


# --- the measured hysteresis of Fig. 19 -------------------------------------------------------------------


def _sweep(design, config, omega: float, cycles: int) -> dict:
    req = SweepRequest(omega_rad_s=omega, amplitude_m=AMPLITUDE_M, cycles=cycles)
    text, info = land_and_sweep(design, req, config)
    c = info["columns"]
    z, det, br = c["z_m"], c["delta_f_detrended_hz"], c["branch"]
    return {
        "area": info["loop_area_hz_m"],
        "recomputed_area": loop_area(z, det, br),
        "z_span": float(np.ptp(z)),
        "ref_span": float(np.ptp(c["z_ref_m"])),
        "n_branch": np.bincount(br, minlength=2).tolist(),
        "cycles": sorted(set(c["cycle"].tolist())),
        "duration": float(c["time_s"][-1] - c["time_s"][0]),
        "min_df": float(c["delta_f_hz"].min()),
        "slope": info["max_slope_hz_per_m"],
        "csv_head": text[:4000],
        "csv_lines": text.count("\n"),
        "few": {k: v[::500] for k, v in c.items()},  # a decimated copy for the CSV round trip
    }


@pytest.fixture(scope="module")
def sweeps(paper_design, sim_default, shared):
    """200 nm sweeps below the contact threshold: 10 cycles at 5 rad/s, 2 at 0.5 rad/s (38 s of simulated time).

    Ten cycles at 5 rad/s so that the PLL noise (correlated over its 16 ms time
    constant) averages out of the 5 rad/s loop as well as out of the 25 s of the
    slow one: with 3 cycles the area varied by a factor 2 with the noise draw.
    """
    return shared.get(
        "sweeps",
        lambda: {w: _sweep(paper_design, sim_default, w, n) for w, n in ((5.0, 10), (0.5, 2))},
    )


@pytest.mark.slow
def test_the_approach_retract_hysteresis_is_there_at_5_rad_s_and_not_at_0_5(sweeps, probe):
    fast, slow = sweeps[5.0], sweeps[0.5]
    for s, cycles in ((fast, 10), (slow, 2)):
        assert s["area"] == s["recomputed_area"]
        assert s["ref_span"] == pytest.approx(2 * AMPLITUDE_M, rel=1e-3)
        assert s["cycles"] == list(range(cycles))
        # half the samples on each branch, to a sample per turning point (the record is decimated)
        assert abs(s["n_branch"][APPROACH] - s["n_branch"][RETRACT]) <= 2 * cycles
        assert probe.crash_limit_hz < s["min_df"] < probe.detection_hz  # inside the force region, short of contact
    ratio = fast["area"] / slow["area"]
    # 10x the speed: the PLL lag's loop grows about 10x; at 0.5 rad/s what is left is mostly noise and drift
    # (measured 3.0-5.3 over four noise seeds)
    assert ratio > 2.5
    # mean distance between the branches: within the noise at 0.5 rad/s, well above it at 5 rad/s
    sep_slow, sep_fast = slow["area"] / slow["z_span"], fast["area"] / fast["z_span"]
    assert sep_slow < 0.25 * probe.noise_hz_rms
    assert sep_fast > 0.5 * probe.noise_hz_rms


def test_the_sweep_csv_round_trips(sweeps):
    s = sweeps[5.0]
    meta_lines = [ln for ln in s["csv_head"].splitlines() if ln.startswith("#")]
    assert meta_lines[0] == "# afm approach/retract curve (format afm-sweep-csv/1)"
    text = write_sweep_csv(s["few"], {"omega_rad_s": 5.0, "note": "x"})
    meta, cols = read_sweep_csv(text)
    assert meta["omega_rad_s"] == "5.0" and meta["note"] == "x"
    assert list(cols) == list(SWEEP_CSV_COLUMNS)
    for k in ("z_m", "z_ref_m", "delta_f_hz", "delta_f_detrended_hz"):
        assert np.allclose(cols[k], s["few"][k], rtol=1e-5, atol=1e-6 if "delta" in k else 1e-12)
    assert np.array_equal(cols["branch"], s["few"]["branch"]) and np.array_equal(cols["cycle"], s["few"]["cycle"])


def test_the_sweep_csv_metadata_is_json_beyond_one_line_strings_and_a_path_reads_too(sweeps, tmp_path):
    """What the service's files held before: ``model: {'target': 'tcp', ...}``, ``center_m: None``, Python's."""
    few = sweeps[5.0]["few"]
    meta = {"center_m": None, "touched": False, "model": {"target": "tcp", "rate_hz": 5e4}, "n": 3,
            "message": "line one\n1.0,0,0,0,0,0,approach,0"}  # fmt: skip
    text = write_sweep_csv(few, meta)
    back, cols = read_sweep_csv(text)
    assert {k: json.loads(back[k]) for k in meta} == meta
    assert len(cols["time_s"]) == len(few["time_s"])  # the message's line break could not add a row
    path = tmp_path / "curve.csv"
    path.write_text(text)
    assert read_sweep_csv(path)[0] == back
    with pytest.raises(SweepCSVError, match=r"is a file name, not its text: pass Path\("):
        read_sweep_csv(str(path))


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("# x\nfoo,bar\n1,2\n", "expected the header"),
        ("", "expected the header"),
        (",".join(SWEEP_CSV_COLUMNS) + "\n1,2,3\n", "wrong number of columns"),
        (",".join(SWEEP_CSV_COLUMNS) + "\n0,1,1,0.1,0.1,1,sideways,0\n", "bad value"),
        (",".join(SWEEP_CSV_COLUMNS) + "\n0,1,1,nope,0.1,1,approach,0\n", "bad value"),
    ],
)
def test_a_malformed_sweep_csv_is_refused(text, message):
    with pytest.raises(SweepCSVError, match=message):
        read_sweep_csv(text)


def test_sweep_columns_keep_the_raw_signal_beside_the_detrended_one():
    t = np.linspace(0, 10, 5001)
    z = 1e-7 * np.sin(t)
    df = 0.01 * t  # a pure drift
    cols = sweep_columns(t, z, z, df, np.zeros_like(t), 1.0)
    assert np.array_equal(cols["delta_f_hz"], df)
    assert np.abs(cols["delta_f_detrended_hz"]).max() < 1e-9  # the drift is removed, the raw data kept


# --- bad sweep requests -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("omega_rad_s", 0.0),
        ("omega_rad_s", math.nan),
        ("omega_rad_s", math.inf),
        ("omega_rad_s", 1e3),
        ("amplitude_m", -1e-9),
        ("amplitude_m", 2e-6),
        ("amplitude_m", math.nan),
        ("cycles", 0),
        ("cycles", 1000),
        ("center_m", math.nan),
        ("center_m", -1e-7),
    ],
)
def test_a_bad_sweep_request_is_refused(field, value):
    raw = {"omega_rad_s": 0.5, "amplitude_m": AMPLITUDE_M, "cycles": 2, field: value}
    with pytest.raises(ValidationError, match=field):
        SweepRequest(**raw)


def test_a_sweep_outside_the_fine_travel_is_refused(fine_travel):
    req = SweepRequest(omega_rad_s=0.5, amplitude_m=AMPLITUDE_M, cycles=1, center_m=1.4e-6)
    with pytest.raises(PlanError, match="leaves the fine travel"):
        sweep_center(req, None, fine_travel)
    with pytest.raises(PlanError, match="land the tip first"):
        sweep_center(SweepRequest(omega_rad_s=0.5, amplitude_m=AMPLITUDE_M, cycles=1), None, fine_travel)
    # anchored on a landing whose threshold is too close to 0: the bottom of the sine would be below 0
    with pytest.raises(PlanError, match="leaves the fine travel"):
        sweep_center(SweepRequest(omega_rad_s=0.5, amplitude_m=AMPLITUDE_M, cycles=1), 300e-9, fine_travel)


def test_land_and_sweep_refuses_a_bad_centre_before_it_lands(paper_design, sim_default):
    """With the coarse stage disabled a landing from far away cannot succeed: only an early check answers this."""
    far = sim_default.model_copy(
        update={
            "coarse": CoarseCfg(enabled=False),
            "sample": sim_default.sample.model_copy(update={"initial_gap_m": 1e-4}),
        }
    )
    req = SweepRequest(omega_rad_s=0.5, amplitude_m=AMPLITUDE_M, cycles=1, center_m=1.4e-6)
    with pytest.raises(PlanError, match="leaves the fine travel"):
        land_and_sweep(paper_design, req, far)
    # and the same landing with a good request reports that it could not land (no exception from the loop)
    with pytest.raises(RunIncomplete, match=r"landing did not complete.*coarse stage is disabled"):
        land_and_sweep(paper_design, req.model_copy(update={"center_m": 0.7e-6}), far)
