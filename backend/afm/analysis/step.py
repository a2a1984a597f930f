"""Exact step analysis of many closed loops at once.

For a stable closed loop ``s' = A s + B r`` the step response is, in modal
coordinates, ``s(t) = sum_i v_i b_i (exp(lambda_i t) - 1) / lambda_i``: exact
at every sample instant (no integration error). The kernel advances
``exp(lambda_i t_k)`` by one complex multiplication per mode and sample and
reduces each response to its metrics on the fly, so 90 closed loops of order
12 over 4000 samples cost about 20 ms. Models whose eigenvectors are too
ill-conditioned for the modal form (checked against the exact DC gain and
initial slope) fall back to exact discretisation by the matrix exponential.

Settling time is the first instant after which the output stays within the
band (5 % of the step by default, the paper's convention) until the end of
the horizon; a loop still outside the band at the horizon has not settled
(``inf``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import scipy.linalg

from afm.analysis.closed_loop import ClosedLoopStack, stack_closed_loops
from afm.model.controller import Controller
from afm.model.plant import ModelSet

# Below this squared magnitude a mode has decayed to nothing: flush it to zero
# instead of letting it underflow into denormals (which are ~100x slower).
_FLUSH = 1e-60


@numba.njit(cache=True)
def _modal_metrics(lam, ry, ru, du, dt, n_steps, band):  # pragma: no cover - compiled
    g, n = lam.shape
    ymax = np.zeros(g)
    last = np.full(g, -1, dtype=np.int64)
    yend = np.zeros(g)
    umax = np.zeros(g)
    pr = np.empty(n)
    pi = np.empty(n)
    for m in range(g):
        zr = np.empty(n)
        zi = np.empty(n)
        y0 = 0.0
        u0 = du[m]
        for i in range(n):
            z = np.exp(lam[m, i] * dt)
            zr[i] = z.real
            zi[i] = z.imag
            pr[i] = 1.0
            pi[i] = 0.0
            y0 -= ry[m, i].real
            u0 -= ru[m, i].real
        ym = 0.0
        um = abs(du[m])
        lo = -1
        y = 0.0
        for k in range(n_steps + 1):
            y = y0
            u = u0
            for i in range(n):
                a = pr[i]
                b = pi[i]
                y += ry[m, i].real * a - ry[m, i].imag * b
                u += ru[m, i].real * a - ru[m, i].imag * b
                a2 = a * zr[i] - b * zi[i]
                b2 = a * zi[i] + b * zr[i]
                if a2 * a2 + b2 * b2 < _FLUSH:
                    a2 = 0.0
                    b2 = 0.0
                pr[i] = a2
                pi[i] = b2
            if y > ym:
                ym = y
            au = abs(u)
            if au > um:
                um = au
            if abs(y - 1.0) > band:
                lo = k
        ymax[m] = ym
        last[m] = lo
        yend[m] = y
        umax[m] = um
    return ymax, last, yend, umax


@numba.njit(cache=True)
def _modal_responses(lam, ry, ru, du, dt, n_steps):  # pragma: no cover - compiled
    g, n = lam.shape
    Y = np.empty((g, n_steps + 1))
    U = np.empty((g, n_steps + 1))
    for m in range(g):
        for k in range(n_steps + 1):
            y = 0.0
            u = du[m]
            t = k * dt
            for i in range(n):
                e = np.exp(lam[m, i] * t) - 1.0
                y += (ry[m, i] * e).real
                u += (ru[m, i] * e).real
            Y[m, k] = y
            U[m, k] = u
    return Y, U


@dataclass(frozen=True)
class StepAnalysis:
    """Step metrics of each closed loop (arrays of length g).

    ``overshoot_pct``, ``settling_time_s`` (``inf``: not settled in the
    horizon), ``static_error`` (``|1 - DC gain|``, exact), ``peak_u_v`` (for
    a step of ``step_m``) are NaN for unstable loops. ``poles`` is (g, N).
    """

    stable: np.ndarray
    max_real_pole: np.ndarray
    overshoot_pct: np.ndarray
    settling_time_s: np.ndarray
    static_error: np.ndarray
    peak_u_v: np.ndarray
    poles: np.ndarray
    step_m: float
    band: float
    horizon_s: float

    @property
    def n_models(self) -> int:
        return self.stable.size

    @property
    def n_stable(self) -> int:
        return int(self.stable.sum())


def _modal_data(stack: ClosedLoopStack):
    lam, V = np.linalg.eig(stack.A)
    Vi = np.linalg.inv(V)
    b = np.einsum("gij,gj->gi", Vi, stack.B.astype(complex))
    cy = np.einsum("gi,gij->gj", stack.Cy.astype(complex), V)
    cu = np.einsum("gi,gij->gj", stack.Cu.astype(complex), V)
    return lam, cy * b / lam, cu * b / lam


def _dc_gain(stack: ClosedLoopStack) -> np.ndarray:
    """The exact DC gain from r to y of every (stable) closed loop: ``-Cy A^-1 B``."""
    return -np.einsum("gi,gi->g", stack.Cy, np.linalg.solve(stack.A, stack.B[:, :, None])[:, :, 0])


def _modal_ok(stack: ClosedLoopStack, lam, ry, dc: np.ndarray) -> np.ndarray:
    """Check the modal form against the exact DC gain ``dc`` and initial slope."""
    dc_modal = -ry.sum(axis=1).real
    slope = np.einsum("gi,gi->g", stack.Cy, stack.B)  # y'(0) = Cy B
    slope_modal = (ry * lam).sum(axis=1).real
    scale = np.abs(lam).max(axis=1)
    return (np.abs(dc - dc_modal) < 1e-7 * np.maximum(1.0, np.abs(dc))) & (np.abs(slope - slope_modal) < 1e-7 * scale)


def _expm_metrics(A, B, Cy, Cu, du, dt, n_steps, band):
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A * dt
    M[:n, n] = B * dt
    E = scipy.linalg.expm(M)
    Phi, Gam = E[:n, :n], E[:n, n]
    s = np.zeros(n)
    Y = np.empty(n_steps + 1)
    U = np.empty(n_steps + 1)
    for k in range(n_steps + 1):
        Y[k] = Cy @ s
        U[k] = Cu @ s + du
        s = Phi @ s + Gam
    out = np.nonzero(np.abs(Y - 1.0) > band)[0]
    return Y.max(), (out[-1] if out.size else -1), Y[-1], np.abs(U).max(), Y, U


def step_analysis(
    models: ModelSet | None,
    ctl: Controller | None,
    *,
    horizon_s: float,
    n_steps: int = 4000,
    step_m: float = 1e-6,
    band: float = 0.05,
    stack: ClosedLoopStack | None = None,
) -> StepAnalysis:
    """Exact step metrics of ``ctl`` on every model of ``models``.

    Parameters
    ----------
    models, ctl : ModelSet, Controller
        Closed loops to analyse (or pass a prebuilt ``stack``).
    horizon_s : float
        Length of the simulated step; settling later than this counts as
        not settled.
    n_steps : int
        Number of samples over the horizon (time resolution ``horizon_s / n_steps``).
    step_m : float
        Reference step used for the control voltage (the response is linear,
        so the normalised output does not depend on it).
    band : float
        Settling band as a fraction of the step (0.05: the paper's 5 %).

    Returns
    -------
    StepAnalysis
    """
    if horizon_s <= 0 or n_steps < 10:
        raise ValueError("horizon_s must be positive and n_steps >= 10")
    if stack is None:
        stack = stack_closed_loops(models, ctl)
    g = stack.n_models
    lam, ry, ru = _modal_data(stack)
    maxre = lam.real.max(axis=1)
    stable = maxre < 0
    nan = np.full(g, np.nan)
    os_, ts, ess, upk = nan.copy(), nan.copy(), nan.copy(), nan.copy()
    idx = np.nonzero(stable)[0]
    if idx.size:
        dt = horizon_s / n_steps
        # the stable loops (all of them, as a search's candidates mostly are: no copies then)
        part, lam_s, ry_s, ru_s = (
            (stack, lam, ry, ru) if idx.size == g else (stack.subset(idx), lam[idx], ry[idx], ru[idx])
        )
        ymax, last, _, umax = _modal_metrics(lam_s, ry_s, ru_s, part.Du, dt, n_steps, band)
        dc = _dc_gain(part)
        ok = _modal_ok(part, lam_s, ry_s, dc)
        for j in np.nonzero(~ok)[0]:  # rare: ill-conditioned eigenvectors
            m = idx[j]
            ymax[j], last[j], _, umax[j], _, _ = _expm_metrics(
                stack.A[m], stack.B[m], stack.Cy[m], stack.Cu[m], stack.Du[m], dt, n_steps, band
            )
        os_[idx] = np.maximum(0.0, ymax - 1.0) * 100.0
        ts[idx] = np.where(last >= n_steps, np.inf, (last + 1) * dt)
        ess[idx] = np.abs(1.0 - dc)
        upk[idx] = umax * step_m
    return StepAnalysis(stable, maxre, os_, ts, ess, upk, lam, step_m, band, horizon_s)


def step_responses(
    models: ModelSet, ctl: Controller, *, horizon_s: float, n_steps: int = 1000, step_m: float = 1e-6
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normalised output and control voltage of every closed loop (for plots).

    Returns
    -------
    t : ndarray (n_steps + 1,)
    y : ndarray (g, n_steps + 1)
        Output divided by the step (1 = reference reached).
    u : ndarray (g, n_steps + 1)
        Control voltage for a step of ``step_m``, V. Unstable loops are NaN.
    """
    stack = stack_closed_loops(models, ctl)
    lam, ry, ru = _modal_data(stack)
    dt = horizon_s / n_steps
    Y, U = _modal_responses(lam, ry, ru, stack.Du, dt, n_steps)
    unstable = lam.real.max(axis=1) >= 0
    Y[unstable] = np.nan
    U[unstable] = np.nan
    return np.arange(n_steps + 1) * dt, Y, U * step_m
