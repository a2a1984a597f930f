"""The UI's model of the loop: force regions, the telemetry window, force-distance curves, availability."""

from __future__ import annotations

import numpy as np
import pytest

from afm_shared.schemas import EventMsg, LoopState, SafetyLimits, StateMsg, TelemetryFrame, TelemetryHello
from afm_shared.schemas.loop import FLAG_RECORDING
from afm_shared.sweep_csv import APPROACH, RETRACT, SWEEP_CSV_COLUMNS, SweepCSVError, write_sweep_csv
from afm_ui.state import (
    COLUMNS,
    DF,
    LoopModel,
    Ring,
    T,
    approach_retract_curves,
    availability,
    envelope,
    force_region,
    notification_for,
    recorded_curves,
    retract_branch,
)

LIMITS = SafetyLimits(
    crash_delta_f_hz=-1.0,
    abort_abs_delta_f_hz=5.0,
    u_min_v=0.0,
    u_max_v=100.0,
    fine_travel_m=1.5e-6,
    setpoint_min_hz=-0.4,
    setpoint_max_hz=-0.1,
)


def loop_state(**changes) -> LoopState:
    base = dict(
        target_kind="sim",
        target_online=True,
        mode="retracted",
        online_controller="c1",
        selector="controller2",
        time_s=1.0,
        z_m=0.0,
        z_ref_m=0.0,
        delta_f_hz=0.0,
        u_v=0.0,
        coarse_position_m=0.0,
        force_setpoint_hz=-0.4,
        contact_detected=False,
        limits=LIMITS,
        phase_names=["extend", "landed"],
    )
    return LoopState(**{**base, **changes})


def frame(t: np.ndarray, *, z=None, z_ref=None, df=None, flags=0, seq=1) -> TelemetryFrame:
    n = t.size
    return TelemetryFrame(
        seq=seq,
        first_sample=0,
        dt_s=1e-3,
        send_time=0.0,
        sample_wall_time=0.0,
        overflow=False,
        dropped=0,
        t_s=t.tolist(),
        z_m=(np.zeros(n) if z is None else z).tolist(),
        z_ref_m=(np.zeros(n) if z_ref is None else z_ref).tolist(),
        delta_f_hz=(np.zeros(n) if df is None else df).tolist(),
        u_v=[0.0] * n,
        controller=[2] * n,
        phase=[0] * n,
        flags=[flags] * n,
    )


@pytest.mark.parametrize(
    ("df", "region"),
    [(0.05, "free"), (-0.099, "free"), (-0.1, "attractive"), (-0.39, "attractive"), (-0.4, "contact"), (-1.0, "crash")],
)
def test_force_region_follows_delta_f_and_the_limits(df, region):
    assert force_region(df, LIMITS) == region


def test_without_limits_there_is_no_crash_region():
    assert force_region(-3.0) == "contact"


def test_ring_keeps_the_newest_rows_in_order():
    ring = Ring(5, 1)
    ring.extend(np.arange(3.0)[:, None])
    assert ring.snapshot()[:, 0].tolist() == [0, 1, 2]
    ring.extend(np.arange(3.0, 7.0)[:, None])
    assert ring.snapshot()[:, 0].tolist() == [2, 3, 4, 5, 6]
    assert ring.last()[0] == 6
    ring.extend(np.arange(10.0, 20.0)[:, None])  # a block longer than the ring
    assert ring.snapshot()[:, 0].tolist() == [15, 16, 17, 18, 19]
    ring.clear()
    assert len(ring) == 0 and ring.last() is None


def test_envelope_decimates_but_keeps_a_one_sample_spike():
    x = np.arange(10_000) * 1e-3
    y = np.zeros_like(x)
    y[4321] = -1.2  # a crash-limit dip of one sample
    xd, (yd,) = envelope(x, [y], 2000)
    assert xd.size <= 2000 and yd.size == xd.size
    assert yd.min() == -1.2
    assert np.all(np.diff(xd) >= 0)  # uPlot needs a sorted x
    assert xd[-2] >= x[-10]  # the newest samples are always shown


