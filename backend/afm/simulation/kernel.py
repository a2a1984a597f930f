"""The per-sample hybrid loop, compiled with numba (no GIL, no allocation).

One call advances the simulated AFM by up to ``n`` samples. Per sample:

0. injected faults (``flt``, the ``faults`` of the simulation settings) that
   hold for this sample: sensor readings replaced, a particle under the tip,
   the amplifier clamped, the actuator's gain changed;
1. measure: true displacement -> true delay (fractional ring buffer) ->
   sensor noise -> encoder quantisation; gap -> Delta-f table -> the PLL
   loop (:mod:`afm.simulation.pll`, a linear state-space model) with noise
   and drift -> VCO span clip; then the *sensor supervision*: a reading that
   is not a number, or that stays exactly constant while it should change
   (:data:`SFP` documents the rules), is a sensor fault; then the *crash
   guard's* bookkeeping (:mod:`afm.simulation.guard`, parameters ``gfp``):
   the true Delta-f estimated behind the PLL by a steady-state Kalman filter,
   the deepest position explored since the gap last changed, and whether the
   probe feels the sample;
2. safety rules (crash limit, global abort, the guard's estimated true
   Delta-f, travel limit, repulsion under force control and, once the probe
   has felt the sample, in every phase, an amplifier that does not give what
   is asked, the amplifier held at its upper limit, a runaway state): a trip
   retracts *in the same sample*
   (controller 2 online, reference 0); a non-finite state stops the call
   before the sample is recorded (the simulation diverged); a sensor fault
   starts the *open-loop withdraw*: both controllers are frozen (their input
   is not valid) and the voltage falls to the lower limit at the bounded slew
   rate ``SFP[SF_SLEW]``, whatever the readings say, until every reading has
   been valid again for ``SFP[SF_REARM_S]``; then the call stops (status
   ``SENSOR_OK``) so that the supervisor re-arms the loop;
3. protocol exit conditions (with hold times): the first that holds stops
   the call before the sample is actuated, so the supervisor's switch acts
   on this very sample;
4. reference (protocol generator, or the force PID when the selector is on
   force control, paper Fig. 20a), held back by the crash guard beyond the
   explored range (the approach speed bound and the freeze), both
   controllers' outputs, saturation;
5. state updates: online controller in observer form with the applied
   voltage, offline controller with its compensator, plant (hysteresis or
   linear gain, exact ZOH), coarse stage, drifts; record.

Scalars live in two state vectors (``fs`` float, ``ist`` int) indexed by the
constants below, so that the Python side can read and set them by name. The
recorded and displayed readings (``Y_HELD``, ``DF_HELD``) are the last valid
ones: a sample whose reading is invalid carries ``F_SENSOR`` instead of a NaN
that every consumer (CSV, JSON, the sweep analysis) would have to survive.
"""

from __future__ import annotations

import numba
import numpy as np

# compiled functions of other modules, inlined into the loop. Every compiled function the loop calls is inlined
# (inline="always"): a call counts a reference to each array passed in, two atomic operations, and with them a
# quarter of a sample's time went (perf, 2026-12-24); an inlined body whose branches outlive the array still
# counts, so reference() takes scalars. numba's cache (cache=True) checks only this file's time stamp, so after
# editing one of them delete backend/afm/simulation/__pycache__/kernel.*.nb* (a fresh clone has no cache;
# numba/numba#8396 would extend the check)
from afm.simulation.hysteresis import hysteresis_output
from afm.simulation.probe import table_lookup
from afm_shared.schemas.loop import (
    CONTROLLER_CODES,
    FLAG_CONTACT,
    FLAG_CRASH,
    FLAG_GUARD_LIMITED,
    FLAG_RECORDING,
    FLAG_RETRACTING,
    FLAG_SATURATED,
    FLAG_SENSOR_FAULT,
)

