"""The force PID meets its own design on the regulated curve (paper Section VII-B, Fig. 20).

Specs: 90 deg of phase margin, response time above 0.1 s; the PID is tuned on
the local slope of the landing's measured Delta-f(z) at the setpoint with the
PLL's lag in the model, and re-checked when the setpoint moves (gain
schedule on the measured curve). Measured here on the simulated AFM: land
with Protocol III, enter force control (bumpless: the reference does not
jump), step the setpoint -0.17 -> -0.30 Hz and back, and measure overshoot,
10-90 % and 5 % response times of the *measured* Delta-f.

- nominal model, every effect on (noise included): 6 noise seeds x 10 step
  cycles averaged (the 0.02 Hz PLL noise is 15 % of the step), then a 50 ms
  moving average;
- the 90 grid models, every effect on but the Delta-f noise (one run each).
  The position sensor's 1 nm noise stays on: it dithers the 5 nm encoder.
  Without any noise controller 2 limit-cycles by one encoder count, which at
  1e7 Hz/m is +-0.005 Hz on Delta-f (up to 7 % of the step read as
  "overshoot", present with the PID at rest as well).
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from afm.plans.plan import load_plan, parse_plan
from afm.plans.supervisor import Supervisor
from afm.simulation import kernel as kn
from afm.simulation.engine import Simulator
from afm.synthesis.pid import RETUNE_FRACTION, local_slope
from tests.parallel import map_runs

# its tests share expensive runs (module fixtures, `shared`): one worker runs them in turn, the other
# runs other tests meanwhile instead of waiting on the lock of a result being computed
pytestmark = pytest.mark.xdist_group("sim-force-pid-meets-design")

SP_LOW, SP_HIGH = -0.17, -0.30  # Hz
HOLD_S = 1.0  # s at each setpoint
OVERSHOOT_MAX = 0.05
RESPONSE_MIN_S = 0.1


def _protocol():
    """Protocol III from 1 um (one fine extension), force control at SP_LOW until told otherwise."""
    raw = load_plan("protocol-iii").model_dump(mode="json")
    raw["scenario"]["initial_gap_m"] = 1e-6
    for ph in raw["phases"]:
        if ph["name"] == "force":
            ph["setpoint_hz"] = SP_LOW
            ph["exits"] = []
    return parse_plan(raw, "protocol-iii from 1 um, force control held")


def land_and_step(design, model, config, n_cycles: int, settle_s: float = 2.0) -> dict:
    """Land, enter force control at SP_LOW, settle, then ``n_cycles`` of SP_LOW -> SP_HIGH -> SP_LOW.

    Returns the PID tuning, the rows around the switch and the measured
    Delta-f after every step (``up``: to SP_HIGH, ``down``: back to SP_LOW),
    each ``HOLD_S`` long at 50 kHz.
    """
    protocol = _protocol()
    sim = Simulator(design, model, protocol.scenario.apply(config))
    rows: list[np.ndarray] = []
    sup = Supervisor(sim, protocol, keep_records=False, on_rows=rows.append)
    sup.start()
    while sup.current is None or sup.current.name != "force":
        assert sup.state not in ("fault", "done", "diverged"), sup.message
        rows.clear()
        sup.step(2000)
    tuned = dict(sup.pid)
    n = round(settle_s / sim.dt)
    sup.step(n)
    entry = np.vstack(rows)
    up, down, retune_s = [], [], []
    for _ in range(n_cycles):
        for sp, old, out in ((SP_HIGH, SP_LOW, up), (SP_LOW, SP_HIGH, down)):
            rows.clear()
            t0 = time.perf_counter()
            sim.set_setpoint(sp)
            sup.retune_for_setpoint(sp, from_hz=old)
            retune_s.append(time.perf_counter() - t0)
            sup.step(round(HOLD_S / sim.dt))
            assert sup.state == "landed", sup.message
            out.append(np.vstack(rows)[:, kn.C_DF])
    return {
        "pid": tuned,
        "entry": entry,
        "up": np.array(up),
        "down": np.array(down),
        "dt": sim.dt,
        "retune_s": float(np.median(retune_s)) if retune_s else 0.0,
        "schedule": sup.pid_schedule,
        "probe": sim.probe,
    }


def step_metrics(y: np.ndarray, dt: float, y0: float, y1: float) -> tuple[float, float, float]:
    """Overshoot (fraction of the step), 10-90 % rise time and 5 % settling time (s) of ``y`` from y0 to y1."""
    s = (y - y0) / (y1 - y0)
    t = np.arange(s.size) * dt
    overshoot = max(0.0, float(s.max() - 1.0))
    rise = float(t[np.argmax(s >= 0.9)] - t[np.argmax(s >= 0.1)])
    out = np.nonzero(np.abs(s - 1.0) > 0.05)[0]
    settle = float(t[out[-1] + 1]) if out.size else 0.0
    return overshoot, rise, settle


def smooth(y: np.ndarray, dt: float, window_s: float = 0.05) -> np.ndarray:
    """Centred moving average (50 ms: the noise averages out, a 0.2 s response hardly changes)."""
    w = max(1, round(window_s / dt))
    k = np.ones(w) / w
    pad = np.concatenate([np.full(w, y[0]), y, np.full(w, y[-1])])
    return np.convolve(pad, k, mode="same")[w:-w]


def responses(run: dict, smooth_s: float = 0.0) -> dict[str, tuple[float, float, float]]:
    """Metrics of the mean response in each direction (mean over the cycles, optionally smoothed)."""
    out = {}
    for key, y0, y1 in (("up", SP_LOW, SP_HIGH), ("down", SP_HIGH, SP_LOW)):
        y = run[key].mean(axis=0)
        if smooth_s:
            y = smooth(y, run["dt"], smooth_s)
        out[key] = step_metrics(y, run["dt"], y0, y1)
    return out


def reference_jump_at_switch(entry: np.ndarray) -> float:
    ctrl = entry[:, kn.C_CTRL]
    i = int(np.argmax(ctrl == 3))
    assert i > 0 and np.all(ctrl[:i] == 2) and np.all(ctrl[i:] == 3)
    return float(abs(entry[i, kn.C_REF] - entry[i - 1, kn.C_REF]))


# --- nominal model, every effect on, noise averaged over seeds and cycles ------------------------------


@pytest.fixture(scope="module")
def nominal_runs(paper_design, sim_default):
    return [
        # 10 cycles each: after about 40 s the crash guard's bound on the Delta-f drift since the last zero (2 mHz/s)
        # reaches the -0.30 Hz setpoint's margin and holds the tip back (zero again to regulate longer there)
        land_and_step(paper_design, None, sim_default.model_copy(update={"seed": seed}), n_cycles=10)
        for seed in (1, 2, 3, 4, 5, 6)
    ]


def test_pid_is_tuned_on_the_local_slope_at_the_setpoint_with_the_pll(nominal_runs, probe):
    for run in nominal_runs:
        pid = run["pid"]
        assert pid["setpoint_hz"] == SP_LOW
        assert pid["pll_time_constant_s"] == probe.pll_time_constant_s
        assert pid["phase_margin_deg"] == pytest.approx(90.0, abs=0.5)
        assert pid["response_time_s"] > RESPONSE_MIN_S
        # the local slope at the setpoint, not the steepest piece of the curve nor the bundled slope
        sch = run["schedule"]
        assert pid["slope_hz_per_m"] == pytest.approx(sch.slope_at(SP_LOW), rel=0.05)
        assert abs(pid["slope_hz_per_m"]) < 0.8 * abs(pid["max_slope_hz_per_m"])
        # the measured curve is steeper at SP_HIGH: the schedule retunes there
        assert abs(sch.slope_at(SP_HIGH)) > (1 + RETUNE_FRACTION) * abs(sch.slope_at(SP_LOW))


def test_local_slope_of_a_known_curve():
    z = np.linspace(0, 100e-9, 20_000)
    df = -0.1 - 1e14 * z**2  # slope -2e14 z
    rng = np.random.default_rng(0)
    k = local_slope(z, df + rng.normal(0, 0.02, z.size), -0.1 - 1e14 * (60e-9) ** 2)
    assert k == pytest.approx(-2e14 * 60e-9, rel=0.05)


def test_force_control_is_entered_without_a_reference_jump(nominal_runs):
    for run in nominal_runs:
        assert reference_jump_at_switch(run["entry"]) < 1e-9


def test_setpoint_steps_meet_the_design_on_the_nominal_model_with_every_effect(nominal_runs):
    merged = {k: np.concatenate([r[k] for r in nominal_runs]) for k in ("up", "down")}
    merged["dt"] = nominal_runs[0]["dt"]
    for key, (overshoot, rise, settle) in responses(merged, smooth_s=0.05).items():
        assert overshoot <= OVERSHOOT_MAX, (key, overshoot)
        assert rise > RESPONSE_MIN_S and settle > RESPONSE_MIN_S, (key, rise, settle)
        assert settle < HOLD_S, (key, settle)  # it did settle within the hold


# --- the 90 grid models, every effect on but the noises -------------------------------------------------


@pytest.fixture(scope="module")
def grid_runs(paper_design, sim_default, grid, shared):
    cfg = sim_default.model_copy(update={"probe": sim_default.probe.model_copy(update={"noise": False})})

    def one(i, m):
        run = land_and_step(paper_design, m, cfg.model_copy(update={"seed": i + 1}), n_cycles=1, settle_s=1.0)
        return {"label": m.label(), "jump": reference_jump_at_switch(run["entry"]), **responses(run)}

    def compute():
        return map_runs(one, grid.models)

    return shared.get("force-pid-grid", compute)


def test_setpoint_steps_meet_the_design_on_every_grid_model(grid_runs):
    assert len(grid_runs) == 90
    for key in ("up", "down"):  # the README's figures: pytest -s tests/simulation/test_force_pid_meets_design.py
        ov = [r[key][0] for r in grid_runs]
        rise = [r[key][1] for r in grid_runs]
        print(
            f"force PID {key}, 90 grid models: overshoot {100 * min(ov):.1f}-{100 * max(ov):.1f} %, "
            f"rise {min(rise):.2f}-{max(rise):.2f} s; largest reference jump at entry "
            f"{max(r['jump'] for r in grid_runs):.1e} m"
        )
    for r in grid_runs:
        assert r["jump"] < 1e-9, r["label"]
        for key in ("up", "down"):
            overshoot, rise, settle = r[key]
            assert overshoot <= OVERSHOOT_MAX, (r["label"], key, overshoot)
            assert rise > RESPONSE_MIN_S and settle > RESPONSE_MIN_S, (r["label"], key, rise, settle)
            assert settle < HOLD_S, (r["label"], key, settle)