def test_envelope_leaves_short_series_alone():
    x = np.arange(10.0)
    xd, (yd,) = envelope(x, [x * 2], 2000)
    assert xd is x and np.array_equal(yd, x * 2)


def test_approach_and_retract_curves_are_binned_on_one_z_grid():
    t = np.linspace(0, 2 * np.pi, 2000)
    z_ref = 1e-7 * np.sin(t)
    df = -0.5 * (z_ref > 0) * z_ref / 1e-7
    retract = retract_branch(z_ref)
    z_nm, a, r = approach_retract_curves(z_ref, df, retract, n_bins=50)
    assert z_nm.size == 50 and np.all(np.diff(z_nm) > 0)
    assert z_nm[0] == pytest.approx(-98) and z_nm[-1] == pytest.approx(98)  # centres of 4 nm bins
    assert np.isfinite(a).sum() > 40 and np.isfinite(r).sum() > 40
    assert np.nanmin(a) == pytest.approx(-0.5, abs=0.05)


def test_retract_branch_labels_a_falling_reference():
    z = np.concatenate([np.linspace(0, 1, 50), np.linspace(1, 0, 50)])
    branch = retract_branch(z)
    assert not branch[:45].any() and branch[55:].all()


def test_a_recorded_sweep_csv_is_drawn_as_its_two_branches_on_the_detrended_delta_f():
    # what the service streams for a sweep: a falling retract branch 0.1 Hz below the approach, and a drift that
    # the raw column carries and the detrended one does not
    n = 400
    z = np.concatenate([np.linspace(0, 1e-7, n // 2), np.linspace(1e-7, 0, n // 2)])
    branch = np.where(np.arange(n) < n // 2, APPROACH, RETRACT)
    detrended = -z / 1e-7 - 0.1 * (branch == RETRACT)
    cols = {c: np.zeros(n) for c in SWEEP_CSV_COLUMNS}
    cols.update(z_m=z, z_ref_m=z, delta_f_detrended_hz=detrended, delta_f_hz=detrended + 5.0, branch=branch)
    x, approach, retract = recorded_curves(write_sweep_csv(cols, {"sweep_id": "sw-1"}), n_bins=10)
    assert x[0] == pytest.approx(5.0) and x[-1] == pytest.approx(95.0)  # bin centres, nm
    assert np.all(np.isfinite(approach)) and np.all(np.isfinite(retract))
    assert np.allclose(approach - retract, 0.1, atol=1e-6)  # the detrended column, not the drifting raw one
    assert approach.max() < 0.0


def test_a_text_that_is_not_a_sweep_csv_is_refused_with_what_it_lacks():
    with pytest.raises(SweepCSVError, match="expected the header"):
        recorded_curves("time_s,z_m,delta_f_hz,branch\n0.0,1e-7,-0.1,approach\n")


def test_the_model_follows_hello_frames_state_and_events():
    model = LoopModel(window_s=1.0, rate_hz=1000)
    model.on_hello(TelemetryHello(loop_rate_hz=50_000, rate_hz=500, decimation=100, state=loop_state()))
    assert model.connection.connected and model.samples.capacity == 500
    model.on_frame(frame(np.arange(10) * 2e-3, df=np.full(10, -0.2)))
    assert len(model.samples) == 10
    view = model.live_view()
    assert view.t_s.size == 10 and view.latest[DF] == pytest.approx(-0.2)
    model.on_state(StateMsg(state=loop_state(mode="landing", lease_holder="tab-1")))
    assert model.lease_holder == "tab-1"
    model.on_state(
        StateMsg(state=loop_state(mode="landing", delta_f_hz=-0.2, detection_z_m=9e-7, threshold_z_m=9.3e-7))
    )
    tip = model.tip()  # the tip as every panel shows it: from the state, not from the newest sample or the events
    assert (tip.region, tip.detection_z_m, tip.contact_z_m, tip.surface_m) == ("attractive", 9e-7, 9.3e-7, 9.3e-7)
    model.on_event(
        EventMsg(
            kind="switch",
            time_s=3,
            wall_time=0,
            message="m",
            detail={"time_s": 3, "from": "c1", "to": "c2", "jump_v": 0.002},
        )
    )
    assert model.last_switch.to_controller == "c2" and model.last_switch.jump_v == 0.002
    model.on_disconnected("gone", 1, 0.25)
    assert not model.connection.connected and model.connection.retry_in_s == 0.25


def test_a_restarted_backend_starts_a_new_window():
    model = LoopModel(window_s=1.0, rate_hz=1000)
    model.on_frame(frame(np.arange(10) * 1e-3 + 50.0))
    model.on_frame(frame(np.arange(5) * 1e-3))  # the loop's clock went back
    assert len(model.samples) == 5 and model.samples.snapshot()[0, T] == 0.0
    assert len(COLUMNS) == model.samples.snapshot().shape[1]


def test_the_sweep_trace_takes_recorded_samples_of_the_current_sweep():
    model = LoopModel()
    model.on_event(EventMsg(kind="sweep_started", time_s=0, wall_time=0, message="", detail={"sweep_id": "sw-9"}))
    t = np.arange(100) * 1e-3
    z = 1e-7 * np.sin(2 * np.pi * t / 0.1)
    model.on_frame(frame(t, z=z, z_ref=z, df=-z / 1e-6, flags=FLAG_RECORDING))
    model.on_frame(frame(t + 0.1, z=z, z_ref=z, flags=0))  # not recorded: not part of the curve
    assert model.trace.label == "sweep sw-9" and model.trace.n_samples == 100
    x, a, r = model.trace.curves(n_bins=20)
    assert x.size == 20 and np.isfinite(a).any() and np.isfinite(r).any()
    assert model.trace.curves(n_bins=20)[0] is x  # cached until new samples arrive


def test_only_the_holder_operates_and_retract_is_nobodys_privilege():
    me, other = "ui-a:1-tab-0", "ui-a:1-tab-1"
    free = availability(loop_state(), me, has_token=True, connected=True)
    assert free.take and not free.land and "Take control" in free.reason
    mine = availability(loop_state(lease_holder=me), me, has_token=True, connected=True)
    assert mine.in_control and mine.land and mine.release and not mine.take and not mine.selector
    theirs = availability(loop_state(lease_holder=other), me, has_token=True, connected=True)
    assert not (theirs.take or theirs.land or theirs.release or theirs.setpoint) and other in theirs.reason
    assert not availability(loop_state(), me, has_token=False, connected=True).take
    assert not availability(loop_state(lease_holder=me), me, has_token=True, connected=False).land


@pytest.mark.parametrize(
    ("mode", "allowed"),
    [
        ("retracted", {"land", "load_design"}),
        ("approaching", set()),
        ("in_contact_region", {"selector", "sweep"}),
        ("force_control", {"selector"}),
        ("sweeping", set()),
        ("fault", {"land", "load_design"}),
    ],
)
def test_what_the_holder_may_do_depends_on_the_mode(mode, allowed):
    can = availability(loop_state(mode=mode, lease_holder="me"), "me", has_token=True, connected=True)
    actions = {"land", "selector", "sweep", "load_design"}
    assert {a for a in actions if getattr(can, a)} == allowed
    assert can.setpoint and can.synthesise


def test_events_that_matter_raise_a_notification():
    fault = EventMsg(kind="fault", time_s=1, wall_time=0, message="crash limit crossed")
    assert notification_for(fault) == ("Fault: tip retracted", "crash limit crossed", "red")
    assert notification_for(EventMsg(kind="protocol_phase", time_s=1, wall_time=0, message="phase x")) is None
