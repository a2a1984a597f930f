"""Exact zero-order-hold discretisation of the plant, the controllers and the compensators.

The plant is driven through a zero-order hold by construction (the DAC
holds U over a sample), so its discretisation is exact. Each controller has
two discrete forms over the same state:

* online: the observer form with the applied voltage as an input
  (``Controller.Bcu``), so that saturation does not wind up the observers;
* offline: the controller together with the compensator that drives it,
  ``xi_c' = U - U_self``, ``Uc = ky U_self + ki xi_c`` added to its integrator
  input, discretised as one linear block (its loop runs at 4-5e4 rad/s and is
  exact this way at any sample rate).

Inputs are held over the sample in both forms. Tests show the discrete loop
reproduces the continuous design's step metrics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from afm.model.controller import Controller
from afm.model.plant import PlantModel, modal_part
from afm.synthesis.compensator import Compensator


def zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``x[k+1] = Phi x[k] + Gam u[k]`` for ``x' = A x + B u`` with u held over ``dt``."""
    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A * dt
    M[:n, n:] = B * dt
    E = scipy.linalg.expm(M)
    return E[:n, :n], E[:n, n:]


@dataclass(frozen=True)
class DiscretePlant:
    """The actuator as the engine runs it.

    ``x[k+1] = Phi x[k] + Gam z_drive[k]`` where ``z_drive`` is the static
    displacement the input asks for (m): ``K U`` for a linear actuator, the
    hysteresis output otherwise, so the dynamics have unit static gain.
    ``Cz`` gives the true displacement, ``Cm`` the measured one when the
    Pade state is simulated (no true delay); with a true delay ``Cm = Cz`` and
    the engine delays it by ``delay_samples``.
    """

    Phi: np.ndarray
    Gam: np.ndarray
    Cz: np.ndarray
    Cm: np.ndarray
    static_gain_m_per_v: float
    delay_samples: float


def discretise_plant(model: PlantModel, dt: float, true_delay: bool) -> DiscretePlant:
    K = model.static_gain_m_per_v
    if true_delay:
        A, B, C = modal_part(model)
        Phi, Gam = zoh(A, B / K, dt)
        return DiscretePlant(Phi, Gam[:, 0], C[0], C[0], K, model.delay_s / dt)
    _, _, Cz = modal_part(model)
    Phi, Gam = zoh(model.A, model.B / K, dt)
    cz = np.concatenate([Cz[0], [0.0]])
    return DiscretePlant(Phi, Gam[:, 0], cz, model.C[0], K, 0.0)


@dataclass(frozen=True)
class DiscreteController:
    """Both discrete forms of one controller, state ``[xc; xi_c]`` (order + 1).

    ``u = Cc xc + Dcy y + Dcr r``. Online: ``xc <- Phi_on xc + Gam_on [y, r, u_applied]``.
    Offline: ``[xc; xi_c] <- Phi_off [xc; xi_c] + Gam_off [y, r, u_applied]``.
    ``integrator`` is the index of the reference integrator in xc (-1: none).
    """

    name: str
    order: int
    Phi_on: np.ndarray
    Gam_on: np.ndarray
    Phi_off: np.ndarray
    Gam_off: np.ndarray
    Cc: np.ndarray
    Dcy: float
    Dcr: float
    ky: float
    ki: float
    integrator: int

    def relative_difference(self, other: DiscreteController) -> float:
        """Largest relative difference of the matrices and gains from ``other``'s (inf: another order).

        A target compares the controllers it is uploaded with its own discretisation of the design.

        >>> d = DiscreteController("c1", 1, np.eye(1), np.ones((1, 3)), np.eye(2), np.ones((2, 3)), np.ones(1),
        ...                        0.0, 0.0, 1.0, 1.0, 0)
        >>> d.relative_difference(d)
        0.0
        """
        if self.order != other.order:
            return float("inf")
        worst = 0.0
        for name in ("Phi_on", "Gam_on", "Phi_off", "Gam_off", "Cc", "Dcy", "Dcr", "ky", "ki"):
            a = np.asarray(getattr(self, name), dtype=float)
            b = np.asarray(getattr(other, name), dtype=float)
            scale = max(float(np.abs(a).max(initial=0.0)), float(np.abs(b).max(initial=0.0)))
            if scale > 0:
                worst = max(worst, float(np.abs(a - b).max()) / scale)
        return worst


def discretise_controller(ctl: Controller, comp: Compensator, dt: float) -> DiscreteController:
    n = ctl.order
    bcu = ctl.Bcu if ctl.Bcu is not None else np.zeros((n, 1))
    A_on = ctl.Ac - bcu @ ctl.Cc
    B_on = np.hstack([ctl.Bcy - bcu @ ctl.Dcy, ctl.Bcr - bcu @ ctl.Dcr, bcu])
    Phi_on, Gam_on = zoh(A_on, B_on, dt)
    ky, ki = comp.ky, comp.ki
    A_off = np.zeros((n + 1, n + 1))
    A_off[:n, :n] = ctl.Ac + ky * ctl.Bcr @ ctl.Cc
    A_off[:n, n] = ki * ctl.Bcr[:, 0]
    A_off[n, :n] = -ctl.Cc[0]
    B_off = np.zeros((n + 1, 3))
    B_off[:n, 0] = (ctl.Bcy + ky * ctl.Bcr @ ctl.Dcy)[:, 0]
    B_off[:n, 1] = (ctl.Bcr + ky * ctl.Bcr @ ctl.Dcr)[:, 0]
    B_off[n, 0] = -ctl.Dcy[0, 0]
    B_off[n, 1] = -ctl.Dcr[0, 0]
    B_off[n, 2] = 1.0
    Phi_off, Gam_off = zoh(A_off, B_off, dt)
    bcr = ctl.Bcr[:, 0]
    integ = int(np.argmax(bcr)) if np.count_nonzero(bcr) == 1 and np.allclose(ctl.Ac[np.argmax(bcr)], 0) else -1
    return DiscreteController(
        ctl.name,
        n,
        Phi_on,
        Gam_on,
        Phi_off,
        Gam_off,
        ctl.Cc[0].copy(),
        float(ctl.Dcy[0, 0]),
        float(ctl.Dcr[0, 0]),
        ky,
        ki,
        integ,
    )
