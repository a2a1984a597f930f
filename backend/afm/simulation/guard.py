"""The crash guard: safety rules that hold whatever the plan, aware of the PLL's lag.

The paper's landing stops on the *measured* Delta-f reaching the contact
threshold (-0.4 Hz). The measurement trails the true frequency shift by the
PLL's lag (17.5 ms for the bundled probe), so a rule on the measured value
alone protects only a tip that moves slowly: driven at a few um/s, the true
curve's well passes before the measured value gets there, and a plan without
its contact exit (or with a wrong one) drove every tip into the sample. The
rules here do not depend on the plan. They live in the compiled loop
(:mod:`afm.simulation.kernel`, parameters ``gfp``) and act in the sample in
which they hold; ``docs/crash-guard.md`` has them with their numbers.

1. **The true Delta-f, estimated.** A steady-state Kalman filter on the PLL's
   own model (:func:`delta_f_estimator`) estimates the *true* Delta-f from
   the measured one, ignoring a reading no frequency shift can produce.
2. **Slow entry into unexplored ground.** Beyond the deepest position the tip
   has reached since the gap last changed (a coarse step, a trip, a sensor
   fault), the reference may not lead the tip toward the sample faster than
   the explore speed (one per controller: controller 1 stops far slower), and
   once the probe feels the sample (the estimate at the detection level) not
   faster than the final speed: no Delta-f measurement can warn of what the
   PLL has not seen yet, so speed times lag must stay inside the distances the
   rules need. Within the explored range the plan moves as it asks (a sweep at
   5 rad/s goes down to the depth the landing found, at full speed).
3. **Freeze.** At an estimated Delta-f two estimate sigmas beyond the contact
   threshold nothing deeper than the present position may be explored until
   the probe has been back in free space: a plan that asks for more is held.
4. **Trip.** Beyond the threshold by as much as the stop allows (the gap
   where twice the final approach during the estimate's latency is left
   before touching; at least five sigmas) the loop retracts (a safety trip,
   like the crash limit). Both levels move up by the drift the probe file
   allows since Delta-f was last zeroed.
5. **Repulsion in every phase.** Once the probe has felt the sample, an
   estimated Delta-f at or above +0.5 Hz trips: only hard contact makes
   Delta-f positive there.
6. **No coarse step into a sample the probe has felt** (checked by
   :meth:`afm.simulation.engine.Simulator.coarse_step`).

References
----------
Cailliez et al. (2021), Sections VI-B2 (Protocol II) and VII-A: the -0.4 Hz
contact threshold on the measured Delta-f. Kalman filter: B. D. O. Anderson,
J. B. Moore, *Optimal Filtering*, Prentice-Hall (1979), ch. 4 (steady-state
filter from the discrete algebraic Riccati equation).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from afm.simulation import kernel as kn
from afm.simulation.probe import CurveLandmarks, DeltaFTable, ProbeParams

#: relative measurement noise of the filter's model: the PLL output is read as a number, not a noisy sensor
_READOUT_NOISE_HZ = 1e-4


@dataclass(frozen=True)
class DeltaFEstimator:
    """Steady-state Kalman filter of the true Delta-f behind a linear PLL model.

    The filter's state is ``s = [x_pll, d, d']``: the PLL's states, the true
    Delta-f and its rate of change (an integrated random walk). Per sample,
    with the measured Delta-f ``y``: ``s <- s + K (y - H s)`` (the estimate is
    ``s[index]``), then ``s <- A s`` (the prediction for the next sample).

    Attributes
    ----------
    A : ndarray, shape (m, m)
    K : ndarray, shape (m,)
    H : ndarray, shape (m,)
    index : int
        Position of the true Delta-f in the state.
    noise_hz : float
        Standard deviation of the estimate in free space (the PLL's noise seen
        through the filter), Hz.
    latency_s : float
        Time for the estimate to reach half of a step of the true Delta-f, s
        (the measured Delta-f takes ``ln 2`` PLL time constants).
    """

    A: np.ndarray
    K: np.ndarray
    H: np.ndarray
    index: int
    noise_hz: float
    latency_s: float


def _filter(phi, gam, c, dt, w_std, q):
    """Augmented model and steady-state gain for process intensity ``q`` of ``d''``."""
    n = phi.shape[0]
    m = n + 2
    A = np.zeros((m, m))
    A[:n, :n] = phi
    A[:n, n] = gam
    A[:n, n + 1] = dt * gam
    A[n, n] = 1.0
    A[n, n + 1] = dt
    A[n + 1, n + 1] = 1.0
    H = np.zeros(m)
    H[:n] = c
    G = np.zeros((m, 2))
    G[:n, 0] = gam * w_std
    G[n + 1, 1] = math.sqrt(q)
    Q = G @ G.T
    R = np.array([[_READOUT_NOISE_HZ**2]])
    P = scipy.linalg.solve_discrete_are(A.T, H[:, None], Q, R)
    K = P @ H / (H @ P @ H + R[0, 0])
    return A, K, H


def _joint(phi, gam, c, A, K, H):
    """The PLL and the filter as one system driven by the PLL's input (predicted filter state ``p``)."""
    n, m = phi.shape[0], A.shape[0]
    # plant x_k = phi x_{k-1} + gam w_k, y_k = c x_k; filter e_k = p_k + K (y_k - H p_k), p_{k+1} = A e_k
    I_KH = np.eye(m) - np.outer(K, H)
    F = np.zeros((n + m, n + m))
    F[:n, :n] = phi
    F[n:, :n] = A @ np.outer(K, c) @ phi
    F[n:, n:] = A @ I_KH
    g = np.concatenate([gam, A @ K * (c @ gam)])
    # estimate_k = [K[i] c phi | I_KH[i]] [x_{k-1}; p_k] + K[i] c gam w_k
    i = n
    row = np.concatenate([K[i] * (c @ phi), I_KH[i]])
    return F, g, row, K[i] * (c @ gam)


