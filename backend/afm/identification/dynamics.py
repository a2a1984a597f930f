"""The actuator's dynamics from a small-signal record: frequency response, modes, delay (paper eq. 2).

The model fitted is the one the product designs on (:func:`afm.model.plant.actuator_model`),
with the delay exact and the record's zero-order hold included::

    H(jw) = e^{-jwT} ZOH(jw) sum_i c_i w_i^2 / (w_i^2 - w^2 + 2 j zeta_i w_i w)

``K = sum c_i`` is the small-signal static gain and ``c_i / K`` the modal
participations. The frequency response is estimated from the record with
Welch's averaged periodograms (``scipy.signal.csd``, ``welch``,
``coherence``: H1 = S_uz / S_uu), kept where the excitation is present and
coherent. The fit is a variable projection: for given delay, frequencies and
dampings the ``c_i`` are a linear least-squares solve, the rest a
``scipy.optimize.least_squares`` on the relative complex error, started from
the resonance peaks and a scan of the delay (the phase wraps every
``2 pi / w_max`` of delay: a local search alone finds the wrong one).
Confidence intervals: the Jacobian of the final full fit (95 %, normal
approximation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import optimize, signal

from afm.identification.records import IdentificationError, Record

#: coherence under which a frequency bin is noise, not the actuator
MIN_COHERENCE = 0.9
#: an excited bin carries at least this fraction of the record's largest input power density
MIN_EXCITATION = 1e-3
#: fewest usable bins for a fit (a few per mode parameter)
MIN_BINS = 40
#: the delays the scan tries before the local search (s)
DELAY_SCAN_S = np.arange(0.0, 1.0e-3, 2e-6)


@dataclass(frozen=True)
class FrequencyResponse:
    """An estimated frequency response: bins that are excited and coherent."""

    frequency_hz: np.ndarray
    response_m_per_v: np.ndarray  # complex
    coherence: np.ndarray
    band_hz: tuple[float, float]


@dataclass(frozen=True)
class ModeFit:
    frequency_hz: float
    frequency_ci_hz: float
    damping_ratio: float
    damping_ci: float
    participation: float
    participation_ci: float


@dataclass(frozen=True)
class DynamicsFit:
    """What one dynamics record says about its stage (values with their 95 % half-widths)."""

    record: str
    stage: str
    modes: list[ModeFit]
    static_gain_m_per_v: float
    static_gain_ci: float
    delay_s: float
    delay_ci_s: float
    residual_rms: float  # relative complex error over the bins used
    response: FrequencyResponse
    fitted_m_per_v: np.ndarray  # the model on the bins of ``response``

    @property
    def fundamental_hz(self) -> float:
        return self.modes[0].frequency_hz


def frequency_response(rec: Record, *, segment_s: float | None = None) -> FrequencyResponse:
    """H1 estimate of position over voltage, on the bins that are excited and coherent.

    Raises
    ------
    IdentificationError
        Too few usable bins: too little excitation, or too much noise.
    """
    fs = rec.sample_rate_hz
    nper = int(min(len(rec) // 8, (segment_s or 0.05) * fs))
    if nper < 64:
        raise IdentificationError(f"record {rec.path} is too short for a frequency response ({len(rec)} samples)")
    kw = {"fs": fs, "nperseg": nper, "detrend": "linear"}
    f, s_uu = signal.welch(rec.u_v, **kw)
    _, s_uz = signal.csd(rec.u_v, rec.z_m, **kw)
    _, coh = signal.coherence(rec.u_v, rec.z_m, **kw)
    excited = s_uu > MIN_EXCITATION * s_uu[1:].max()
    keep = excited & (coh > MIN_COHERENCE) & (f > 0)
    if np.count_nonzero(keep) < MIN_BINS:
        raise IdentificationError(
            f"record {rec.path}: only {np.count_nonzero(keep)} frequency bins are excited and coherent "
            f"(coherence > {MIN_COHERENCE}, {np.count_nonzero(excited & (f > 0))} excited): too little "
            f"excitation or too much noise; at least {MIN_BINS} are needed"
        )
    fk = f[keep]
    return FrequencyResponse(fk, s_uz[keep] / s_uu[keep], coh[keep], (float(fk.min()), float(fk.max())))


def _basis(w: np.ndarray, wn: np.ndarray, zeta: np.ndarray, delay: float, dt: float) -> np.ndarray:
    """Columns e^{-jwT} ZOH(jw) w_i^2 / (w_i^2 - w^2 + 2 j zeta_i w_i w): the response per unit of c_i."""
    zoh = np.exp(-0.5j * w * dt) * np.sinc(w * dt / (2 * np.pi))
    modal = wn**2 / (wn**2 - w[:, None] ** 2 + 2j * zeta * wn * w[:, None])
    return (np.exp(-1j * w * delay) * zoh)[:, None] * modal


def _solve_c(basis: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The participations c (real) minimising the relative error, and the residual (stacked real, imag)."""
    wgt = 1.0 / np.abs(h)
    a = basis * wgt[:, None]
    b = h * wgt
    a_ri = np.vstack([a.real, a.imag])
    b_ri = np.concatenate([b.real, b.imag])
    c, *_ = np.linalg.lstsq(a_ri, b_ri, rcond=None)
    return c, a_ri @ c - b_ri


