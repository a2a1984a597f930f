"""Stability of the loop as it is implemented: discrete time and the true measurement delay.

The synthesis models the encoder delay by a first-order Pade (eq. 3), whose
phase is right at low frequency only: at the actuator's resonances it is
off by tens of degrees (35 deg at 1.5 kHz for 0.25 ms) and at the higher
modes by anything. A controller that phase-stabilises a lightly damped mode
with the Pade phase can be unstable on the real delay. This check closes
the loop exactly as the simulator and a real-time board run it: the
actuator's modes discretised for the zero-order hold, the delay as a shift
register with linear interpolation of the fractional part, the controller
in its observer form at the same sample rate. The loop is stable when
every eigenvalue is inside the unit circle.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import scipy.linalg

from afm.errors import SpecError
from afm.model.controller import Controller
from afm.model.plant import ModelSet, modal_part

#: longest delay line the check builds, in samples. Every loop's matrix is (modes + delay line +
#: controller) square and a check stacks one per model, so the line bounds the memory: the largest
#: grid (1000 models, 10 modes, order 20) at 256 samples stacks 0.7 GB (a peak of 0.92 GB, measured);
#: the paper's delay with its margin at the fastest rate (500 kHz) needs 136. Without the bound a
#: 10 ms delay at 500 kHz asked for 16.8 GiB.
MAX_DELAY_SAMPLES = 256


def delay_line_samples(delay_s: float, dt: float) -> int:
    """Length of the shift register that holds a delay of ``delay_s`` sampled every ``dt`` seconds."""
    return math.ceil(delay_s / dt) + 1


def _zoh_many(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    g, n, _ = A.shape
    M = np.zeros((g, n + 1, n + 1))
    M[:, :n, :n] = A * dt
    M[:, :n, n] = B * dt
    E = scipy.linalg.expm(M)
    return E[:, :n, :n], E[:, :n, n]


def _controller_form(ctl: Controller, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Observer form with the applied voltage as input: ``xc <- Phi xc + Gy y + Gu u``."""
    n = ctl.order
    bcu = ctl.Bcu if ctl.Bcu is not None else np.zeros((n, 1))
    A = ctl.Ac - bcu @ ctl.Cc
    B = np.hstack([ctl.Bcy - bcu @ ctl.Dcy, bcu])
    M = np.zeros((n + 2, n + 2))
    M[:n, :n] = A * dt
    M[:n, n:] = B * dt
    E = scipy.linalg.expm(M)
    return E[:n, :n], E[:n, n], E[:n, n + 1]


def delay_line_refusal(delay_s: float, dt: float) -> str:
    """Why a delay is refused at this sample time, and what to change."""
    return (
        f"a delay of {delay_s * 1e3:g} ms at {1 / dt:g} Hz needs a delay line of "
        f"{delay_line_samples(delay_s, dt)} samples in the implemented-loop check; at most {MAX_DELAY_SAMPLES}: "
        "lower implementation.sample_rate_hz or the model's delay_s"
    )


class ImplementedLoops:
    """The models' side of the implemented loops, prepared once for many controllers.

    Parameters
    ----------
    models : ModelSet
        Models whose last state is the Pade state (:func:`afm.model.modal_part`).
    dt : float
        Sample time of the implementation, s.

    Raises
    ------
    SpecError
        When the longest delay needs more than :data:`MAX_DELAY_SAMPLES` samples at ``dt``.
    """

    def __init__(self, models: ModelSet, dt: float):
        parts = [modal_part(m) for m in models]
        Am = np.stack([p[0] for p in parts])
        Bm = np.stack([p[1][:, 0] for p in parts])
        self.Cz = np.stack([p[2][0] for p in parts])
        self.g, self.n_p, _ = Am.shape
        self.Phi, self.Gam = _zoh_many(Am, Bm, dt)  # B_m carries the static gain
        self.dt = dt
        delays = models.delay_s / dt
        longest = float(models.delay_s.max())
        self.m_hist = delay_line_samples(longest, dt)
        if self.m_hist > MAX_DELAY_SAMPLES:
            raise SpecError(delay_line_refusal(longest, dt))
        # measured position y = w0 z[k - i0] + w1 z[k - i0 - 1], with z[k] = Cz x and z[k - j] = h_j
        n_p, m = self.n_p, self.m_hist
        self.cy_plant = np.zeros((self.g, n_p + m))
        i0 = np.floor(delays).astype(int)
        f = delays - i0
        for i in range(self.g):
            for j, w in ((i0[i], 1.0 - f[i]), (i0[i] + 1, f[i])):
                if j == 0:
                    self.cy_plant[i, :n_p] += w * self.Cz[i]
                else:
                    self.cy_plant[i, n_p + j - 1] += w

    def subset(self, rows) -> ImplementedLoops:
        """The loops of the models ``rows`` only: the same matrices as in this set (its delay line)."""
        part = copy.copy(self)
        part.Phi, part.Gam, part.Cz, part.cy_plant = (a[rows] for a in (self.Phi, self.Gam, self.Cz, self.cy_plant))
        part.g = part.Phi.shape[0]
        return part

    def radius(self, ctl: Controller) -> np.ndarray:
        """Spectral radius of every implemented closed loop (< 1: stable)."""
        return np.abs(np.linalg.eigvals(self.matrices(ctl))).max(axis=1)

    def matrices(self, ctl: Controller) -> np.ndarray:
        """The implemented closed loop of every model, ``(models, N, N)``: its state is the modes,
        the delay line and the controller's state, advanced once per sample."""
        g, n_p, m = self.g, self.n_p, self.m_hist
        Pc, Gy, Gu = _controller_form(ctl, self.dt)
        nc = ctl.order
        N = n_p + m + nc
        c0 = n_p + m
        cy = np.zeros((g, N))
        cy[:, :c0] = self.cy_plant
        cu = ctl.Dcy[0, 0] * cy
        cu[:, c0:] += ctl.Cc[0]
        A = np.zeros((g, N, N))
        A[:, :n_p, :n_p] = self.Phi
        A[:, :n_p, :] += self.Gam[:, :, None] * cu[:, None, :]
        A[:, n_p, :n_p] = self.Cz  # delay line: h_1 <- z[k], h_j <- h_{j-1}
        for j in range(1, m):
            A[:, n_p + j, n_p + j - 1] = 1.0
        A[:, c0:, c0:] = Pc
        A[:, c0:, :] += Gy[None, :, None] * cy[:, None, :] + Gu[None, :, None] * cu[:, None, :]
        return A


def implemented_loop_radius(models: ModelSet, ctl: Controller, dt: float) -> np.ndarray:
    """Spectral radius of the implemented closed loop of every model (< 1: stable).

    See :class:`ImplementedLoops` to check many controllers on the same models.
    """
    return ImplementedLoops(models, dt).radius(ctl)
