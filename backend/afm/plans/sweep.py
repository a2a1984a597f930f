"""Force-distance characterisation sweeps (paper Section VII-A): the plan and the analysis.

A sweep is a plan like any protocol: controller 2 online, a sine reference
``center + A sin(omega t)`` for a number of cycles, recorded. Its analysis
splits the record into approach (reference rising, toward the sample) and
retract branches, removes the slow Delta-f drift by a linear detrend (the
raw signal is kept beside it), extracts the piecewise-linear slopes of
Delta-f(z) that tune the force PID (Fig. 20b), and measures the
approach/retract hysteresis as the area of the loop and as the branch
separation in sigmas of the free-space noise (:func:`hysteresis`).

Size of the sine. The paper (Section VII-A) sweeps "three different
amplitudes, namely, 1 um, 200 nm, and 150 nm", and the caption of Fig. 19
calls the same three values "1-um, 200- and 150-nm range displacements". We
read them as the peak-to-peak range 2A (``range_m``): a range displacement
is the distance travelled; the paper's own "amplitude" of Fig. 17 (500 nm at
1 rad/s) is a sine amplitude, and a 1 um *amplitude* would need 2 um of
travel below the contact point, more than the 1.5 um fine travel of the
stage and more than the 1 um step the tip was landed with (Protocol II), so
such a curve could not reach the -0.4 Hz point the caption aligns the three
curves on. A request gives either ``amplitude_m`` (A) or ``range_m`` (2A).

Centre of the sine. Every curve of Fig. 19 reaches the contact threshold
(the caption aligns them on their -0.4 Hz points), so by default the top of
the sine is at the position where the landing measured -0.4 Hz and the
curve runs from free space down to the threshold; the kernel's crash and
abort rules hold whatever the plan.
"""

from __future__ import annotations

import datetime as _dt
import math
import typing
from dataclasses import dataclass

import numpy as np

from afm.errors import RunIncomplete
from afm.plans.plan import Condition as Cond
from afm.plans.plan import ExitRule, Phase, Plan, PlanError, Reference
from afm_shared.schemas import SweepRequest
from afm_shared.sweep_csv import APPROACH, RETRACT, write_sweep_csv

if typing.TYPE_CHECKING:
    from afm.simulation.probe import ProbeParams

#: the top of a default sweep is this far below the landing's contact-threshold reading: half the 5 nm encoder
#: step of the shipped stage, since the reading is quantised and may be up to half a step past the true -0.4 Hz
#: point, which is itself only 3 nm from touching (probe notes). Measured: the curve still reaches -0.42..-0.47 Hz
TOP_MARGIN_M = 2.5e-9


def sweep_center(
    req: SweepRequest,
    threshold_z_m: float | None,
    fine_travel_m: float,
    top_margin_m: float = TOP_MARGIN_M,
    explored_m: float | None = None,
    explored_decay_m_per_s: float = 0.0,
) -> float:
    """Centre of the sine: given, or so that its top is at the landing's contact-threshold point.

    The default puts the top of the sine (its highest reference, closest to
    the sample) at ``threshold_z_m - top_margin_m`` (half an encoder step,
    see ``TOP_MARGIN_M``): the curve runs from ``2A`` below the -0.4 Hz point
    up to it, like every curve of Fig. 19. Never deeper than ``explored_m``,
    the deepest position the crash guard lets the tip reach at speed (what the
    landing explored, :attr:`afm.simulation.engine.Simulator.explored_m`):
    beyond it the guard would slow the sine down and cut its top. The
    explored range shrinks by ``explored_decay_m_per_s`` (the guard's bound
    on the gap's drift) while the sweep runs: the top stays that much
    shallower at its end.

    Raises
    ------
    PlanError
        The sine would leave the fine travel (below 0 or beyond it; the
        message names the size field the request gave), or no landing has
        located the force region yet.
    """
    a = req.amplitude_m
    if req.center_m is not None:
        c = req.center_m
    elif threshold_z_m is None:
        raise PlanError("no landing has located the force region yet: land the tip first or give center_m")
    else:
        top = threshold_z_m - top_margin_m
        if explored_m is not None and math.isfinite(explored_m):
            duration = req.cycles * 2 * math.pi / req.omega_rad_s + 1.0  # the sweep and the move to its start
            top = min(top, explored_m - explored_decay_m_per_s * duration)
        c = top - a
    lo, hi = c - a, c + a
    if lo < 0 or hi > fine_travel_m:
        field = req.size_given_as
        size = f"range_m {2 * a * 1e9:.0f} nm" if field == "range_m" else f"amplitude_m {a * 1e9:.0f} nm"
        where = "" if req.center_m is not None else f" (top at the contact threshold {threshold_z_m * 1e9:.0f} nm)"
        raise PlanError(
            f"the sweep {lo * 1e9:.0f}..{hi * 1e9:.0f} nm{where} leaves the fine travel "
            f"0..{fine_travel_m * 1e9:.0f} nm: reduce {size} or move center_m"
        )
    return c


