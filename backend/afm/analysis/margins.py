"""Classical loop margins at the plant input, for many models at once.

The loop is broken at the actuator input: with the controller's feedback
path ``Kyu(s) = Cc (sI - Ac)^-1 Bcy + Dcy`` (positive-feedback convention) the
loop transfer in the usual negative-feedback sense is ``L = -Kyu G``. The
frequency response is evaluated in modal form; crossings are bracketed on a
log grid and refined by bisection on the exact response, so the result
matches :func:`control.stability_margins` (tested).

Lightly damped modes make ``|L|`` cross 1 several times. The phase margin
reported is the smallest angular distance of ``L`` from -1 over all gain
crossovers; the gain margin the smallest over all phase crossovers, in dB
(negative when a gain *decrease* destabilises).
"""

from __future__ import annotations

import numpy as np

from afm.model.controller import Controller
from afm.model.plant import ModelSet


def _loop_residues(models: ModelSet, ctl: Controller) -> tuple[np.ndarray, np.ndarray]:
    A, B, C = models.A, models.B, models.C
    g, n, _ = A.shape
    N = n + ctl.order
    Aol = np.zeros((g, N, N))
    Aol[:, :n, :n] = A
    Aol[:, n:, :n] = ctl.Bcy[:, 0][None, :, None] * C[:, 0, :][:, None, :]
    Aol[:, n:, n:] = ctl.Ac
    Bol = np.zeros((g, N))
    Bol[:, :n] = B[:, :, 0]
    Col = np.zeros((g, N))
    Col[:, :n] = -ctl.Dcy[0, 0] * C[:, 0, :]
    Col[:, n:] = -ctl.Cc[0]
    lam, V = np.linalg.eig(Aol)
    Vi = np.linalg.inv(V)
    res = np.einsum("gi,gij->gj", Col.astype(complex), V) * np.einsum("gij,gj->gi", Vi, Bol.astype(complex))
    return lam, res


def _eval(lam: np.ndarray, res: np.ndarray, omega: np.ndarray) -> np.ndarray:
    return np.sum(res / (1j * omega[..., None] - lam), axis=-1)


#: frequencies evaluated at once on a grid: the temporaries of every model's modes at 3000 frequencies
#: take some 50 MB each, memory the allocator gives back and takes anew from the system at every call;
#: on the development VM a page it takes anew costs several microseconds, and a design's analyses paid
#: 0.1-0.2 s each for it (at once or in blocks, each L(j omega) is computed alone: the same numbers)
_BLOCK_FREQUENCIES = 64


def _response(lam: np.ndarray, res: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """``L(j omega)`` of every model (``lam``, ``res``: its modes and residues) on the grid ``omega``."""
    out = np.empty((lam.shape[0], omega.size), dtype=complex)
    for start in range(0, omega.size, _BLOCK_FREQUENCIES):
        block = omega[start : start + _BLOCK_FREQUENCIES]
        out[:, start : start + block.size] = _eval(lam[:, None, :], res[:, None, :], block[None, :])
    return out


def _frequency_grid(omega) -> np.ndarray:
    omega = np.asarray(omega, dtype=float)
    if omega.ndim != 1:
        raise ValueError(f"omega must be a 1-D array of frequencies (rad/s), got shape {omega.shape}")
    return omega


def loop_frequency_response(models: ModelSet, ctl: Controller, omega: np.ndarray) -> np.ndarray:
    """``L(j omega)`` for every model, shape (g, len(omega))."""
    lam, res = _loop_residues(models, ctl)
    return _response(lam, res, _frequency_grid(omega))


def _bisect_all(f, lo: np.ndarray, hi: np.ndarray, iters: int = 40) -> np.ndarray:
    """Bisect every bracket ``[lo[k], hi[k]]`` of ``f`` (a value per bracket) at once, geometrically.

    Each bracket takes the steps it would take alone: the same midpoints, the same signs.
    """
    flo = f(lo)
    for _ in range(iters):
        mid = np.sqrt(lo * hi)
        fm = f(mid)
        same = np.sign(fm) == np.sign(flo)
        lo, flo, hi = np.where(same, mid, lo), np.where(same, fm, flo), np.where(same, hi, mid)
    return np.sqrt(lo * hi)


def stability_margins(
    models: ModelSet, ctl: Controller, omega: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gain margin (dB), phase margin (deg) and its crossover frequency (rad/s).

    Returns
    -------
    gm_db : ndarray (g,)
        ``inf`` when the phase never crosses -180 deg.
    pm_deg : ndarray (g,)
        NaN when ``|L|`` never crosses 1.
    wc_rad_s : ndarray (g,)
        Gain-crossover frequency of the reported phase margin.
    """
    omega = np.logspace(-1, 6.5, 3000) if omega is None else _frequency_grid(omega)
    lam, res = _loop_residues(models, ctl)
    L = _response(lam, res, omega)
    g = L.shape[0]
    gm = np.full(g, np.inf)
    pm = np.full(g, np.nan)
    wc = np.full(g, np.nan)
    # every crossing of every model is refined at once: phase crossings (Im L changes sign with
    # Re L < 0) and gain crossings (|L| crosses 1), each bracketed by two grid points
    phase_m, phase_j = np.nonzero((np.sign(L.imag[:, :-1]) != np.sign(L.imag[:, 1:])) & (L[:, :-1].real < 0))
    lmag = np.log(np.abs(L))
    gain_m, gain_j = np.nonzero(np.sign(lmag[:, :-1]) != np.sign(lmag[:, 1:]))

    def at(m: np.ndarray, w: np.ndarray) -> np.ndarray:
        return _eval(lam[m], res[m], w)

    if phase_m.size:
        w = _bisect_all(lambda x: at(phase_m, x).imag, omega[phase_j], omega[phase_j + 1])
        v = at(phase_m, w)
        for m, vk in zip(phase_m, v, strict=True):  # in frequency order: the first of equal margins stays
            if vk.real < 0:
                d = -20 * np.log10(abs(vk))
                if abs(d) < abs(gm[m]):
                    gm[m] = d
    if gain_m.size:
        # log |L| of each number alone: its sign decides the last steps, where |L| is 1 to the last bit, and
        # numpy's vectorised abs and log may round otherwise than the scalar ones (measured: five of the
        # paper design's 180 phase margins then moved in their 13th digit)
        w = _bisect_all(lambda x: np.array([np.log(abs(v)) for v in at(gain_m, x)]), omega[gain_j], omega[gain_j + 1])
        for m, vk, wk in zip(gain_m, at(gain_m, w), w, strict=True):
            pk = abs((np.degrees(np.angle(vk)) + 360.0) % 360.0 - 180.0)
            if np.isnan(pm[m]) or pk < pm[m]:
                pm[m], wc[m] = pk, wk
    return gm, pm, wc