def _peaks(fr: FrequencyResponse, n_modes: int, path: str) -> np.ndarray:
    """Starting frequencies: the ``n_modes`` most prominent resonance peaks of |H|, in increasing order."""
    mag = np.log(np.abs(fr.response_m_per_v))
    idx, props = signal.find_peaks(mag, prominence=0.1)
    if idx.size < n_modes:
        raise IdentificationError(
            f"record {path}: {idx.size} resonance peak(s) in the excited band "
            f"{fr.band_hz[0]:.0f}-{fr.band_hz[1]:.0f} Hz, {n_modes} modes asked: a mode outside the band cannot be "
            "identified (excite higher, or fit fewer modes with --modes)"
        )
    best = idx[np.argsort(props["prominences"])[::-1][:n_modes]]
    return np.sort(fr.frequency_hz[best])


def fit_dynamics(rec: Record, n_modes: int = 3) -> DynamicsFit:
    """Fit the modes, the small-signal gain and the delay of one dynamics record.

    Raises
    ------
    IdentificationError
        Not a dynamics record, too little excitation, fewer resonances in the
        band than modes asked, or a fit that does not converge to a stable,
        positive model.
    """
    if rec.experiment != "dynamics":
        raise IdentificationError(f"record {rec.path} is a {rec.experiment} record, not a dynamics one")
    fr = frequency_response(rec)
    w = 2 * np.pi * fr.frequency_hz
    h = fr.response_m_per_v
    dt = rec.dt_s
    wn0 = 2 * np.pi * _peaks(fr, n_modes, rec.path)
    zeta0 = np.full(n_modes, 0.02)
    # the delay first, on the starting modes: the cost is periodic in it, a local search alone would stay in a
    # wrong period
    scan = [np.sum(_solve_c(_basis(w, wn0, zeta0, d, dt), h)[1] ** 2) for d in DELAY_SCAN_S]
    delay0 = float(DELAY_SCAN_S[int(np.argmin(scan))])

    def residual(theta: np.ndarray) -> np.ndarray:
        delay, wn, zeta = theta[0] * 1e-3, np.exp(theta[1 : 1 + n_modes]), np.exp(theta[1 + n_modes :])
        return _solve_c(_basis(w, wn, zeta, delay, dt), h)[1]

    theta0 = np.concatenate([[delay0 * 1e3], np.log(wn0), np.log(zeta0)])
    sol = optimize.least_squares(residual, theta0, method="lm", x_scale="jac")
    delay, wn, zeta = sol.x[0] * 1e-3, np.exp(sol.x[1 : 1 + n_modes]), np.exp(sol.x[1 + n_modes :])
    c, res = _solve_c(_basis(w, wn, zeta, delay, dt), h)
    k = float(c.sum())
    if not (sol.success and k > 0 and np.all(c > 0) and np.all(zeta < 1)):
        raise IdentificationError(
            f"record {rec.path}: the fit did not give a physical model (gain {k:.3g} m/V, participations "
            f"{np.round(c / k, 3).tolist() if k else c.tolist()}, damping {np.round(zeta, 4).tolist()}): "
            "check the record's excitation band and the number of modes"
        )
    order = np.argsort(wn)
    wn, zeta, c = wn[order], zeta[order], c[order]
    ci = _confidence(w, h, dt, delay, wn, zeta, c)
    p = c / k
    modes = [
        ModeFit(
            float(wn[i] / (2 * np.pi)), ci["wn"][i] / (2 * np.pi), float(zeta[i]), ci["zeta"][i],
            float(p[i]), ci["c"][i] / k,
        )
        for i in range(n_modes)
    ]  # fmt: skip
    fitted = _basis(w, wn, zeta, delay, dt) @ c
    return DynamicsFit(
        rec.path, rec.stage, modes, k, ci["k"], float(delay), ci["delay"],
        float(np.sqrt(np.mean(res**2))), fr, fitted,
    )  # fmt: skip


def _confidence(w, h, dt, delay, wn, zeta, c) -> dict:
    """95 % half-widths from the Jacobian of the full (nonlinear and linear parameters) relative residual."""
    n = wn.size
    wgt = 1.0 / np.abs(h)

    def full(theta: np.ndarray) -> np.ndarray:
        d, wn_, z_, c_ = theta[0], theta[1 : 1 + n], theta[1 + n : 1 + 2 * n], theta[1 + 2 * n :]
        e = (_basis(w, wn_, z_, d, dt) @ c_ - h) * wgt
        return np.concatenate([e.real, e.imag])

    theta = np.concatenate([[delay], wn, zeta, c])
    scale = np.abs(theta) + 1e-12
    jac = optimize.approx_fprime(theta, full, 1e-7 * scale)
    r = full(theta)
    dof = max(r.size - theta.size, 1)
    s2 = float(r @ r) / dof
    try:
        cov = np.linalg.inv(jac.T @ jac) * s2
    except np.linalg.LinAlgError:
        cov = np.full((theta.size, theta.size), np.inf)
    half = 1.96 * np.sqrt(np.abs(np.diag(cov)))
    # the static gain K = sum c: its variance is the sum of the c block of the covariance
    cc = cov[1 + 2 * n :, 1 + 2 * n :]
    return {
        "delay": float(half[0]), "wn": half[1 : 1 + n].tolist(), "zeta": half[1 + n : 1 + 2 * n].tolist(),
        "c": half[1 + 2 * n :].tolist(), "k": float(1.96 * np.sqrt(abs(cc.sum()))),
    }  # fmt: skip