def sweep_plan(req: SweepRequest, center_m: float, current_ref_m: float) -> Plan:
    """The sweep as a plan: move to the bottom of the sine, sweep (recorded), come back, hold.

    Every phase runs on controller 2. The moves are ramps at the sweep's
    peak speed (at most 1 um/s) so that nothing jumps.
    """
    duration = req.cycles * 2 * math.pi / req.omega_rad_s
    bottom = center_m - req.amplitude_m
    speed = min(req.amplitude_m * req.omega_rad_s, 1e-6)

    def ramp(name: str, start: float, end: float, nxt: str) -> Phase:
        rate = speed if end >= start else -speed
        op = ">=" if end >= start else "<="
        return Phase(
            name=name,
            mode="sweeping",
            controller="c2",
            reference=Reference(kind="ramp", start=start, rate_m_per_s=rate, end=end),
            exits=[ExitRule(when=Cond(signal="z_ref_m", op=op, value=end), next=nxt)],
        )

    return Plan(
        name="sweep",
        description=f"force-distance sweep: {req.cycles} cycles at {req.omega_rad_s:g} rad/s, "
        f"amplitude {req.amplitude_m * 1e9:.0f} nm (range {req.peak_to_peak_m * 1e9:.0f} nm peak to peak) "
        f"around {center_m * 1e9:.0f} nm",
        start="move",
        watchdog_s=duration + 120.0,
        phases=[
            ramp("move", current_ref_m, bottom, "sweep"),
            Phase(
                name="sweep",
                mode="sweeping",
                controller="c2",
                record=True,
                # start at the bottom of the sine (farthest from the sample): phase -pi/2
                reference=Reference(
                    kind="sine",
                    center=center_m,
                    amplitude_m=req.amplitude_m,
                    omega_rad_s=req.omega_rad_s,
                    phase_rad=-math.pi / 2,
                ),
                exits=[ExitRule(when=Cond(signal="time_in_phase_s", op=">=", value=duration), next="back")],
            ),
            ramp("back", bottom, current_ref_m, "hold"),
            Phase(
                name="hold",
                mode="in_contact_region",
                controller="c2",
                landed=True,
                reference=Reference(kind="hold", value=current_ref_m),
            ),
        ],
    )


class SweepSink(typing.Protocol):
    """Where a sweep's samples go as they are recorded (the store commits each block)."""

    def block(self, columns: dict[str, np.ndarray]) -> None: ...

    def done(self, state: str, message: str, summary: dict) -> None: ...


class SweepStream:
    """A live sweep's samples streamed into ``sink``, block by block as the loop runs the plan's sine.

    The samples on the record's grid (global sample index a multiple of the
    step) are kept; the branch comes from the sine's phase, not from the
    reference's gradient, so that a block boundary never changes a sample's branch.
    """

    def __init__(self, sweep_id: str, sink: SweepSink, req: SweepRequest, sample_rate_hz: float):
        from afm.simulation import kernel as kn

        self.sweep_id, self.sink, self.req = sweep_id, sink, req
        self.n_samples = 0
        self._fs, self._step = sample_rate_hz, max(1, round(sample_rate_hz / req.record_rate_hz))
        self._cols = (kn.C_T, kn.C_REF, kn.C_Z, kn.C_DF, kn.C_U)
        self._t0: float | None = None

    def block(self, rows: np.ndarray) -> None:
        """Kernel records of the sweep's sine."""
        c_t, c_ref, c_z, c_df, c_u = self._cols
        rows = rows[np.round(rows[:, c_t] * self._fs).astype(np.int64) % self._step == 0]
        if not rows.size:
            return
        t = rows[:, c_t]
        if self._t0 is None:
            self._t0 = float(t[0])
        w = self.req.omega_rad_s
        # the sweep's sine starts at its bottom (phase -pi/2): it rises while cos(omega t - pi/2) >= 0
        rising = np.cos(w * (t - self._t0) - np.pi / 2) >= 0
        self.sink.block({
            "time_s": t, "z_ref_m": rows[:, c_ref], "z_m": rows[:, c_z], "delta_f_hz": rows[:, c_df],
            "u_v": rows[:, c_u], "branch": np.where(rising, APPROACH, RETRACT),
            "cycle": cycles(np.concatenate([[self._t0], t]), w)[1:],
        })  # fmt: skip
        self.n_samples += rows.shape[0]