def _noise(phi, gam, c, A, K, H, w_std):
    """Std of the estimate for white noise of std ``w_std`` at the PLL input (discrete Lyapunov equation)."""
    F, g, row, d = _joint(phi, gam, c, A, K, H)
    if np.max(np.abs(np.linalg.eigvals(F))) >= 1.0:
        return math.inf
    S = scipy.linalg.solve_discrete_lyapunov(F, np.outer(g, g))
    return float(math.sqrt(max(row @ S @ row + d * d, 0.0))) * w_std


def _latency(phi, gam, c, A, K, H, dt):
    """Time for the estimate to reach half of a unit step of the true Delta-f, s."""
    F, g, row, d = _joint(phi, gam, c, A, K, H)
    z = np.zeros(F.shape[0])
    for k in range(1, 200_000):
        if row @ z + d >= 0.5:
            return k * dt
        z = F @ z + g
    return math.inf


def delta_f_estimator(
    phi: np.ndarray, gam: np.ndarray, c: np.ndarray, dt_s: float, input_noise_std_hz: float, noise_hz: float
) -> DeltaFEstimator:
    """The fastest steady-state Kalman filter whose free-space noise is ``noise_hz``.

    Parameters
    ----------
    phi, gam, c : ndarray
        Discrete PLL model per sample: ``x_k = phi x_{k-1} + gam d_k``,
        measured ``y_k = c x_k`` (``d`` the true Delta-f plus the PLL's input
        noise).
    dt_s : float
        Sample period, s.
    input_noise_std_hz : float
        Std of the white noise at the PLL input per sample, Hz.
    noise_hz : float
        Wanted std of the estimate in free space, Hz: the filter's bandwidth
        is raised until its noise reaches it (a faster estimate is a noisier
        one).

    Returns
    -------
    DeltaFEstimator

    Examples
    --------
    >>> a = 1 - math.exp(-2 * math.pi * 10 * 2e-5)
    >>> w = 0.02 * math.sqrt((2 - a) / a)
    >>> est = delta_f_estimator(np.array([[1 - a]]), np.array([a]), np.array([1.0]), 2e-5, w, 0.04)
    >>> round(est.noise_hz, 3), est.latency_s < 0.5 * 15.9e-3 * math.log(2)
    (0.04, True)
    """
    phi = np.atleast_2d(np.asarray(phi, dtype=float))
    gam = np.asarray(gam, dtype=float).ravel()
    c = np.asarray(c, dtype=float).ravel()
    if not (phi.shape[0] == phi.shape[1] == gam.size == c.size):
        raise ValueError(f"PLL model shapes disagree: phi {phi.shape}, gam {gam.shape}, c {c.shape}")
    if not (input_noise_std_hz > 0 and noise_hz > 0):
        raise ValueError("the PLL input noise and the wanted estimate noise must be positive")
    lo, hi = -40.0, 20.0  # log10 of the process intensity q of d'' (Hz^2 / s^2 per sample)
    best = None
    with warnings.catch_warnings():
        # the PLL output is read almost exactly (tiny R): the Riccati solver warns about a conditioning it handles
        warnings.simplefilter("ignore", scipy.linalg.LinAlgWarning)
        while hi - lo > 0.005:
            mid = 0.5 * (lo + hi)
            A, K, H = _filter(phi, gam, c, dt_s, input_noise_std_hz, 10.0**mid)
            if _noise(phi, gam, c, A, K, H, input_noise_std_hz) <= noise_hz:
                best = (A, K, H)
                lo = mid
            else:
                hi = mid
        if best is None:
            raise ValueError(f"no estimator is as quiet as {noise_hz} Hz")
        A, K, H = best
        sd = _noise(phi, gam, c, A, K, H, input_noise_std_hz)
    lat = _latency(phi, gam, c, A, K, H, dt_s)
    return DeltaFEstimator(A=A, K=K, H=H, index=phi.shape[0], noise_hz=sd, latency_s=lat)


