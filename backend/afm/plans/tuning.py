"""The force PID tuned on a curve a landing measured (paper Fig. 20b), as plans run it.

The supervisor's ``tune_pid`` action records the characterisation phases and
hands the rows to :func:`tune_on_curve`; in live use that runs on a
background thread (tens of ms of python-control), never on the loop's.
"""

from __future__ import annotations

import time

import numpy as np

from afm.design.document import model_from_doc
from afm.model.controller import Controller
from afm.plans.loop import C_DF, C_REF, C_Z
from afm.plans.sweep import piecewise_slopes
from afm.synthesis.pid import ForcePID, SlopeSchedule, local_slope, tune_force_pid
from afm_shared.schemas import DesignDocument


def tune_on_curve(
    design: DesignDocument, c2: Controller, data: np.ndarray, setpoint_hz: float, pll_time_constant_s: float
) -> dict:
    """PID gains for the local slope at ``setpoint_hz`` of recorded rows, the PLL's lag in the model.

    The PID drives controller 2's reference: ``c2`` is the one the loop runs
    (the design's, or one changed by hand), on the design's nominal model.

    Returns the scalars of the tuning and, under ``"schedule"``, the
    :class:`~afm.synthesis.pid.SlopeSchedule` of the measured curve (the
    slope at every setpoint, for the retune when the setpoint changes).
    Tens of ms of python-control: off the real-time thread in live use.
    """
    t0 = time.perf_counter()
    # the curve as the force PID sees it: from its output (controller 2's reference) to the measured Delta-f
    z, df = data[:, C_REF], data[:, C_DF]
    slope = local_slope(z, df, setpoint_hz)
    fp = design.spec.force_pid
    pid = tune_force_pid(
        c2,
        model_from_doc(design.c2.nominal),
        slope,
        pll_time_constant_s=pll_time_constant_s,
        response_time_target_s=fp.response_time_target_s,
        response_time_min_s=fp.response_time_min_s,
        phase_margin_deg=fp.phase_margin_deg,
    )
    schedule = SlopeSchedule.from_curve(z, df, pid)
    return {
        "kp_m_per_hz": pid.kp_m_per_hz,
        "ki_m_per_hz_s": pid.ki_m_per_hz_s,
        "slope_hz_per_m": slope,
        "setpoint_hz": float(setpoint_hz),
        "max_slope_hz_per_m": piecewise_slopes(data[:, C_Z], df).max_slope_hz_per_m,
        "pll_time_constant_s": float(pll_time_constant_s),
        "phase_margin_deg": pid.phase_margin_deg,
        "response_time_s": pid.response_time_s,
        "tuning_time_s": time.perf_counter() - t0,
        "schedule": schedule,
    }


def force_pid_of(tuned: dict) -> ForcePID:
    """The PI the loop runs for a tuning (:func:`tune_on_curve`'s scalars): no derivative, a 1-ms filter.

    What the supervisor keeps to rescale the gains when the setpoint moves (:meth:`SlopeSchedule.pid_for`).
    """
    return ForcePID(
        kp_m_per_hz=tuned["kp_m_per_hz"],
        ki_m_per_hz_s=tuned["ki_m_per_hz_s"],
        kd_m_s_per_hz=0.0,
        derivative_filter_s=1e-3,
        slope_hz_per_m=tuned["slope_hz_per_m"],
        phase_margin_deg=tuned["phase_margin_deg"],
        crossover_rad_s=0.0,
        response_time_s=tuned["response_time_s"],
    )