def branches(t: np.ndarray, z_ref: np.ndarray) -> np.ndarray:
    """0 where the reference rises (approach: toward the sample), 1 where it falls (retract)."""
    dz = np.gradient(z_ref, t) if t.size > 1 else np.zeros_like(t)
    return np.where(dz >= 0, APPROACH, RETRACT).astype(int)


def cycles(t: np.ndarray, omega_rad_s: float) -> np.ndarray:
    return np.floor((t - t[0]) * omega_rad_s / (2 * math.pi) + 1e-9).astype(int) if t.size else t.astype(int)


#: what :func:`detrend` does, in the words of a sweep CSV's ``drift_removed`` (the service's files and afm sweep's)
DRIFT_METHOD = "linear detrend of Delta-f fitted on the farthest 30 % of positions"


def detrend(t: np.ndarray, z: np.ndarray, df: np.ndarray, far_fraction: float = 0.3) -> tuple[np.ndarray, float]:
    """Remove the slow drift of Delta-f: a straight line in time fitted where the tip is farthest.

    The drift is estimated on the samples with the smallest positions
    (``far_fraction`` of them: farthest from the sample, where the
    interaction is weakest), so the force curve itself does not bias it.

    Returns
    -------
    detrended : ndarray
    slope_hz_per_s : float
        The drift rate that was removed.
    """
    line = drift_line(t, z, df, far_fraction)
    return remove_drift(t, df, line), 0.0 if line is None else float(line[2])


def drift_line(
    t: np.ndarray, z: np.ndarray, df: np.ndarray, far_fraction: float = 0.3
) -> tuple[float, float, float] | None:
    """The drift :func:`detrend` removes, as ``(t0, a, b)``: ``a + b (t - t0)`` Hz; None for < 4 samples."""
    if t.size < 4:
        return None
    far = z <= np.quantile(z, far_fraction)
    if far.sum() < 4:
        far = np.ones_like(z, dtype=bool)
    b, a = np.polyfit(t[far] - t[0], df[far], 1)
    return t[0], a, b


def remove_drift(t: np.ndarray, df: np.ndarray, line: tuple[float, float, float] | None) -> np.ndarray:
    """``df`` without the drift ``line`` of :func:`drift_line`; works on any slice of the record alike."""
    if line is None:
        return df.copy()
    t0, a, b = line
    return df - (a + b * (t - t0))


@dataclass(frozen=True)
class Slopes:
    """Piecewise-linear model of Delta-f(z): segment edges (m) and slopes (Hz/m)."""

    edges_m: np.ndarray
    slopes_hz_per_m: np.ndarray
    max_slope_hz_per_m: float


