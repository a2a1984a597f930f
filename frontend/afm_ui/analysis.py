"""Normalised step responses and pole maps of a design document, for display.

The design document carries every matrix and every per-model metric, but
no time series: the UI rebuilds the 90 closed loops (the product's one
controller convention, ``xc' = Ac xc + Bcy y + Bcr r``,
``u = Cc xc + Dcy y + Dcr r``) and steps them exactly, sample by sample,
with the matrix exponential of the augmented system. numpy only: the UI
does not depend on scipy.
"""

from __future__ import annotations

import numpy as np

from afm_shared.closed_loop import closed_loop_stack
from afm_shared.schemas import ControllerDoc, DesignDocument, GridModelDoc


def closed_loops(models: list[GridModelDoc], ctl: ControllerDoc) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``A`` (g, N, N), ``B`` (g, N), ``C`` (g, N) of the loops r -> y, state ``[x; xc]``.

    ``A = [[A + B Dcy C, B Cc], [Bcy C, Ac]]``, ``B = [B Dcr; Bcr]``, ``C = [C, 0]``
    (:func:`afm_shared.closed_loop.closed_loop_stack`, the backend's analysis builds the same).
    """
    Acl, Bcl, Cy, _, _ = closed_loop_stack(
        np.array([m.A for m in models]), np.array([m.B for m in models])[:, :, 0],
        np.array([m.C for m in models])[:, 0, :], np.array(ctl.Ac), np.array(ctl.Bcy)[:, 0], np.array(ctl.Bcr)[:, 0],
        np.array(ctl.Cc)[0], ctl.Dcy[0][0], ctl.Dcr[0][0],
    )  # fmt: skip
    return Acl, Bcl, Cy


def expm(M: np.ndarray, terms: int = 18) -> np.ndarray:
    """Matrix exponential of a stack of square matrices (..., n, n): scaling and squaring.

    Scaled to a norm below 0.5, the Taylor series of ``terms`` terms is
    exact to machine precision; squaring back is stable for the decaying
    modes of a closed loop.
    """
    norm = np.abs(M).sum(axis=-2).max(axis=-1).max() if M.size else 0.0
    s = max(0, int(np.ceil(np.log2(norm / 0.5)))) if norm > 0.5 else 0
    X = M / 2.0**s
    eye = np.broadcast_to(np.eye(M.shape[-1]), M.shape)
    E = eye.copy()
    for k in range(terms, 0, -1):  # Horner: I + X/1 (I + X/2 (I + ...))
        E = eye + (X @ E) / k
    for _ in range(s):
        E = E @ E
    return E


def step_responses(
    models: list[GridModelDoc], ctl: ControllerDoc, horizon_s: float, n_steps: int = 600
) -> tuple[np.ndarray, np.ndarray]:
    """Time (s) and the normalised responses y/r (g, n_steps + 1) to a unit step of the reference.

    Exact at each sample (zero-order hold of a constant input is exact).
    An unstable loop's response grows without bound: it is returned as
    computed (the display clips it).
    """
    A, B, C = closed_loops(models, ctl)
    g, N, _ = A.shape
    dt = horizon_s / n_steps
    aug = np.zeros((g, N + 1, N + 1))
    aug[:, :N, :N] = A * dt
    aug[:, :N, N] = B * dt
    E = expm(aug)
    Phi, Gamma = E[:, :N, :N], E[:, :N, N]
    x = np.zeros((g, N))
    y = np.empty((g, n_steps + 1))
    y[:, 0] = 0.0
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(1, n_steps + 1):
            x = np.einsum("gij,gj->gi", Phi, x) + Gamma
            y[:, k] = np.einsum("gi,gi->g", C, x)
    return np.linspace(0.0, horizon_s, n_steps + 1), y


def overshoot_pct(y: np.ndarray) -> np.ndarray:
    """Overshoot of normalised responses (%), 0 when none (checks against the document's metrics)."""
    final = y[:, -1]
    return np.maximum(0.0, (y.max(axis=1) - final) / np.abs(final) * 100.0)


def controller_horizon(doc: DesignDocument, name: str) -> float:
    """Three times the settling limit of the controller's specs (as the backend's report figures)."""
    specs = doc.spec.c1.specs if name == "c1" else doc.spec.c2.specs  # the H-infinity baseline meets c2's
    return 3.0 * specs.settling_time_max_s


def pole_map(ctl: ControllerDoc) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed-loop poles of every model from the document's analysis: real, imaginary (rad/s), stable flag."""
    re, im, ok = [], [], []
    for m in ctl.analysis:
        for p in m.closed_loop_poles:
            re.append(p[0])
            im.append(p[1])
            ok.append(m.stable)
    return np.array(re), np.array(im), np.array(ok, dtype=bool)