@dataclass(frozen=True)
class CrashGuard:
    """The plan-independent crash guard, its numbers and their reasons.

    Every gap is a true tip-sample gap on the probe's static curve (the file's
    landmarks, :func:`afm.simulation.probe.curve_landmarks`).

    Attributes
    ----------
    touch_gap_m : float
        ``A + a0``: below it the oscillating tip touches the sample.
    threshold_gap_m, detection_gap_m : float
        Where the static curve reaches the contact threshold and the
        detection level.
    freeze_gap_m, freeze_hz : float
        Rule 3's level, ``contact_threshold_hz - 2 sigma`` of the estimate, and
        where the static curve has it: a normal landing stops on the measured
        threshold before (the estimate's noise only makes the freeze come
        early, on the safe side).
    guard_gap_m, guard_hz : float
        Rule 4's level and its gap: as far beyond the contact threshold as the
        stop allows, the gap where :attr:`guard_stop_factor` times the final
        approach during the estimate's latency is left before touching, and
        at least :attr:`guard_min_sigmas` estimate sigmas beyond the
        threshold (a probe whose curve puts that level within one such
        approach of touching is refused). Every estimate sigma further is
        fewer false trips of a normal landing, whose true Delta-f ends near
        the freeze level: on the bundled probe a guard at -0.545 Hz (near 5
        sigmas) false-tripped 1 live-like Protocol III landing in 2000, the
        level from the stop (-0.573 Hz, 5.8 sigmas) none of 2000
        (:mod:`afm.studies.landings`, ``docs/crash-guard.md``).
    estimator : DeltaFEstimator
        Tuned to 1.5 times the PLL's output noise
        (:attr:`estimate_noise_factor`): quieter is slower.
    final_speed_m_per_s : float
        Rule 2 once the probe feels the sample: the landing stops on the
        measured threshold, which trails the true curve by the PLL lag
        ``tau``; at speed v the tip is ``v tau`` deeper than the threshold gap
        when it is seen. The speed at which that is an eighth of the
        threshold-to-touch distance: ``(threshold_gap - touch_gap) / (8 tau)``
        (the rest is for the estimate's noise and controller 2's dither of
        +-1.5 nm on the 5 nm encoder).
    explore_speed_m_per_s : tuple of float
        Rule 2 before the probe has felt anything, for c1 and c2: the estimate
        must see the detection level, and the online controller stop the tip,
        before it has covered half the way from the detection gap to the
        threshold gap: ``(detection_gap - threshold_gap) / (2 (latency +
        engage_hold_s + settling / 3))``.
    lead_s : tuple of float
        How far, in time at the allowed speed, the reference may lead the
        measured position (c1, c2): about a third of each controller's
        settling time, its closed-loop time constant, so that the stage, which
        follows its reference with that lag, moves at about the allowed speed
        and stops when the reference stops.
    engage_hold_s, release_s : float
        The estimate at or below the detection level for 2 ms engages the
        final speed (a noise excursion only slows the tip: harmless); above
        half the detection level for 50 ms (three PLL time constants)
        releases it.
    explored_decay_m_per_s : float
        The explored range shrinks by this much per second: a bound on the
        thermal drift of the gap toward the tip, 0.1 nm/s (a temperature-
        stabilised AFM head; the simulated plant drifts by at most 0.05 nm/s).
        A drift faster than that is met by the freeze and the guard levels.
    repulsion_hz : float
        Rule 5's level (the force-control repulsion level of
        :class:`afm.simulation.engine.SensorSupervision`).
    explored_margin_m, lead_min_m : float
        Half an encoder step taken off what the filtered reading says was
        explored (its quantisation); two encoder steps the reference may always
        lead by (less would stall the tip on one encoder count).
    drift_hz_per_s : float
        The probe file's Delta-f drift rate: the allowance per second since the
        last zero added to the freeze and trip levels.
    innovation_max_hz, resync_samples : float, int
        A reading farther from the estimator's prediction than twice what a
        step of twice the VCO span moves the PLL's output in one sample is an
        outlier (a glitch; the estimate ignores it); 20 in a row are a lasting
        step (a re-locked PLL): the estimate restarts at lock on the reading.
    freeze_s : float
        How long the estimate must stay at the freeze level: 1 ms.
    guard_min_sigmas, guard_stop_factor : float
        The least distance of the guard level beyond the threshold (estimate
        sigmas) and the stop's margin (see :attr:`guard_hz`).
    """

    touch_gap_m: float
    threshold_gap_m: float
    detection_gap_m: float
    freeze_gap_m: float
    freeze_hz: float
    guard_gap_m: float
    guard_hz: float
    threshold_hz: float
    detection_hz: float
    estimator: DeltaFEstimator
    final_speed_m_per_s: float
    explore_speed_m_per_s: tuple[float, float]
    lead_s: tuple[float, float]
    pll_lag_s: float
    explored_margin_m: float = 2.5e-9
    lead_min_m: float = 10e-9
    drift_hz_per_s: float = 0.0
    innovation_max_hz: float = 0.1
    resync_samples: int = 20
    freeze_s: float = 1e-3
    engage_hold_s: float = 2e-3
    release_s: float = 0.05
    explored_decay_m_per_s: float = 1e-10
    repulsion_hz: float = 0.5
    estimate_noise_factor: float = 1.5
    guard_min_sigmas: float = 5.0
    guard_stop_factor: float = 2.0

    @classmethod
    def for_probe(
        cls,
        probe: ProbeParams,
        marks: CurveLandmarks,
        table: DeltaFTable,
        pll: tuple[np.ndarray, np.ndarray, np.ndarray],
        input_noise_std_hz: float,
        dt_s: float,
        settling_s: tuple[float, float],
        encoder_resolution_m: float = 5e-9,
        repulsion_hz: float = 0.5,
    ) -> CrashGuard:
        """Derive the guard from the probe's curve, its PLL and the controllers' settling times.

        Raises
        ------
        ValueError
            The probe's curve leaves the guard no room: the guard level would
            be within 5 estimate sigmas of the contact threshold.
        """
        touch = probe.periodic_contact_gap_m
        thr, det = marks.contact_threshold_gap_m, marks.detection_gap_m
        if not (math.isfinite(thr) and math.isfinite(det) and det > thr > touch):
            raise ValueError(
                f"{probe.name}: the curve must reach detection and threshold above the touch gap "
                f"({det=}, {thr=}, {touch=})"
            )
        factor = cls.estimate_noise_factor
        w = input_noise_std_hz if input_noise_std_hz > 0 else 1e-6
        est = delta_f_estimator(*pll, dt_s, w, max(factor * probe.noise_hz_rms, 1e-4))
        freeze_hz = probe.contact_threshold_hz - 2 * est.noise_hz
        least_hz = probe.contact_threshold_hz - cls.guard_min_sigmas * est.noise_hz
        lag = probe.pll_time_constant_s
        final = (thr - touch) / (8 * lag)
        hold = cls.engage_hold_s
        explore = tuple((det - thr) / (2 * (est.latency_s + hold + s / 3)) for s in settling_s)
        reach = final * est.latency_s
        least_gap = _gap_of(table, least_hz, touch, thr)
        if not least_gap - reach > touch:
            raise ValueError(
                f"{probe.name}: the guard level {least_hz:.3f} Hz ({cls.guard_min_sigmas:g} estimate sigmas below the "
                f"contact threshold) is at {least_gap * 1e9:.2f} nm, within {reach * 1e9:.2f} nm (the final approach "
                f"during the estimate's latency) of touching at {touch * 1e9:.2f} nm: the curve leaves no room for "
                "the guard"
            )
        # as far beyond the threshold as the stop allows (fewer false trips of a normal landing): where twice the
        # final approach during the estimate's latency is left before touching, but never shallower than the least
        guard_hz = min(least_hz, _level_at(table, touch + cls.guard_stop_factor * reach))
        freeze_gap, guard_gap = _gap_of(table, freeze_hz, touch, thr), _gap_of(table, guard_hz, touch, thr)
        return cls(
            touch_gap_m=touch,
            threshold_gap_m=thr,
            detection_gap_m=det,
            freeze_gap_m=freeze_gap,
            freeze_hz=freeze_hz,
            guard_gap_m=guard_gap,
            guard_hz=guard_hz,
            threshold_hz=probe.contact_threshold_hz,
            detection_hz=probe.detection_hz,
            estimator=est,
            final_speed_m_per_s=final,
            explore_speed_m_per_s=(max(explore[0], final), max(explore[1], final)),
            lead_s=(settling_s[0] / 3, settling_s[1] / 3),
            pll_lag_s=lag,
            explored_margin_m=0.5 * encoder_resolution_m,
            lead_min_m=2.0 * encoder_resolution_m,
            drift_hz_per_s=abs(probe.drift_hz_per_s),
            innovation_max_hz=2.0 * 2.0 * probe.delta_f_span_hz * _max_output_step(*pll),
            repulsion_hz=repulsion_hz,
        )

    def vector(self, enabled: bool = True) -> np.ndarray:
        """The guard's numbers as the compiled loop reads them (``gfp``)."""
        out = np.zeros(kn.N_GFP)
        out[kn.G_ON] = 1.0 if enabled else 0.0
        out[kn.G_GUARD_HZ] = self.guard_hz
        out[kn.G_DETECT_HZ] = self.detection_hz
        out[kn.G_THRESHOLD_HZ] = self.threshold_hz
        out[kn.G_FREEZE_HZ] = self.freeze_hz
        out[kn.G_FREEZE_S] = self.freeze_s
        out[kn.G_V_EXPLORE_C1], out[kn.G_V_EXPLORE_C2] = self.explore_speed_m_per_s
        out[kn.G_V_FINAL] = self.final_speed_m_per_s
        out[kn.G_LEAD_C1], out[kn.G_LEAD_C2] = self.lead_s
        out[kn.G_ENGAGE_S] = self.engage_hold_s
        out[kn.G_RELEASE_S] = self.release_s
        out[kn.G_DECAY] = self.explored_decay_m_per_s
        out[kn.G_REPULSION_HZ] = self.repulsion_hz
        out[kn.G_EST_I] = self.estimator.index
        out[kn.G_EXPLORED_MARGIN_M] = self.explored_margin_m
        out[kn.G_LEAD_MIN_M] = self.lead_min_m
        out[kn.G_DRIFT_HZ_PER_S] = self.drift_hz_per_s
        out[kn.G_INNOV_MAX_HZ] = self.innovation_max_hz
        out[kn.G_RESYNC_N] = self.resync_samples
        return out

    def describe(self) -> dict[str, float]:
        """The guard's numbers, SI, for summaries and the service."""
        return {
            "touch_gap_m": self.touch_gap_m,
            "threshold_gap_m": self.threshold_gap_m,
            "freeze_hz": self.freeze_hz,
            "freeze_gap_m": self.freeze_gap_m,
            "guard_hz": self.guard_hz,
            "guard_gap_m": self.guard_gap_m,
            "estimate_noise_hz": self.estimator.noise_hz,
            "estimate_latency_s": self.estimator.latency_s,
            "explore_speed_c1_m_per_s": self.explore_speed_m_per_s[0],
            "explore_speed_c2_m_per_s": self.explore_speed_m_per_s[1],
            "final_speed_m_per_s": self.final_speed_m_per_s,
        }


def _max_output_step(phi: np.ndarray, gam: np.ndarray, c: np.ndarray) -> float:
    """Largest one-sample change of the PLL's output after a unit step of the true Delta-f."""
    x = np.zeros(phi.shape[0])
    y_prev, worst = 0.0, 0.0
    for _ in range(20_000):
        x = phi @ x + gam
        y = float(c @ x)
        worst = max(worst, abs(y - y_prev))
        y_prev = y
    return worst


def _level_at(table: DeltaFTable, gap_m: float) -> float:
    """The static curve's Delta-f at ``gap_m`` (Hz)."""
    return float(np.interp(gap_m, table.gaps_m, table.values_hz))


def _gap_of(table: DeltaFTable, level_hz: float, touch: float, thr: float) -> float:
    """Gap between the touch gap and the threshold gap where the static curve has ``level_hz`` (monotonic there)."""
    gaps = table.gaps_m
    sel = (gaps >= touch) & (gaps <= thr)
    g, v = gaps[sel], table.values_hz[sel]
    if not v[0] <= level_hz <= v[-1]:
        return touch
    return float(np.interp(level_hz, v, g))