# --- float state ``fs`` ---------------------------------------------------
T, Z_TRUE, Y, DF_TRUE, DF, PLL, DF_DRIFT, U, U_CMD, REF = range(10)
COARSE, COARSE_TARGET, GAP_DRIFT, PID_I, MEMORY, SETPOINT, GAP, PHASE_T0 = range(10, 18)
U1, U2, JUMP, GAIN, PID_E, DF_OFFSET, AGING, DF_AVG = range(18, 26)
# sensor supervision and safety bookkeeping (times in s; -1: not running)
Y_HELD, DF_HELD, GAP_MIN, U_AT_Y_CHANGE, Y_STILL_T0, DF_STILL_T0, VALID_T0, SAT_T0, SAT_DIR, AMP_T0 = range(26, 36)
#: envelope of the applied voltage's change per sample (V), decaying with U_ACTIVITY_TAU_S
U_ACTIVITY = 36
# crash guard (afm.simulation.guard): the estimated true Delta-f, the deepest position explored since the gap
# last changed (-inf: nothing explored), when the estimate first reached the detection level / last rose above
# half of it (s; -1: not running)
DF_EST, Z_EXPLORED, ENGAGE_T0, RELEASE_T0 = range(37, 41)
#: the position reading low-passed over the guard's time constant (m): what "explored" is measured on
Y_FILT = 41
#: when the estimate first reached the freeze level (s; -1: not there)
FREEZE_T0 = 42
#: the deepest position at which the estimate reached the freeze level since the probe last felt nothing (m;
#: +inf: none): the tip is not driven deeper than that again until it has been back in free space
Z_FROZEN = 43
#: when Delta-f was last zeroed (s): the drift since then is bounded by the probe's drift rate
T_ZERO = 44
#: the shallowest position at which the probe has felt the sample (m, fine-stage coordinates, moved with every coarse
#: step; +inf: never): a coarse step toward the sample may not bring it within the detection distance
Z_FELT = 45
#: the deepest estimate less its drift allowance since the start or the last reset (Hz; +inf: none): how close a
#: run came to the guard's trip level, which rises with the same allowance (the false-trip statistics of a landing)
DF_EST_MIN = 46
N_FS = 47
#: time constant of Y_FILT (s): the encoder's 5 nm steps and 1 nm noise averaged, the stage's motion kept
Y_FILT_TAU_S = 1e-3
#: memory of that envelope (s): the measurement delay and the rise of the fundamental, with margin
U_ACTIVITY_TAU_S = 2e-3
#: time constant of the slow average of Delta-f that zeroing uses (s)
DF_AVG_TAU_S = 0.1
# --- int state ``ist`` ----------------------------------------------------
K, ONLINE, FORCE, MEASURED, RING_I, EXIT_I, FLAGS, RETRACT, PHASE, COARSE_REFUSED = range(10)
# SENSOR: sensors in fault (bits SENSOR_Z, SENSOR_DF); CAUSE: CAUSE_* bits since the fault began;
# CHANGED: sensors whose reading changed since then; REARM: 1 re-arm due, 2 signalled; TRIP: TRIP_* of the last trip
SENSOR, CAUSE, CHANGED, REARM, TRIP = range(10, 15)
# ENGAGED: the probe feels the sample (crash guard's final approach speed); LIMITED: the guard held the reference back
# CLIPPED: consecutive samples the estimator took for outliers (a step no true Delta-f makes: re-synced)
ENGAGED, LIMITED, CLIPPED = range(15, 18)
N_IS = 18
#: a true displacement beyond this (m) is no actuator's: the simulation has diverged (1e6 x the fine travel)
DIVERGED_Z_M = 1.0
# --- status codes ---------------------------------------------------------
RAN, EXITED, CRASHED, DIVERGED, SENSOR_FAULT, SENSOR_OK = 0, 1, 2, 3, 4, 5
#: the controller column's codes (afm_shared.schemas.loop.CONTROLLER_CODES): c1, c2, force control
CTRL_C1, CTRL_C2, CTRL_FORCE = (
    float(CONTROLLER_CODES["c1"]), float(CONTROLLER_CODES["c2"]), float(CONTROLLER_CODES["force"]),
)  # fmt: skip
# --- flags (bit mask): afm_shared.schemas.loop defines them for the loop and every client -----------
F_SAT, F_CRASH, F_CONTACT, F_RETRACT, F_RECORD, F_SENSOR, F_LIMITED = (
    FLAG_SATURATED, FLAG_CRASH, FLAG_CONTACT, FLAG_RETRACTING, FLAG_RECORDING, FLAG_SENSOR_FAULT, FLAG_GUARD_LIMITED,
)  # fmt: skip
# --- sensors, causes of a sensor fault, reasons of a trip --------------------
SENSOR_Z, SENSOR_DF = 1, 2
CAUSE_Z_NAN, CAUSE_Z_STUCK, CAUSE_DF_NAN, CAUSE_DF_STUCK, CAUSE_Z_JUMP = 1, 2, 4, 8, 16
TRIP_TRAVEL, TRIP_CRASH, TRIP_ABORT, TRIP_SATURATION, TRIP_AMPLIFIER, TRIP_REPULSION, TRIP_GUARD = 1, 2, 3, 4, 5, 6, 7
# --- injected faults: rows [kind, first sample, end sample (excluded), magnitude] of ``flt`` ---
FK_Z_NAN, FK_Z_STUCK, FK_Z_SPIKE, FK_DF_NAN, FK_DF_STUCK, FK_DF_SPIKE, FK_DUST, FK_AMP_CLAMP, FK_GAIN = range(9)
# --- sensor supervision parameters ``sfp`` (see afm.simulation.engine.SensorSupervision) ---
SF_SLEW, SF_DV_STUCK, SF_Z_STUCK_S, SF_DF_STUCK_S, SF_REARM_S, SF_SAT_S, SF_DF_NOISY = range(7)
SF_Z_JUMP_M, SF_AMP_TOL_V, SF_AMP_S, SF_REPULSION_HZ, SF_Z_JUMP_CALM_V = range(7, 12)
N_SFP = 12
# --- crash guard parameters ``gfp`` (see afm.simulation.guard.CrashGuard) ---
G_ON, G_GUARD_HZ, G_DETECT_HZ, G_V_EXPLORE_C1, G_V_EXPLORE_C2, G_V_FINAL, G_LEAD_C1, G_LEAD_C2 = range(8)
G_ENGAGE_S, G_RELEASE_S, G_DECAY, G_REPULSION_HZ, G_EST_I, G_EXPLORED_MARGIN_M = range(8, 14)
G_FREEZE_HZ, G_FREEZE_S, G_THRESHOLD_HZ, G_LEAD_MIN_M, G_DRIFT_HZ_PER_S, G_INNOV_MAX_HZ, G_RESYNC_N = range(14, 21)
N_GFP = 21
# --- what the probe feels (``ist[ENGAGED]``): nothing, the sample (final approach speed), the freeze level
#     (no deeper than where the tip is) ---
GS_FREE, GS_FEELS, GS_FROZEN = 0, 1, 2
# --- reference generator kinds ``refp[0]`` ---------------------------------
R_HOLD, R_RAMP, R_SINE, R_GROWING_SINE = 0, 1, 2, 3
# --- exit-condition signals -----------------------------------------------
#: ``S_DF_DRIFT_BOUND``: the measured Delta-f less the most its drift can have moved it toward positive values since
#: the last zero (the probe's drift rate x the time since): the deepest the Delta-f can be, read without the drift
S_Z, S_DF, S_T_PHASE, S_T, S_U, S_REF, S_COARSE, S_TRACK_ERR, S_DF_DRIFT_BOUND = range(9)
# --- recorded columns -------------------------------------------------------
C_T, C_REF, C_Z, C_DF, C_U, C_CTRL, C_FLAGS, C_ZTRUE, C_GAP, C_PHASE, C_COARSE = range(11)
N_COLS = 11


