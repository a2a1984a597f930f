"""The static gain's range from quasi-static sweeps: the local slopes of the hysteresis (paper Section II-B-2).

The paper treats the piezo's hysteresis as a gain uncertainty: the static
curve is multilinear, and the slopes of its pieces bound the static gain K
the robust design must cover. A quasi-static record (slow triangles at
several offsets and amplitudes) shows them directly: in every monotonic run
of the voltage, the position's slope over windows of ``window_v`` volts.
Right after a reversal the slope is the smallest (only the stiffest part of
the hysteresis follows); after a long enough travel it is the largest. The
range is therefore read where the physics puts its ends, each the median over
the runs: the first window after each reversal for the smallest slope, the
last window of each run for the largest. The extremes of all windows would
be biased outward by the encoder's noise (the largest of hundreds of noisy
estimates); they are kept in the evidence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from afm.identification.records import IdentificationError, Record

#: the voltage span of one slope window (V): long enough to average the encoder's steps, short enough to
#: see a piece of the multilinear curve
WINDOW_V = 2.0
#: fewest samples in one window
MIN_WINDOW_SAMPLES = 20
#: fewest windows a hysteresis record must give
MIN_WINDOWS = 10
#: fewest monotonic runs (reversals) a hysteresis record must have: the range is a median over them
MIN_RUNS = 3


@dataclass(frozen=True)
class HysteresisFit:
    """The local slopes of one record and the range they span."""

    record: str
    stage: str
    slope_min_m_per_v: float  # median over the runs of the first window after a reversal
    slope_max_m_per_v: float  # median over the runs of their last window
    slopes_m_per_v: np.ndarray  # every window's slope
    window_u_v: np.ndarray  # the windows' centre voltages
    runs: int  # monotonic voltage runs found
    u_range_v: tuple[float, float]


def _runs(u: np.ndarray, deadband_v: float) -> list[slice]:
    """Stretches of ``u`` between reversals, a reversal being a turn back by more than ``deadband_v``.

    The deadband keeps a measured voltage's noise from splitting a sweep into
    thousands of runs; each run starts at the extreme where the voltage turned.
    """
    out: list[slice] = []
    start = ext = 0
    sense = 0
    for k in range(1, u.size):
        if sense == 0:  # no direction yet: wait for a move beyond the deadband
            if abs(u[k] - u[start]) > deadband_v:
                sense, ext = (1 if u[k] > u[start] else -1), k
        elif (u[k] - u[ext]) * sense > 0:
            ext = k  # further in the run's direction
        elif (u[ext] - u[k]) * sense > deadband_v:  # turned back: the run ends at its extreme
            out.append(slice(start, ext + 1))
            start, ext, sense = ext, k, -sense
    out.append(slice(start, u.size))
    return out


def fit_hysteresis(rec: Record, window_v: float = WINDOW_V) -> HysteresisFit:
    """Local slopes dz/du of a quasi-static record, by least squares over windows of ``window_v``.

    Raises
    ------
    IdentificationError
        Not a hysteresis record, or too few windows (sweeps too short or too fast for the window).
    """
    if rec.experiment != "hysteresis":
        raise IdentificationError(f"record {rec.path} is a {rec.experiment} record, not a hysteresis one")
    slopes, centres, firsts, lasts = [], [], [], []
    for run in _runs(rec.u_v, window_v / 4):
        u, z = rec.u_v[run], rec.z_m[run]
        if np.ptp(u) < window_v:
            continue
        rising = u[-1] > u[0]
        start = u[0]
        # half-overlapping windows from the reversal on, in the direction of travel
        offsets = np.arange(0.0, np.ptp(u) - window_v + 1e-12, window_v / 2)
        run_slopes = []
        for off in offsets:
            a, b = (start + off, start + off + window_v) if rising else (start - off - window_v, start - off)
            sel = (u >= a) & (u <= b)
            if np.count_nonzero(sel) < MIN_WINDOW_SAMPLES:
                continue
            run_slopes.append(np.polyfit(u[sel], z[sel], 1)[0])
            centres.append((a + b) / 2)
        if run_slopes:
            slopes += run_slopes
            firsts.append(run_slopes[0])
            lasts.append(run_slopes[-1])
    if len(firsts) < MIN_RUNS:
        raise IdentificationError(
            f"record {rec.path}: {len(firsts)} monotonic voltage run(s) of at least {window_v:g} V (at least "
            f"{MIN_RUNS}): the smallest slope shows right after a reversal, sweep back and forth"
        )
    if len(slopes) < MIN_WINDOWS:
        raise IdentificationError(
            f"record {rec.path}: {len(slopes)} slope windows of {window_v:g} V with {MIN_WINDOW_SAMPLES}+ samples "
            f"each (at least {MIN_WINDOWS}): sweep over more volts, or more slowly"
        )
    s = np.asarray(slopes)
    if np.any(s <= 0):
        raise IdentificationError(
            f"record {rec.path}: {np.count_nonzero(s <= 0)} windows have a slope <= 0: the position does not follow "
            "the voltage (sign convention, a dynamic record, or a stage that slips)"
        )
    return HysteresisFit(
        rec.path, rec.stage, float(np.median(firsts)), float(np.median(lasts)), s, np.asarray(centres), len(firsts),
        (float(rec.u_v.min()), float(rec.u_v.max())),
    )  # fmt: skip
