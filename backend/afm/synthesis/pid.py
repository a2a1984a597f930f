"""PID force controller tuned on a Delta-f / z slope (paper Section VII-B, Fig. 20b).

The force controller produces the position reference of controller 2 from
the frequency-shift error ``e = df_ref - df``. For tuning, the AFM is the
nominal closed loop of controller 2, ``T2(s) = z / z_ref``, followed by the
static gain ``k_f = d(df)/dz`` of the Delta-f(z) curve **at the operating
point** (the setpoint) and by the lag of the Delta-f measurement (the PLL and
its output filter, ``P(s) = 1 / (tau_pll s + 1)``): the loop the PID closes is
``L(s) = C(s) k_f T2(s) P(s)``.

With a phase margin of 90 deg the force loop behaves as a first-order lag,
so the response-time target fixes the crossover ``wc = 3 / t_r`` (5 %
settling of a first-order response). A PI law meets both conditions exactly
at ``wc``: with the PLL in the model its zero lands next to the PLL pole
(``kp / ki ~ tau_pll``), so the loop is an integrator over the whole band
where ``T2`` is flat and the closed loop is first order, without overshoot.
(Tuned without the PLL, the same PI keeps 90 deg only on paper: the lag eats
9 deg at 10 rad/s and more on a steeper part of the curve.) The derivative
gain is left at zero because the loop needs no phase lead at 90 deg margin
and a derivative on the PLL output would only amplify its noise. ``kd`` and
its filter stay in the structure so that a user can add one.

The tuned loop depends on the slope only through ``k_f C(s)``: the gains for
another slope are the same gains scaled by the ratio of the slopes, with the
same phase margin, crossover and response time (:meth:`ForcePID.at_slope`,
a few microseconds). That makes the gain schedule on the measured curve
(:class:`SlopeSchedule`) cheap enough for the real-time loop's thread; the
full tuning (python-control margins and the step response) takes tens of ms
and runs off it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from afm.analysis.closed_loop import ClosedLoopStack
from afm.analysis.step import step_analysis
from afm.errors import SpecError
from afm.model.controller import Controller, closed_loop
from afm.model.plant import PlantModel

if TYPE_CHECKING:  # python-control is imported where its objects are made: with it come scipy.signal and
    import control  # matplotlib (1.5 s), which a process that only simulates or serves never needs

#: retune when the local slope at a new setpoint differs from the tuned one by more than this fraction
#: (10 % of loop gain moves the crossover, hence the response time, by 10 % and the phase margin by < 1 deg)
RETUNE_FRACTION = 0.10


@dataclass(frozen=True)
class ForcePID:
    """``z_ref = memory + kp e + ki int(e) + kd de/dt`` with ``e = df_ref - df``.

    Gains are SI: kp in m/Hz, ki in m/(Hz s), kd in m s/Hz.
    """

    kp_m_per_hz: float
    ki_m_per_hz_s: float
    kd_m_s_per_hz: float
    derivative_filter_s: float
    slope_hz_per_m: float
    phase_margin_deg: float
    crossover_rad_s: float
    response_time_s: float

    def tf(self) -> control.TransferFunction:
        import control

        s = control.tf("s")
        return self.kp_m_per_hz + self.ki_m_per_hz_s / s + self.kd_m_s_per_hz * s / (1 + self.derivative_filter_s * s)

    def at_slope(self, slope_hz_per_m: float) -> ForcePID:
        """The same loop on another slope: gains scaled by ``slope / new slope`` (margins unchanged).

        Raises
        ------
        SpecError
            A non-finite or zero slope, or one of the other sign (the loop would be positive feedback).
        """
        if not np.isfinite(slope_hz_per_m) or slope_hz_per_m == 0:
            raise SpecError(f"slope must be finite and non-zero, got {slope_hz_per_m} Hz/m")
        if np.sign(slope_hz_per_m) != np.sign(self.slope_hz_per_m):
            raise SpecError(f"slope {slope_hz_per_m:.3g} Hz/m has the other sign than {self.slope_hz_per_m:.3g} Hz/m")
        g = self.slope_hz_per_m / slope_hz_per_m
        return replace(
            self,
            kp_m_per_hz=self.kp_m_per_hz * g,
            ki_m_per_hz_s=self.ki_m_per_hz_s * g,
            kd_m_s_per_hz=self.kd_m_s_per_hz * g,
            slope_hz_per_m=float(slope_hz_per_m),
        )


def position_loop(c2: Controller, nominal: PlantModel) -> control.StateSpace:
    """``T2(s) = z / z_ref``: nominal plant in closed loop with controller 2."""
    return closed_loop(nominal, c2)[0, 0]


def measurement_lag(pll_time_constant_s: float) -> control.TransferFunction:
    """The Delta-f measurement, ``1 / (tau s + 1)`` (1 when ``tau = 0``)."""
    if not np.isfinite(pll_time_constant_s) or pll_time_constant_s < 0:
        raise SpecError(f"the PLL time constant must be finite and >= 0, got {pll_time_constant_s} s")
    import control

    return control.tf([1.0], [pll_time_constant_s, 1.0]) if pll_time_constant_s > 0 else control.tf([1.0], [1.0])


def tune_force_pid(
    c2: Controller,
    nominal: PlantModel,
    slope_hz_per_m: float,
    *,
    pll_time_constant_s: float = 0.0,
    response_time_target_s: float = 0.3,
    response_time_min_s: float = 0.1,
    phase_margin_deg: float = 90.0,
) -> ForcePID:
    """Tune the force PID for a Delta-f/z slope (Fig. 20b).

    Parameters
    ----------
    c2 : Controller
        Controller 2 (the inner position loop).
    nominal : PlantModel
        Nominal actuator model G(Delta_1).
    slope_hz_per_m : float
        Local slope of Delta-f(z) at the operating point, Hz/m (negative in
        the attractive region); see :func:`local_slope`.
    pll_time_constant_s : float
        Lag of the Delta-f measurement (``ProbeParams.pll_time_constant_s``);
        0 leaves it out of the model (the design-time tuning, which has no probe).
    response_time_target_s : float
        Desired 5 % settling time of the force loop.
    response_time_min_s : float
        Specification: the force loop must not be faster than this (paper: 0.1 s,
        to stay clear of the approach/retract hysteresis).
    phase_margin_deg : float
        Phase margin at the crossover (paper: 90 deg).

    Returns
    -------
    ForcePID
        With the achieved phase margin and response time measured on the
        linear loop (with the PLL) with python-control.

    Raises
    ------
    SpecError
        Non-finite or zero slope, or specs that cannot be met together.
    """
    if not np.isfinite(slope_hz_per_m) or slope_hz_per_m == 0:
        raise SpecError(f"slope must be finite and non-zero, got {slope_hz_per_m} Hz/m")
    if response_time_target_s < response_time_min_s:
        raise SpecError("the response-time target is faster than the minimum response time")
    T2 = position_loop(c2, nominal)
    P = measurement_lag(pll_time_constant_s)
    wc = 3.0 / response_time_target_s
    t2 = complex(T2(1j * wc)) * complex(P(1j * wc))
    phi = np.radians(phase_margin_deg) - np.pi / 2 - np.angle(t2)
    if not 0 <= phi < np.pi / 2:
        raise SpecError(f"a PI law cannot give {phase_margin_deg} deg of phase margin at {wc:.3g} rad/s")
    mag = 1.0 / (abs(slope_hz_per_m) * abs(t2))
    sign = np.sign(slope_hz_per_m)
    kp = sign * mag * np.sin(phi)
    ki = sign * mag * np.cos(phi) * wc
    pid = ForcePID(float(kp), float(ki), 0.0, 1e-3, float(slope_hz_per_m), 0.0, wc, 0.0)
    loop = pid.tf() * slope_hz_per_m * T2 * P
    import control

    pm = control.margin(loop)[1]
    cl = control.ss(control.feedback(loop, 1))
    # the response time with the product's exact step kernel (python-control's step_response loops in Python)
    stack = ClosedLoopStack(cl.A[None], cl.B[:, 0][None], cl.C[0][None], np.zeros((1, cl.nstates)), np.zeros(1))
    an = step_analysis(None, None, horizon_s=10 * response_time_target_s, n_steps=4000, band=0.05, stack=stack)
    info = {"SettlingTime": float(an.settling_time_s[0])}
    return ForcePID(float(kp), float(ki), 0.0, 1e-3, float(slope_hz_per_m), float(pm), wc, float(info["SettlingTime"]))


# --- the measured curve: local slopes and the gain schedule ------------------------------------------------


def local_slope(z_m: np.ndarray, df_hz: np.ndarray, setpoint_hz: float, half_window_m: float = 12e-9) -> float:
    """``d(df)/dz`` of a recorded Delta-f(z) at the point where it crosses ``setpoint_hz`` (Hz/m).

    The rows are averaged in 1 nm position bins (the PLL noise averages out),
    the crossing is the first bin, coming from far away, whose average passes
    the setpoint, and the slope is the derivative there of a least-squares
    parabola through the raw rows within ``half_window_m`` of it (the curve
    bends: a straight fit over the window would be biased). Use the reference
    of controller 2 as ``z_m``: it is what the force PID drives, and it is not
    quantised like the encoder. A setpoint beyond the recorded range takes the
    slope at the nearest end of the curve.

    Raises
    ------
    SpecError
        Too few rows, or a curve that never departs from its far value.
    """
    z, df = np.asarray(z_m, float), np.asarray(df_hz, float)
    ok = np.isfinite(z) & np.isfinite(df)
    z, df = z[ok], df[ok]
    if z.size < 50:
        raise SpecError("too few samples of Delta-f(z) to measure a local slope")
    zc, dfc = binned_curve(z, df)
    if zc.size < 3:
        raise SpecError("the recorded Delta-f(z) spans less than 3 nm")
    far = dfc[: max(zc.size // 10, 1)].mean()
    attractive = setpoint_hz < far
    past = np.nonzero(dfc <= setpoint_hz if attractive else dfc >= setpoint_hz)[0]
    z0 = zc[past[0]] if past.size else (zc[-1] if attractive else zc[0])
    for h in (half_window_m, 2 * half_window_m, 4 * half_window_m):
        m = np.abs(z - z0) <= h
        if m.sum() >= 50 and np.ptp(z[m]) > h:
            break
    _, b, _ = np.polyfit(z[m] - z0, df[m], 2)
    return float(b)


def binned_curve(z: np.ndarray, df: np.ndarray, bin_m: float = 1e-9, min_count: int = 5):
    """``(z, mean df)`` in position bins of ``bin_m`` holding at least ``min_count`` rows, by rising z."""
    idx = np.floor((z - z.min()) / bin_m).astype(np.int64)
    cnt = np.bincount(idx)
    s = np.bincount(idx, weights=df)
    sz = np.bincount(idx, weights=z)
    keep = cnt >= min_count
    return sz[keep] / cnt[keep], s[keep] / cnt[keep]


@dataclass(frozen=True)
class SlopeSchedule:
    """Local slopes of a measured Delta-f(z) on a grid of setpoints, and the PID tuned on one of them.

    Built off the real-time thread (:meth:`from_curve`); :meth:`slope_at` and
    :meth:`pid_for` are an interpolation and a scaling (microseconds), safe
    to call between two ticks of the loop.
    """

    setpoints_hz: np.ndarray  # rising
    slopes_hz_per_m: np.ndarray
    pid: ForcePID  # the tuning (at pid.slope_hz_per_m)
    retune_fraction: float = RETUNE_FRACTION

    @classmethod
    def from_curve(
        cls, z_m: np.ndarray, df_hz: np.ndarray, pid: ForcePID, *, step_hz: float = 0.01, far_hz: float | None = None
    ) -> SlopeSchedule:
        """Slopes every ``step_hz`` between the far value of the curve and its deepest point."""
        zc, dfc = binned_curve(np.asarray(z_m, float), np.asarray(df_hz, float))
        far = dfc[: max(zc.size // 10, 1)].mean() if far_hz is None else far_hz
        lo = float(dfc.min()) if pid.slope_hz_per_m < 0 else float(far)
        hi = float(far) if pid.slope_hz_per_m < 0 else float(dfc.max())
        grid = np.arange(np.ceil(lo / step_hz) * step_hz, hi, step_hz)
        slopes = np.array([local_slope(z_m, df_hz, sp) for sp in grid])
        good = np.isfinite(slopes) & (np.sign(slopes) == np.sign(pid.slope_hz_per_m))
        # the flat far end of the curve has no usable slope: the schedule covers where the PID can work
        return cls(grid[good], slopes[good], pid)

    def slope_at(self, setpoint_hz: float) -> float:
        """Local slope at ``setpoint_hz`` (nearest end of the grid beyond it)."""
        if self.setpoints_hz.size == 0:
            return self.pid.slope_hz_per_m
        return float(np.interp(setpoint_hz, self.setpoints_hz, self.slopes_hz_per_m))

    def steepest_between(self, a_hz: float, b_hz: float) -> float:
        """The steepest local slope of the curve between two setpoints (both included)."""
        lo, hi = min(a_hz, b_hz), max(a_hz, b_hz)
        inside = self.slopes_hz_per_m[(self.setpoints_hz > lo) & (self.setpoints_hz < hi)]
        cands = np.concatenate([[self.slope_at(lo), self.slope_at(hi)], inside])
        return float(cands[np.argmax(np.abs(cands))])

    def pid_for(self, setpoint_hz: float, current: ForcePID | None = None, from_hz: float | None = None):
        """The PID for a move to ``setpoint_hz`` (from ``from_hz``), or None when ``current`` already fits.

        The slope is the steepest the loop crosses on its way, from ``from_hz``
        to ``setpoint_hz`` (the local slope at ``setpoint_hz`` without
        ``from_hz``): nowhere on the path is the loop faster than designed,
        so the response time stays above the design's and the phase margin at
        its 90 deg. ``current`` is kept while its slope is within
        ``retune_fraction`` of that one.
        """
        k = self.slope_at(setpoint_hz) if from_hz is None else self.steepest_between(from_hz, setpoint_hz)
        if current is not None and abs(k / current.slope_hz_per_m - 1.0) <= self.retune_fraction:
            return None
        return self.pid.at_slope(k)