@numba.njit(cache=True, nogil=True, inline="always")
def controller_output(j, xc, Cc, Dcy, Dcr, order, y, r):  # pragma: no cover - compiled
    u = Dcy[j] * y + Dcr[j] * r
    for i in range(order[j]):
        u += Cc[j, i] * xc[j, i]
    return u


@numba.njit(cache=True, nogil=True, inline="always")
def switch_online(new, fs, ist, xc, Cc, Dcy, Dcr, ky, ki, order):  # pragma: no cover - compiled
    """Bumpless switch to controller ``new`` (0 or 1); returns the voltage jump.

    The outgoing controller becomes offline and its compensator starts with
    ``Uc = 0`` (its integrator is set to ``-ky U / ki``), so nothing jumps.
    """
    old = ist[ONLINE]
    if new == old:
        return 0.0
    y, r = fs[Y], fs[REF]
    u_old = controller_output(old, xc, Cc, Dcy, Dcr, order, y, r)
    u_new = controller_output(new, xc, Cc, Dcy, Dcr, order, y, r)
    n_old = order[old]
    if ki[old] != 0.0:
        xc[old, n_old] = -ky[old] * u_old / ki[old]
    ist[ONLINE] = new
    jump = abs(u_new - u_old)
    fs[JUMP] = jump
    return jump


@numba.njit(cache=True, nogil=True, inline="always")
def reference(kind, p1, p2, p3, p4, tau):  # pragma: no cover - compiled
    """The reference generator ``refp[0]`` with its parameters ``refp[1:5]`` at ``tau`` s into the phase.

    Scalars, not the array: the array would be reference-counted at every sample even inlined (see the
    imports).
    """
    if kind == R_HOLD:
        return p1
    if kind == R_RAMP:  # start, rate, end
        v = p1 + p2 * tau
        if (p2 >= 0 and v > p3) or (p2 < 0 and v < p3):
            v = p3
        return v
    if kind == R_SINE:  # center, amplitude, omega, phase
        return p1 + p2 * np.sin(p3 * tau + p4)
    # growing sine: center, omega, amplitude rate, max amplitude
    a = p3 * tau
    if a > p4:
        a = p4
    return p1 + a * np.sin(p2 * tau)