def piecewise_slopes(z: np.ndarray, df: np.ndarray, n_segments: int = 6, min_points: int = 20) -> Slopes:
    """Split Delta-f(z) into straight pieces (paper Section VII-B) and return the steepest.

    The segments divide the interacting part of the curve (where Delta-f
    departs from its far value) into ``n_segments`` equal position spans;
    each is fitted by least squares. The steepest slope is the one the PID
    is tuned on; its sign is kept (negative in the attractive region).
    """
    if z.size < min_points * 2:
        raise PlanError("too few samples to extract the slopes of Delta-f(z)")
    order = np.argsort(z)
    z, df = z[order], df[order]
    far = np.median(df[: max(z.size // 10, 1)])
    span = np.abs(df - far)
    inter = span > 0.1 * span.max()
    lo = z[inter].min() if inter.any() else z.min()
    edges = np.linspace(lo, z.max(), n_segments + 1)
    slopes = np.full(n_segments, np.nan)
    for i in range(n_segments):
        m = (z >= edges[i]) & (z <= edges[i + 1])
        if m.sum() >= min_points:
            slopes[i] = np.polyfit(z[m], df[m], 1)[0]
    if np.all(np.isnan(slopes)):
        raise PlanError("no segment of Delta-f(z) has enough samples to fit a slope")
    steep = slopes[np.nanargmax(np.abs(slopes))]
    return Slopes(edges, slopes, float(steep))


def loop_area(z: np.ndarray, df: np.ndarray, branch: np.ndarray, n_bins: int = 60) -> float:
    """Area enclosed by the approach and retract branches of Delta-f(z) (Hz m).

    Both branches are averaged in common position bins; the area is the
    absolute value of the integral of their difference over the bins both
    cover: the enclosed area of the loop (what the shoelace formula gives for
    a loop that does not cross itself). Measurement noise averages out of the
    signed difference; integrating ``|difference|`` bin by bin would add the
    noise of every bin, so that two branches that coincide within the noise
    would still show an "area" (at 0.5 rad/s, several times the real one).
    """
    edges = np.linspace(z.min(), z.max(), n_bins + 1)
    mids = 0.5 * (edges[1:] + edges[:-1])
    means = []
    for b in (APPROACH, RETRACT):
        m = branch == b
        idx = np.clip(np.digitize(z[m], edges) - 1, 0, n_bins - 1)
        s = np.bincount(idx, weights=df[m], minlength=n_bins)
        c = np.bincount(idx, minlength=n_bins)
        with np.errstate(invalid="ignore"):
            means.append(np.where(c > 5, s / np.maximum(c, 1), np.nan))
    diff = means[0] - means[1]
    ok = np.isfinite(diff)
    return float(abs(np.sum(diff[ok])) * (mids[1] - mids[0])) if ok.any() else 0.0


def sweep_columns(t, z_ref, z, df, u, omega_rad_s: float, detrend_on: bool = True) -> dict[str, np.ndarray]:
    """The columns of the sweep CSV (:data:`afm_shared.sweep_csv.SWEEP_CSV_COLUMNS`) from recorded signals."""
    br = branches(t, z_ref)
    det = detrend(t, z, df)[0] if detrend_on else df.copy()
    return {
        "time_s": t,
        "z_ref_m": z_ref,
        "z_m": z,
        "delta_f_hz": df,
        "delta_f_detrended_hz": det,
        "u_v": u,
        "branch": br,
        "cycle": cycles(t, omega_rad_s),
    }


# --- hysteresis in sigmas of noise (Fig. 19) -----------------------------------------------------------


@dataclass(frozen=True)
class Hysteresis:
    """Approach/retract separation of one detrended sweep, in Hz and in sigmas of its free-space noise.

    ``separation_hz`` is the largest difference ``approach - retract`` of the
    branch means in common position bins (of the force region when the
    detection level is given; positive: the retract branch below
    the approach one, the sense a measurement lag gives on a curve that falls
    toward the sample); ``noise_std_hz`` the standard deviation of Delta-f
    about its branch means in the free-space part of the same sweep (the
    farthest ``far_fraction`` of positions); ``separation_sigma`` their
    ratio. ``floor_hz`` is the scatter of the bin differences in free space,
    where the branches coincide: the statistic's own noise level.

    ``lag_separation_hz`` is what a pure measurement delay ``lag_s`` would
    give (when the sweep's speed is known): ``2 |dDelta-f/dz| |v| lag_s``, the
    approach branch reading the curve ``v lag_s`` shallower and the retract
    branch as much deeper, from the mean curve's slope and the mean speed in
    each bin, largest over the same bins; ``lag_separation_sigma`` in the same
    sigmas. It says how much hysteresis the PLL's lag can make on this sweep.
    """

    separation_hz: float
    separation_z_m: float
    noise_std_hz: float
    separation_sigma: float
    floor_hz: float
    mean_separation_hz: float
    bin_width_m: float
    n_bins: int
    bin_centers_m: np.ndarray
    approach_mean_hz: np.ndarray
    retract_mean_hz: np.ndarray
    lag_separation_hz: float = float("nan")
    lag_separation_sigma: float = float("nan")

    def as_dict(self) -> dict[str, float | int]:
        return {
            "separation_hz": self.separation_hz,
            "separation_z_m": self.separation_z_m,
            "noise_std_hz": self.noise_std_hz,
            "separation_sigma": self.separation_sigma,
            "floor_hz": self.floor_hz,
            "separation_over_floor": self.separation_hz / self.floor_hz if self.floor_hz > 0 else math.inf,
            "mean_separation_hz": self.mean_separation_hz,
            "bin_width_m": self.bin_width_m,
            "n_bins": self.n_bins,
            "lag_separation_hz": self.lag_separation_hz,
            "lag_separation_sigma": self.lag_separation_sigma,
        }


#: position bins of the hysteresis measure: N equal bins over the swept span, N = span / this, within the limits
HYST_BIN_TARGET_M = 5e-9
HYST_MIN_BINS, HYST_MAX_BINS = 20, 60


def _branch_means(z, df, branch, edges):
    n = edges.size - 1
    idx = np.clip(np.digitize(z, edges) - 1, 0, n - 1)
    means, counts = [], []
    for b in (APPROACH, RETRACT):
        m = branch == b
        s = np.bincount(idx[m], weights=df[m], minlength=n)
        c = np.bincount(idx[m], minlength=n)
        with np.errstate(invalid="ignore", divide="ignore"):
            means.append(np.where(c > 5, s / np.maximum(c, 1), np.nan))
        counts.append(c)
    return idx, means, counts


def hysteresis(
    z: np.ndarray,
    df: np.ndarray,
    branch: np.ndarray,
    far_fraction: float = 0.3,
    n_bins: int | None = None,
    force_level_hz: float | None = None,
    speed_m_per_s: np.ndarray | None = None,
    lag_s: float | None = None,
) -> Hysteresis:
    """Branch separation of one (detrended) sweep in sigmas of its own free-space noise.

    ``z`` the measured positions, ``df`` the detrended Delta-f, ``branch``
    from :func:`branches`. The bins are equal in position, about
    ``HYST_BIN_TARGET_M`` wide (20 to 60 of them over the swept span). With
    ``force_level_hz`` (the detection level) the largest separation is
    looked for only in the force region, the bins whose mean Delta-f is
    below that level: in free space the curve is flat, a lag separates
    nothing there, and the largest of tens of free-space bin differences
    would only measure the noise (1.3-1.7 sigma on a 1 um, 0.5 rad/s sweep).
    With ``speed_m_per_s`` (the reference's speed at each sample) and
    ``lag_s`` (the PLL's delay) it also gives the separation that lag predicts.
    """
    z, df, branch = np.asarray(z, float), np.asarray(df, float), np.asarray(branch, int)
    if z.size < 100:
        raise PlanError("too few samples to measure the approach/retract hysteresis")
    span = float(np.ptp(z))
    if n_bins is None:
        n_bins = int(np.clip(round(span / HYST_BIN_TARGET_M), HYST_MIN_BINS, HYST_MAX_BINS))
    edges = np.linspace(z.min(), z.max(), n_bins + 1)
    mids = 0.5 * (edges[1:] + edges[:-1])
    idx, (app, ret), _ = _branch_means(z, df, branch, edges)
    diff = app - ret
    ok = np.isfinite(diff)
    if not ok.any():
        raise PlanError("the approach and retract branches share no position bin")
    far_z = np.quantile(z, far_fraction)
    # residual about the mean of the sample's own bin and branch: noise, not the curve's slope
    own = np.where(branch == APPROACH, app[idx], ret[idx])
    far = (z <= far_z) & np.isfinite(own)
    noise = float(np.std(df[far] - own[far])) if far.sum() > 10 else float("nan")
    far_bins = ok & (mids <= far_z)
    floor = float(np.std(diff[far_bins])) if far_bins.sum() >= 3 else float("nan")
    search = ok
    if force_level_hz is not None:
        region = ok & (0.5 * (app + ret) <= force_level_hz)
        if region.any():
            search = region
    k = int(np.nanargmax(np.where(search, diff, -np.inf)))
    sep = float(diff[k])
    lag_sep = float("nan")
    if speed_m_per_s is not None and lag_s is not None:
        v = np.abs(np.asarray(speed_m_per_s, float))
        c = np.bincount(idx, minlength=n_bins)
        v_bin = np.bincount(idx, weights=v, minlength=n_bins) / np.maximum(c, 1)
        slope = np.gradient(0.5 * (app + ret), mids)
        pred = 2.0 * np.abs(slope) * v_bin * lag_s
        pred_ok = search & np.isfinite(pred)
        if pred_ok.any():
            lag_sep = float(np.max(pred[pred_ok]))
    return Hysteresis(
        separation_hz=sep,
        separation_z_m=float(mids[k]),
        noise_std_hz=noise,
        separation_sigma=sep / noise if noise > 0 else float("nan"),
        floor_hz=floor,
        mean_separation_hz=float(np.mean(diff[ok])),
        bin_width_m=float(edges[1] - edges[0]),
        n_bins=n_bins,
        bin_centers_m=mids,
        approach_mean_hz=app,
        retract_mean_hz=ret,
        lag_separation_hz=lag_sep,
        lag_separation_sigma=lag_sep / noise if noise > 0 else float("nan"),
    )


@dataclass(frozen=True)
class CurveFigures:
    """What a sweep's CSV header says of its curve, whoever recorded it (``afm sweep`` or the service).

    Computed on the detrended Delta-f (the header's ``drift_removed``): the
    approach branch's steepest slope, the area between the branches, and
    their separation against the free-space noise and against what the PLL's
    lag alone would make (:func:`hysteresis`).
    """

    max_slope_hz_per_m: float
    loop_area_hz_m: float
    hysteresis: Hysteresis
    pll_time_constant_s: float

    def header(self) -> dict[str, float]:
        h = self.hysteresis
        return {
            "max_slope_hz_per_m": self.max_slope_hz_per_m,
            "loop_area_hz_m": self.loop_area_hz_m,
            "pll_time_constant_s": self.pll_time_constant_s,
            "separation_hz": h.separation_hz,
            "noise_std_hz": h.noise_std_hz,
            "separation_sigma": h.separation_sigma,
            "lag_separation_hz": h.lag_separation_hz,
        }


def curve_figures(cols: dict[str, np.ndarray], probe: ProbeParams) -> CurveFigures:
    """:class:`CurveFigures` of a sweep's columns (``time_s``, ``z_ref_m``, ``z_m``, ``delta_f_detrended_hz``,
    ``branch``), the detection level and the PLL's lag from ``probe``.

    Raises
    ------
    AFMError
        Too short a record for the slopes or the branches' bins.
    """
    z, df, branch = cols["z_m"], cols["delta_f_detrended_hz"], cols["branch"]
    app = branch == APPROACH
    lag_s = float(probe.pll_time_constant_s)
    return CurveFigures(
        max_slope_hz_per_m=piecewise_slopes(z[app], df[app]).max_slope_hz_per_m,
        loop_area_hz_m=loop_area(z, df, branch),
        hysteresis=hysteresis(
            z,
            df,
            branch,
            force_level_hz=probe.detection_hz,
            speed_m_per_s=np.gradient(cols["z_ref_m"], cols["time_s"]),
            lag_s=lag_s,
        ),
        pll_time_constant_s=lag_s,
    )


# --- one sweep on a simulator, with what only a simulator knows ------------------------------------------


@dataclass
class SweepRun:
    """One recorded sweep: the CSV text, its columns and metadata, the analysis and the safety figures."""

    text: str
    columns: dict[str, np.ndarray]
    metadata: dict[str, object]
    figures: CurveFigures
    center_m: float
    touch_gap_m: float
    min_true_gap_m: float
    margin_m: float
    state: str

    @property
    def hysteresis(self) -> Hysteresis:
        return self.figures.hysteresis

    @property
    def max_slope_hz_per_m(self) -> float:
        return self.figures.max_slope_hz_per_m

    @property
    def loop_area_hz_m(self) -> float:
        return self.figures.loop_area_hz_m

    def report(self) -> dict[str, object]:
        """The numbers of the sweep as JSON-ready values (SI units)."""
        m = self.metadata
        return {
            "omega_rad_s": m["omega_rad_s"],
            "amplitude_m": m["amplitude_m"],
            "range_m": m["range_m"],
            "size_given_as": m["size_given_as"],
            "cycles": m["cycles"],
            "seed": m.get("seed"),
            "center_m": self.center_m,
            "z_ref_min_m": float(self.columns["z_ref_m"].min()),
            "z_ref_max_m": float(self.columns["z_ref_m"].max()),
            "threshold_z_m": m["threshold_z_m"],
            "detection_z_m": m["detection_z_m"],
            "min_delta_f_hz": float(np.min(self.columns["delta_f_hz"])),
            "min_delta_f_detrended_hz": float(np.min(self.columns["delta_f_detrended_hz"])),
            "touch_gap_m": self.touch_gap_m,
            "min_true_gap_m": self.min_true_gap_m,
            "margin_m": self.margin_m,
            "pll_time_constant_s": m["pll_time_constant_s"],
            "max_slope_hz_per_m": self.max_slope_hz_per_m,
            "loop_area_hz_m": self.loop_area_hz_m,
            "state": self.state,
            **self.hysteresis.as_dict(),
        }


def run_sweep(sim, req: SweepRequest, threshold_z_m: float | None, detection_z_m: float | None = None) -> SweepRun:
    """Run one sweep on a landed simulator and analyse it (the ``afm sweep`` path).

    ``min_true_gap_m`` is the smallest true tip-sample gap over the whole
    sweep plan (move, sweep, back; every loop sample, recorded or not),
    ``touch_gap_m`` the gap ``A + a0`` at which the oscillating tip starts
    touching, ``margin_m`` their difference: positive when the sweep never
    touched.

    Raises
    ------
    PlanError
        The sine leaves the fine travel.
    RuntimeError
        The sweep did not complete (``RunIncomplete``, the message says why).
    """
    from afm.plans.supervisor import Supervisor  # here: the supervisor imports the plan format too
    from afm.simulation import kernel as kn

    step_m = sim.design.actuator.limits.encoder_resolution_m
    center = sweep_center(
        req,
        threshold_z_m,
        sim.fine_travel,
        top_margin_m=0.5 * step_m,
        explored_m=sim.explored_m,
        explored_decay_m_per_s=sim.guard.explored_decay_m_per_s,
    )
    started = sim.time_s
    sim.reset_min_gap()
    res = Supervisor(sim, sweep_plan(req, center, sim.z_ref_m), keep_records=False).run()
    data = res.recorded_phases.get("sweep")
    if data is None or res.state not in ("landed", "done"):
        raise RunIncomplete(f"the sweep did not complete: {res.message}")
    probe = sim.probe
    touch = float(probe.periodic_contact_gap_m)
    min_gap = float(sim.min_gap_m)
    step = max(1, round(1.0 / (sim.dt * req.record_rate_hz)))
    data = data[::step]
    cols = sweep_columns(
        data[:, kn.C_T],
        data[:, kn.C_REF],
        data[:, kn.C_Z],
        data[:, kn.C_DF],
        data[:, kn.C_U],
        req.omega_rad_s,
        req.detrend,
    )
    fig = curve_figures(cols, probe)

    meta: dict[str, object] = {
        "design": sim.design.name,
        "model": sim.model.label(),
        "seed": sim.config.seed,
        "omega_rad_s": req.omega_rad_s,
        "amplitude_m": req.amplitude_m,
        "range_m": req.peak_to_peak_m,
        "size_given_as": req.size_given_as,
        "cycles": req.cycles,
        "record_rate_hz": 1.0 / (sim.dt * step),
        "center_m": center,
        "detection_z_m": detection_z_m,
        "threshold_z_m": threshold_z_m,
        "start_time_s": started,
        "written": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "drift_removed": DRIFT_METHOD if req.detrend else "none",
        # the rate removed, under the key of the service's files: one reader for both
        "drift_removed_hz_per_s": detrend(cols["time_s"], cols["z_m"], cols["delta_f_hz"])[1] if req.detrend else 0.0,
        "touch_gap_m": touch,
        "min_true_gap_m": min_gap,
        "margin_m": min_gap - touch,
        **fig.header(),
        "source": "simulation (afm sweep)",
    }
    return SweepRun(
        text=write_sweep_csv(cols, meta),
        columns=cols,
        metadata=meta,
        figures=fig,
        center_m=center,
        touch_gap_m=touch,
        min_true_gap_m=min_gap,
        margin_m=min_gap - touch,
        state=res.state,
    )


def land_and_run_sweep(design, req: SweepRequest, config, model=None) -> SweepRun:
    """Land the tip on a new simulator (Protocol III steps 1-2), then :func:`run_sweep`.

    A request whose given ``center_m`` leaves the fine travel is refused
    before anything runs (``PlanError``); a landing or sweep that does
    not complete raises :class:`RunIncomplete`.
    """
    from afm.plans.runs import land  # here: runs imports this module
    from afm.simulation.engine import Simulator

    fine = design.actuator.limits.fine_travel_m
    if req.center_m is not None:
        sweep_center(req, None, fine)
    sim = Simulator(design, model, config)
    landing = land(sim)
    if landing.state != "landed":
        raise RunIncomplete(f"the landing did not complete: {landing.message}")
    return run_sweep(sim, req, landing.threshold_z, landing.detection_z)


# --- Fig. 19 ----------------------------------------------------------------------------------------------

#: the paper's three sizes (peak-to-peak ranges, m) and two angular frequencies (rad/s) of Fig. 19
FIG19_RANGES_M = (1e-6, 200e-9, 150e-9)
FIG19_OMEGAS_RAD_S = (0.5, 5.0)
_FIG19_COLORS = {1e-6: "tab:red", 200e-9: "black", 150e-9: "tab:blue"}


def threshold_point_z(h: Hysteresis, level_hz: float = -0.4) -> float:
    """Position where the approach branch mean first reaches ``level_hz`` (its lowest bin if it never does)."""
    app = h.approach_mean_hz
    ok = np.isfinite(app)
    hit = ok & (app <= level_hz)
    if hit.any():
        return float(h.bin_centers_m[np.argmax(hit)])
    return float(h.bin_centers_m[np.nanargmin(np.where(ok, app, np.inf))])


def fig19_figure(runs: list[SweepRun], path, level_hz: float = -0.4) -> None:
    """Delta-f (detrended) against z, approach and retract branches, one panel per angular frequency.

    Like the paper's Fig. 19: per panel the curves of the other sizes are
    shifted in z so that their ``level_hz`` point coincides with that of the
    largest sweep; every curve's label carries its branch separation in
    sigmas of its own free-space noise.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    omegas = sorted({float(r.metadata["omega_rad_s"]) for r in runs})
    fig, axes = plt.subplots(1, len(omegas), figsize=(5.5 * len(omegas), 4.5), squeeze=False)
    for ax, w in zip(axes[0], omegas, strict=True):
        group = sorted((r for r in runs if float(r.metadata["omega_rad_s"]) == w), key=lambda r: -r.metadata["range_m"])
        ref = threshold_point_z(group[0].hysteresis, level_hz)
        for r in group:
            h = r.hysteresis
            rng = float(r.metadata["range_m"])
            color = _FIG19_COLORS.get(rng)
            shift = ref - threshold_point_z(h, level_hz)
            z = (h.bin_centers_m + shift) * 1e6
            lbl = (
                f"{rng * 1e9:.0f} nm range: {h.separation_sigma:.1f} sigma ({h.separation_hz * 1e3:.0f} mHz; "
                f"PLL lag: {h.lag_separation_sigma:.1f})"
            )
            (line,) = ax.plot(z, h.approach_mean_hz, "-", color=color, lw=1.3, label=lbl)
            ax.plot(z, h.retract_mean_hz, "--", color=line.get_color(), lw=1.3)
        ax.axhline(level_hz, color="0.5", lw=0.8, ls=":")
        ax.set_xlabel("Z actuator position (um), shifted to the largest sweep's -0.4 Hz point")
        ax.set_ylabel("frequency shift, detrended (Hz)")
        ax.set_title(f"{w:g} rad/s: approach (solid), retract (dashed)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower left", fontsize=8, title="branch separation / free-space noise", title_fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