@numba.njit(cache=True, nogil=True)
def run(
    n,
    fs,
    ist,
    noise,
    Phi,
    Gam,
    Cz,
    Cm,
    x,
    ring,
    delay_samples,
    thr,
    wts,
    hout,
    use_hyst,
    Phi_on,
    Gam_on,
    Phi_off,
    Gam_off,
    Cc,
    Dcy,
    Dcr,
    ky,
    ki,
    order,
    integ,
    xc,
    pid,
    tbl_d0,
    tbl_step,
    tbl,
    probe_on,
    pll_phi,
    pll_gam,
    pll_c,
    xp,
    df_clip,
    contact_hz,
    quant,
    umin,
    umax,
    sat_on,
    gap0,
    drift,
    coarse_speed,
    refp,
    exc,
    ex_sig,
    ex_op,
    ex_val,
    ex_hold,
    ex_since,
    n_ex,
    crash_df,
    abort_df,
    z_max,
    dt,
    rec,
    dec,
    flt,
    n_flt,
    sfp,
    gfp,
    est_A,
    est_K,
    est_H,
    est_s,
    est_unit,
):  # pragma: no cover - compiled
    """Advance up to ``n`` samples; return (status, samples done, rows recorded)."""
    n_plant = x.size
    L = ring.size
    xnew = np.empty(n_plant)
    nmax = xc.shape[1]
    xcn = np.empty(nmax)
    n_pll = xp.size
    xpn = np.empty(n_pll)
    n_est = est_s.size
    est_e = np.empty(n_est)
    est_i = int(gfp[G_EST_I])
    guard_on = probe_on and gfp[G_ON] > 0.0
    u_act_decay = np.exp(-dt / U_ACTIVITY_TAU_S)
    y_filt_a = dt / Y_FILT_TAU_S
    rows = 0
    done = 0
    rec_phase = ist[K] % dec  # a row is recorded at every sample k with k % dec == 0 (counted, not divided)
    for s in range(n):
        k = ist[K]
        t = k * dt
        fs[T] = t
        flags = 0
        if (k & 63) == 0:  # slow, bounded drifts (amplitude, angular frequency): gap, Delta-f, gain
            fs[GAP_DRIFT] = drift[0] * np.sin(drift[1] * t)
            fs[DF_DRIFT] = drift[2] * np.sin(drift[3] * t)
            fs[AGING] = 1.0 + drift[4] * np.sin(drift[5] * t)
        # 0. injected faults holding for this sample (none in normal operation: the loop is skipped)
        z_nan = False
        z_stuck = False
        df_nan = False
        df_stuck = False
        z_add = 0.0
        df_add = 0.0
        dust = 0.0
        u_clamp = np.inf
        gain_f = 1.0
        for i in range(n_flt):
            if flt[i, 1] <= k < flt[i, 2]:
                kind = int(flt[i, 0])
                m = flt[i, 3]
                if kind == FK_Z_NAN:
                    z_nan = True
                elif kind == FK_Z_STUCK:
                    z_stuck = True
                elif kind == FK_Z_SPIKE:
                    z_add += m
                elif kind == FK_DF_NAN:
                    df_nan = True
                elif kind == FK_DF_STUCK:
                    df_stuck = True
                elif kind == FK_DF_SPIKE:
                    df_add += m
                elif kind == FK_DUST:
                    dust += m
                elif kind == FK_AMP_CLAMP:
                    u_clamp = min(u_clamp, m)
                else:
                    gain_f *= m
        # 1. measure (once per sample, even if an exit interrupts it)
        if ist[MEASURED] == 0:
            z = 0.0
            for i in range(n_plant):
                z += Cz[i] * x[i]
            fs[Z_TRUE] = z
            if delay_samples > 0.0:
                ring[ist[RING_I]] = z
                back = delay_samples
                i0 = int(back)
                f = back - i0
                # ring indices wrapped by a comparison, not a modulo (an integer division: tens of cycles);
                # the ring is longer than the delay, so one wrap is enough
                ia = ist[RING_I] - i0
                if ia < 0:
                    ia += L
                ib = ia - 1 if ia > 0 else L - 1
                a = ring[ia]
                b = ring[ib]
                zm = a + f * (b - a)
                ist[RING_I] = ist[RING_I] + 1 if ist[RING_I] + 1 < L else 0
            else:
                zm = 0.0
                for i in range(n_plant):
                    zm += Cm[i] * x[i]
            zm += noise[s, 0]
            if quant > 0.0:
                zm = quant * np.floor(zm / quant + 0.5)
            y_prev = fs[Y]
            if z_stuck:
                zm = y_prev  # the sensor keeps giving its last reading
            if z_nan:
                zm = np.nan
            zm += z_add
            fs[Y] = zm
            gap = gap0 - fs[COARSE] - z - fs[GAP_DRIFT] - dust
            fs[GAP] = gap
            if gap < fs[GAP_MIN]:
                fs[GAP_MIN] = gap
            df_prev = fs[DF]
            if probe_on:
                # the probe's own lookup: the table, and its 1/d far field beyond it (a coarse approach from far)
                dft = table_lookup(tbl_d0, tbl_step, tbl, gap)
                fs[DF_TRUE] = dft
                # the PLL (afm.simulation.pll): phase detector, PI loop filter, VCO, output filter; linear model
                u_pll = dft + noise[s, 1]
                for i in range(n_pll):
                    acc = pll_gam[i] * u_pll
                    for m in range(n_pll):
                        acc += pll_phi[i, m] * xp[m]
                    xpn[i] = acc
                out_pll = 0.0
                for i in range(n_pll):
                    xp[i] = xpn[i]
                    out_pll += pll_c[i] * xpn[i]
                fs[PLL] = out_pll
                df = fs[PLL] + fs[DF_DRIFT] - fs[DF_OFFSET] + df_add
                if df > df_clip:
                    df = df_clip
                elif df < -df_clip:
                    df = -df_clip
                if df_stuck:
                    df = df_prev
                if df_nan:
                    df = np.nan
                fs[DF] = df
                if np.isfinite(df):
                    fs[DF_AVG] += (dt / DF_AVG_TAU_S) * (df - fs[DF_AVG])
                    if guard_on:
                        # crash guard, rule 1: the true Delta-f estimated behind the PLL's known dynamics (Kalman)
                        innov = df
                        for i in range(n_est):
                            innov -= est_H[i] * est_s[i]
                        # no true frequency shift moves the PLL's output that far in one sample: a glitch of the
                        # reading, which the estimator (it inverts the lag) would otherwise multiply
                        if abs(innov) > gfp[G_INNOV_MAX_HZ]:
                            ist[CLIPPED] += 1
                            innov = 0.0  # an outlier: the prediction stands
                        else:
                            ist[CLIPPED] = 0
                        if ist[CLIPPED] >= gfp[G_RESYNC_N]:
                            # not a glitch but a lasting step (a re-locked PLL, a changed offset): start again at lock
                            # on the present reading; what the PLL's lag hides of it is not known
                            for i in range(n_est):
                                est_s[i] = df * est_unit[i]
                            innov = 0.0
                            ist[CLIPPED] = 0
                        for i in range(n_est):
                            est_e[i] = est_s[i] + est_K[i] * innov
                        fs[DF_EST] = est_e[est_i]
                        e_net = fs[DF_EST] - gfp[G_DRIFT_HZ_PER_S] * (t - fs[T_ZERO])
                        if e_net < fs[DF_EST_MIN]:
                            fs[DF_EST_MIN] = e_net
                        for i in range(n_est):
                            acc = 0.0
                            for m in range(n_est):
                                acc += est_A[i, m] * est_e[m]
                            est_s[i] = acc
            # 1b. sensor supervision: what the loop measures must be a number, and must move when it should.
            # Not once the simulated state itself has run away (step 2 reports that): a reading derived from
            # an absurd state is the simulation's failure, not a sensor's.
            bad = 0
            cause = 0
            if not abs(z) < DIVERGED_Z_M:
                pass
            elif not np.isfinite(zm):
                bad |= SENSOR_Z
                cause |= CAUSE_Z_NAN
            elif abs(zm - y_prev) > sfp[SF_Z_JUMP_M] and ist[RETRACT] == 0 and fs[U_ACTIVITY] < sfp[SF_Z_JUMP_CALM_V]:
                # farther in one sample than the stage moves under control while the drive has been calm: a glitch
                # the controllers must never see (after voltage steps, e.g. a diverging loop, the stage may move so)
                bad |= SENSOR_Z
                cause |= CAUSE_Z_JUMP
            elif zm != y_prev:
                fs[Y_HELD] = zm
                fs[U_AT_Y_CHANGE] = fs[U]
                fs[Y_STILL_T0] = -1.0
                ist[CHANGED] |= SENSOR_Z
            elif abs(fs[U] - fs[U_AT_Y_CHANGE]) > sfp[SF_DV_STUCK]:
                # the drive moved the stage by several encoder steps on any model, the reading did not follow
                if fs[Y_STILL_T0] < 0.0:
                    fs[Y_STILL_T0] = t
                if t - fs[Y_STILL_T0] >= sfp[SF_Z_STUCK_S] - 0.5 * dt:
                    bad |= SENSOR_Z
                    cause |= CAUSE_Z_STUCK
            if probe_on and abs(z) < DIVERGED_Z_M:
                df = fs[DF]
                if not np.isfinite(df):
                    bad |= SENSOR_DF
                    cause |= CAUSE_DF_NAN
                else:
                    fs[DF_HELD] = df
                    if df != df_prev:
                        fs[DF_STILL_T0] = -1.0
                        ist[CHANGED] |= SENSOR_DF
                    elif sfp[SF_DF_NOISY] > 0.0 and abs(df) < df_clip:
                        # a PLL output with noise never repeats itself exactly; at the span it is saturated, not stuck
                        if fs[DF_STILL_T0] < 0.0:
                            fs[DF_STILL_T0] = t - dt
                        if t - fs[DF_STILL_T0] >= sfp[SF_DF_STUCK_S] - 0.5 * dt:
                            bad |= SENSOR_DF
                            cause |= CAUSE_DF_STUCK
            if bad != 0:
                if bad & ~ist[SENSOR]:  # a new sensor in fault: withdraw (again) and report
                    ist[CHANGED] &= ~bad
                    ist[RETRACT] = 1
                    ist[FORCE] = 0
                    ist[SENSOR] |= bad
                    ist[CAUSE] |= cause
                    ist[MEASURED] = 2  # remembered until the sample is recorded: report after it
                    fs[Z_EXPLORED] = 0.0  # readings not valid: what was explored is not known any more
                else:
                    ist[CAUSE] |= cause
                fs[VALID_T0] = -1.0
                ist[REARM] = 0  # not valid (any more): a re-arm waits for the next valid stretch
            elif ist[SENSOR] != 0 and ist[REARM] == 0:
                # valid again: every reading a number, each stuck one seen moving, the withdraw complete
                stuck = 0
                if ist[CAUSE] & CAUSE_Z_STUCK:
                    stuck |= SENSOR_Z
                if ist[CAUSE] & CAUSE_DF_STUCK:
                    stuck |= SENSOR_DF
                if (ist[CHANGED] & stuck) == stuck and fs[U] <= umin:
                    if fs[VALID_T0] < 0.0:
                        fs[VALID_T0] = t
                    if t - fs[VALID_T0] >= sfp[SF_REARM_S] - 0.5 * dt:
                        ist[REARM] = 1
                else:
                    fs[VALID_T0] = -1.0
            if guard_on:
                # what the tip has explored (rule 2) and whether the probe feels the sample (rules 2, 3)
                if bad == 0 and np.isfinite(zm):
                    fs[Y_FILT] += y_filt_a * (zm - fs[Y_FILT])
                    if df <= 2.0 * gfp[G_DETECT_HZ] and fs[Y_FILT] < fs[Z_FELT]:
                        # the sample felt for sure (the measured Delta-f, 7 noise sigmas beyond the far tail)
                        fs[Z_FELT] = fs[Y_FILT]
                    if ist[RETRACT] == 0 and ist[SENSOR] == 0 and ist[ENGAGED] != GS_FROZEN:
                        seen = fs[Y_FILT] - gfp[G_EXPLORED_MARGIN_M]
                        if seen > fs[Z_FROZEN]:
                            seen = fs[Z_FROZEN]
                        if seen > fs[Z_EXPLORED]:
                            fs[Z_EXPLORED] = seen
                fs[Z_EXPLORED] -= gfp[G_DECAY] * dt
                fs[Z_FROZEN] -= gfp[G_DECAY] * dt
                e_df = fs[DF_EST]
                st = ist[ENGAGED]
                # the measurement may have drifted toward positive values since it was zeroed (the true Delta-f is
                # then more negative than read): the freeze level moves up by the bound on that drift
                allowance = gfp[G_DRIFT_HZ_PER_S] * (t - fs[T_ZERO])
                freeze_lvl = gfp[G_FREEZE_HZ] + allowance
                if freeze_lvl > gfp[G_DETECT_HZ]:
                    freeze_lvl = gfp[G_DETECT_HZ]
                if st != GS_FROZEN and e_df <= freeze_lvl:
                    if fs[FREEZE_T0] < 0.0:
                        fs[FREEZE_T0] = t
                    if t - fs[FREEZE_T0] >= gfp[G_FREEZE_S] - 0.5 * dt:
                        # deeper than a landing goes: nothing beyond the tip's present position may be explored
                        ist[ENGAGED] = GS_FROZEN
                        if fs[Y_FILT] < fs[Z_FROZEN]:
                            fs[Z_FROZEN] = fs[Y_FILT]
                        fs[Z_EXPLORED] = fs[Z_FROZEN]
                        fs[RELEASE_T0] = -1.0
                elif e_df > freeze_lvl:
                    fs[FREEZE_T0] = -1.0
                if st == GS_FREE:
                    if e_df <= gfp[G_DETECT_HZ]:
                        if fs[ENGAGE_T0] < 0.0:
                            fs[ENGAGE_T0] = t
                        if t - fs[ENGAGE_T0] >= gfp[G_ENGAGE_S] - 0.5 * dt:
                            ist[ENGAGED] = GS_FEELS
                            fs[RELEASE_T0] = -1.0
                    else:
                        fs[ENGAGE_T0] = -1.0
                elif st == GS_FROZEN:
                    if fs[Z_EXPLORED] > fs[Y_FILT]:
                        fs[Z_EXPLORED] = fs[Y_FILT]  # the sample may come closer (drift): never deeper than now
                    if e_df > gfp[G_THRESHOLD_HZ]:
                        if fs[RELEASE_T0] < 0.0:
                            fs[RELEASE_T0] = t
                        if t - fs[RELEASE_T0] >= gfp[G_RELEASE_S] - 0.5 * dt:
                            ist[ENGAGED] = GS_FEELS
                            fs[RELEASE_T0] = -1.0
                    else:
                        fs[RELEASE_T0] = -1.0
                elif e_df > 0.5 * gfp[G_DETECT_HZ]:
                    if fs[RELEASE_T0] < 0.0:
                        fs[RELEASE_T0] = t
                    if t - fs[RELEASE_T0] >= gfp[G_RELEASE_S] - 0.5 * dt:
                        ist[ENGAGED] = GS_FREE
                        fs[ENGAGE_T0] = -1.0
                        fs[RELEASE_T0] = -1.0
                        fs[Z_FROZEN] = np.inf
                else:
                    fs[RELEASE_T0] = -1.0
            if ist[MEASURED] == 0:
                ist[MEASURED] = 1
        y = fs[Y]
        df = fs[DF]
        withdrawing = ist[SENSOR] != 0
        # 2. safety rules. A runaway state: the true position, or either controller's output (an unstable
        # controller's state blows up even while the amplifier clips its voltage): the simulation diverged.
        # A non-finite *reading* is not that: it is a sensor fault, handled by the withdraw.
        if not (abs(fs[Z_TRUE]) < DIVERGED_Z_M and np.isfinite(fs[U]) and np.isfinite(fs[U1]) and np.isfinite(fs[U2])):
            return DIVERGED, done, rows
        if ist[REARM] == 1:
            ist[REARM] = 2
            return SENSOR_OK, done, rows  # before this sample is actuated: the re-armed loop takes it
        crashed = False
        if not withdrawing and ist[RETRACT] == 0:
            # the travel limit holds whether or not the probe is simulated; the Delta-f rules need the probe
            trip = 0
            if y > z_max + 5e-8:
                trip = TRIP_TRAVEL
            elif probe_on and abs(df) >= abort_df:
                trip = TRIP_ABORT
            elif probe_on and df <= crash_df:
                trip = TRIP_CRASH
            elif probe_on and ist[FORCE] == 1 and df >= sfp[SF_REPULSION_HZ]:
                trip = TRIP_REPULSION
            elif guard_on and fs[DF_EST] <= gfp[G_GUARD_HZ] + min(
                gfp[G_DRIFT_HZ_PER_S] * (t - fs[T_ZERO]), gfp[G_FREEZE_HZ] - gfp[G_GUARD_HZ]
            ):
                trip = TRIP_GUARD  # with the drift allowance, up to the freeze level at most
            elif guard_on and ist[ENGAGED] == 1 and fs[DF_EST] >= gfp[G_REPULSION_HZ]:
                trip = TRIP_REPULSION
            elif fs[AMP_T0] >= 0.0 and t - fs[AMP_T0] >= sfp[SF_AMP_S] - 0.5 * dt:
                trip = TRIP_AMPLIFIER
            elif fs[SAT_T0] >= 0.0 and t - fs[SAT_T0] >= sfp[SF_SAT_S] - 0.5 * dt:
                trip = TRIP_SATURATION
            if trip != 0:
                crashed = True
                ist[TRIP] = trip
                ist[FORCE] = 0
                switch_online(1, fs, ist, xc, Cc, Dcy, Dcr, ky, ki, order)
                refp[0] = R_HOLD
                refp[1] = 0.0
                fs[PHASE_T0] = t
                ist[RETRACT] = 1
                fs[SAT_T0] = -1.0
                fs[AMP_T0] = -1.0
                fs[Z_EXPLORED] = 0.0  # nothing the tip went through on the way is trusted any more
                flags |= F_CRASH
        # 3. protocol exits (not while withdrawing: the readings they test are not valid)
        if not crashed and not withdrawing:
            tau = t - fs[PHASE_T0]
            for e in range(n_ex):
                sig = ex_sig[e]
                if sig == S_Z:
                    v = y
                elif sig == S_DF:
                    v = df
                elif sig == S_T_PHASE:
                    v = tau
                elif sig == S_T:
                    v = t
                elif sig == S_U:
                    v = fs[U]
                elif sig == S_REF:
                    v = fs[REF]
                elif sig == S_COARSE:
                    v = fs[COARSE]
                elif sig == S_DF_DRIFT_BOUND:
                    v = df - gfp[G_DRIFT_HZ_PER_S] * (t - fs[T_ZERO])
                else:
                    v = abs(y - fs[REF])
                holds = v <= ex_val[e] if ex_op[e] == 0 else v >= ex_val[e]
                if holds:
                    if ex_since[e] < 0.0:
                        ex_since[e] = t
                    if t - ex_since[e] >= ex_hold[e] - 0.5 * dt:
                        ist[EXIT_I] = e
                        return EXITED, done, rows
                else:
                    ex_since[e] = -1.0
        on = ist[ONLINE]
        if withdrawing:
            # 4'. open-loop withdraw: the voltage towards the lower limit at the bounded slew rate
            r = fs[REF]
            du = sfp[SF_SLEW] * dt
            u = fs[U]
            if u > umin + du:
                u -= du
            elif u < umin - du:
                u += du
            else:
                u = umin
            if u > u_clamp:
                u = u_clamp
            fs[U_CMD] = u
            fs[U_ACTIVITY] = max(abs(u - fs[U]), fs[U_ACTIVITY] * u_act_decay)
            fs[U] = u
            fs[SAT_T0] = -1.0
            fs[AMP_T0] = -1.0
            fs[SAT_DIR] = 0.0
            flags |= F_SENSOR
        else:
            # 4. reference and control
            tau = t - fs[PHASE_T0]
            r = reference(int(refp[0]), refp[1], refp[2], refp[3], refp[4], tau)
            if ist[FORCE] == 1:
                e_f = fs[SETPOINT] - df
                fs[PID_E] = e_f
                # conditional integration: the PID's integrator does not wind up while the position loop
                # cannot follow (amplifier at a limit, or the reference at an end of the travel)
                push = pid[1] * e_f * dt
                r_f = fs[MEMORY] + pid[0] * e_f + fs[PID_I]
                if not (
                    (push > 0.0 and (fs[SAT_DIR] > 0.0 or r_f >= z_max or ist[LIMITED] == 1))
                    or (push < 0.0 and (fs[SAT_DIR] < 0.0 or r_f <= 0.0))
                ):
                    fs[PID_I] += push
                r = fs[MEMORY] + pid[0] * e_f + fs[PID_I]
            if r < 0.0:
                r = 0.0
            elif r > z_max:
                r = z_max
            ist[LIMITED] = 0
            if guard_on and ist[RETRACT] == 0:
                # crash guard, rule 2: beyond the explored range the reference leads the tip toward the sample
                # by at most the allowed speed times the online loop's time constant, and advances at that speed
                lim = fs[Z_EXPLORED]
                if r > lim:
                    if ist[ENGAGED] == GS_FROZEN:
                        v = 0.0
                    elif ist[ENGAGED] == GS_FEELS:
                        v = gfp[G_V_FINAL]
                    else:
                        v = gfp[G_V_EXPLORE_C1] if on == 0 else gfp[G_V_EXPLORE_C2]
                    lead = v * (gfp[G_LEAD_C1] if on == 0 else gfp[G_LEAD_C2])
                    if lead < gfp[G_LEAD_MIN_M] and v > 0.0:
                        lead = gfp[G_LEAD_MIN_M]  # a lead below the encoder's resolution would stall the tip
                    base = fs[Y_FILT] if fs[Y_FILT] > lim and v > 0.0 else lim
                    r_max = base + lead
                    r_prev = fs[REF]
                    if r_prev > lim and r_prev + v * dt < r_max:
                        r_max = r_prev + v * dt
                    if r_max < lim:
                        r_max = lim
                    if r > r_max:
                        r = r_max
                        ist[LIMITED] = 1
                        flags |= F_LIMITED
                if r > fs[Z_FROZEN]:
                    # never deeper than where the estimate reached the freeze level (until back in free space)
                    r = fs[Z_FROZEN]
                    ist[LIMITED] = 1
                    flags |= F_LIMITED
            fs[REF] = r
            u1 = controller_output(0, xc, Cc, Dcy, Dcr, order, y, r)
            u2 = controller_output(1, xc, Cc, Dcy, Dcr, order, y, r)
            fs[U1] = u1
            fs[U2] = u2
            u_cmd = u1 if on == 0 else u2
            if exc.size > 0 and ist[RETRACT] == 0:  # an identification's excitation, on top of the controller's
                u_cmd += exc[k % exc.size]
            fs[U_CMD] = u_cmd
            u = u_cmd
            if sat_on:
                if u < umin:
                    u = umin
                elif u > umax:
                    u = umax
            u_rated = u
            if u > u_clamp:  # the amplifier cannot give what it is rated for (a fault); its monitor output shows it
                u = u_clamp
            if u != u_cmd:
                flags |= F_SAT
            # an amplifier that does not give what it should: a trip before it recovers with a step
            if abs(u - u_rated) > sfp[SF_AMP_TOL_V] and ist[RETRACT] == 0:
                if fs[AMP_T0] < 0.0:
                    fs[AMP_T0] = t
            else:
                fs[AMP_T0] = -1.0
            fs[SAT_DIR] = 1.0 if u < u_cmd else (-1.0 if u > u_cmd else 0.0)
            if u < u_cmd and ist[RETRACT] == 0:  # held below what the loop asks: the stage cannot follow
                if fs[SAT_T0] < 0.0:
                    fs[SAT_T0] = t
            else:
                fs[SAT_T0] = -1.0
            fs[U_ACTIVITY] = max(abs(u - fs[U]), fs[U_ACTIVITY] * u_act_decay)
            fs[U] = u
            if not (np.isfinite(u1) and np.isfinite(u2) and np.isfinite(u)):
                return DIVERGED, done, rows  # before anything non-finite is applied or recorded
            # 5. state updates: controllers
            for j in range(2):
                nj = order[j]
                if j == on:
                    for i in range(nj):
                        acc = Gam_on[j, i, 0] * y + Gam_on[j, i, 1] * r + Gam_on[j, i, 2] * u
                        for m in range(nj):
                            acc += Phi_on[j, i, m] * xc[j, m]
                        xcn[i] = acc
                    ii = integ[j]
                    # conditional integration: no integrator wind-up while saturated
                    if ii >= 0 and u != u_cmd and (u_cmd - u) * (r - y) * Cc[j, ii] > 0.0:
                        xcn[ii] = xc[j, ii]
                    for i in range(nj):
                        xc[j, i] = xcn[i]
                else:
                    for i in range(nj + 1):
                        acc = Gam_off[j, i, 0] * y + Gam_off[j, i, 1] * r + Gam_off[j, i, 2] * u
                        for m in range(nj + 1):
                            acc += Phi_off[j, i, m] * xc[j, m]
                        xcn[i] = acc
                    for i in range(nj + 1):
                        xc[j, i] = xcn[i]
        # plant: static drive (hysteresis or linear gain), aging, exact ZOH
        if use_hyst:
            zd = hysteresis_output(u, thr, wts, hout)
        else:
            zd = fs[GAIN] * u
        zd *= fs[AGING] * gain_f
        for i in range(n_plant):
            acc = Gam[i] * zd
            for m in range(n_plant):
                acc += Phi[i, m] * x[m]
            xnew[i] = acc
        for i in range(n_plant):
            x[i] = xnew[i]
        # coarse stage: moves towards its target, only while the fine stage is retracted
        dc = fs[COARSE_TARGET] - fs[COARSE]
        if dc != 0.0:
            if dc > 0.0 and (withdrawing or (y > 2e-8 and u > umin + 0.5)):  # interlock: fine stage not retracted
                ist[COARSE_REFUSED] = 1
                fs[COARSE_TARGET] = fs[COARSE]
            else:
                stepc = coarse_speed * dt
                c_before = fs[COARSE]
                fs[COARSE] += dc if abs(dc) <= stepc else (stepc if dc > 0 else -stepc)
                if fs[Z_EXPLORED] > y:
                    fs[Z_EXPLORED] = y  # the gap changed: nothing beyond the present position is explored
                fs[Z_FROZEN] -= fs[COARSE] - c_before  # and the sample is that much closer in fine-stage terms
                fs[Z_FELT] -= fs[COARSE] - c_before
        if probe_on and fs[DF_HELD] <= contact_hz:
            flags |= F_CONTACT
        if ist[RETRACT] == 1:
            flags |= F_RETRACT
        flags |= ist[FLAGS]
        if rec_phase == 0 and rows < rec.shape[0]:
            rec[rows, C_T] = t
            rec[rows, C_REF] = r
            rec[rows, C_Z] = fs[Y_HELD]
            rec[rows, C_DF] = fs[DF_HELD]
            rec[rows, C_U] = u
            rec[rows, C_CTRL] = CTRL_FORCE if ist[FORCE] == 1 else (CTRL_C1 if on == 0 else CTRL_C2)
            rec[rows, C_FLAGS] = flags
            rec[rows, C_ZTRUE] = fs[Z_TRUE]
            rec[rows, C_GAP] = fs[GAP]
            rec[rows, C_PHASE] = ist[PHASE]
            rec[rows, C_COARSE] = fs[COARSE]
            rows += 1
        ist[K] = k + 1
        rec_phase = rec_phase + 1 if rec_phase + 1 < dec else 0
        reported = ist[MEASURED] == 2
        ist[MEASURED] = 0
        done += 1
        if crashed:
            return CRASHED, done, rows
        if reported:
            return SENSOR_FAULT, done, rows
    return RAN, done, rows
