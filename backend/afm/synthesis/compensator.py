"""Bumpless-switch compensators Cp1, Cp2 (paper Section V, eqs. 16-23).

While controller j is online, the compensator of the *other* controller k
makes its offline output U_k track the applied voltage U. Seen from the
compensator, controller k with y and its reference frozen (they are
disturbances, eq. 23) is ``xk' = Ack xk + Bcr_k Uc``, ``U_k = Cc_k xk``:
Uc enters its integrator. The compensator is a PI law in the positive
convention, designed by eigenstructure assignment with the two "measured
outputs" U_k and the tracking integral (p_eff = 2, no observer)::

    xi_c' = U - U_k          Uc = ky U_k + ki xi_c

Two assignments (the paper's -5e4 and -4e4 rad/s) fix ky and ki exactly; the
other poles of the compensated loop move towards the zeros of model (23),
which are the observer poles (docs/esa-notes.md section 5), hence stable. Model (23)
does not depend on the plant uncertainty, so one assignment is exact.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from afm.errors import SpecError
from afm.model.controller import Controller


@dataclass(frozen=True)
class Compensator:
    """``Uc = ky U_self + ki xi_c``, ``xi_c' = U_online - U_self``."""

    name: str
    drives: str
    ky: float
    ki: float
    poles: tuple[float, ...]

    def tracking_loop(self, ctl: Controller) -> np.ndarray:
        """State matrix of model (23) closed by this compensator, state ``[xc; xi_c]``."""
        n = ctl.order
        A = np.zeros((n + 1, n + 1))
        A[:n, :n] = ctl.Ac + self.ky * ctl.Bcr @ ctl.Cc
        A[:n, n] = self.ki * ctl.Bcr[:, 0]
        A[n, :n] = -ctl.Cc[0]
        return A


def _checked_poles(poles) -> list[float]:
    ps = [float(p) for p in poles]
    if len(ps) != 2:
        raise SpecError("a compensator assigns exactly two poles")
    if any(not np.isfinite(p) or p >= 0 for p in ps):
        raise SpecError(f"compensator poles must be finite and negative, got {ps}")
    if abs(ps[0] - ps[1]) <= 1e-9 * abs(ps[0]):
        raise SpecError("compensator poles must be distinct")
    return ps


def design_compensator(ctl: Controller, poles=(-5.0e4, -4.0e4), *, name: str = "Cp", drives: str = "") -> Compensator:
    """Assign two real poles to model (23) of ``ctl`` closed by a PI compensator.

    Parameters
    ----------
    ctl : Controller
        The controller the compensator drives while it is offline.
    poles : pair of float
        Two distinct real poles in the left half plane, rad/s.

    Returns
    -------
    Compensator

    Examples
    --------
    >>> import numpy as np
    >>> from afm.model.controller import Controller
    >>> c = Controller(np.array([[-100.0, 5.0], [0.0, 0.0]]), np.array([[1.0], [-1.0]]),
    ...                np.array([[0.0], [1.0]]), np.array([[2.0, 30.0]]), np.array([[1.0]]))
    >>> cp = design_compensator(c, (-5e4, -4e4))
    >>> np.sort(np.linalg.eigvals(cp.tracking_loop(c)).real)[:2].round(3)
    array([-50000., -40000.])
    """
    ps = _checked_poles(poles)
    n = ctl.order
    W = np.zeros((2, 2))
    for j, lam in enumerate(ps):
        try:
            nu = np.linalg.solve(lam * np.eye(n) - ctl.Ac, ctl.Bcr[:, 0])
        except np.linalg.LinAlgError:
            raise SpecError(f"compensator pole {lam} equals a pole of the controller") from None
        u_self = ctl.Cc[0] @ nu
        W[:, j] = [u_self, -u_self / lam]
    try:
        ky, ki = np.linalg.solve(W.T, np.ones(2))
    except np.linalg.LinAlgError:
        raise SpecError("compensator assignment is singular for these poles") from None
    return Compensator(name, drives, float(ky), float(ki), tuple(ps))


def tracking_loops(ctls: Sequence[Controller], poles=(-5.0e4, -4.0e4)) -> list[np.ndarray | None]:
    """The tracking loop of each controller's compensator: :meth:`Compensator.tracking_loop` of
    :func:`design_compensator` ``(ctl, poles)``, or None where that raises :class:`SpecError`.

    The same numbers, those of the controllers of one order computed together (each step one call on
    their stack: element by element as alone, LAPACK's solves on each matrix as alone, the dot products
    one per pole): a design's search checks some 2,800 candidates' compensators.
    """
    out: list[np.ndarray | None] = [None] * len(ctls)
    try:
        ps = _checked_poles(poles)
    except SpecError:
        return out
    lam = np.array(ps)
    by_order: dict[int, list[int]] = {}
    for k, ctl in enumerate(ctls):
        by_order.setdefault(ctl.order, []).append(k)
    for n, ks in by_order.items():
        Ac, Bcr = np.array([ctls[k].Ac for k in ks]), np.array([ctls[k].Bcr for k in ks])
        Cc = np.array([ctls[k].Cc for k in ks])
        try:
            nu = np.linalg.solve(lam[:, None, None] * np.eye(n) - Ac[:, None], Bcr[:, None].repeat(2, axis=1))
        except np.linalg.LinAlgError:  # a pole of a controller: each designed alone
            for k in ks:
                out[k] = _tracking_loop(ctls[k], ps)
            continue
        u_self = np.array([[cc[0] @ v[:, 0] for v in nus] for cc, nus in zip(Cc, nu, strict=True)])
        W = np.empty((len(ks), 2, 2))
        W[:, 0], W[:, 1] = u_self, -u_self / lam
        try:
            gains = np.linalg.solve(W.transpose(0, 2, 1), np.ones((len(ks), 2, 1)))[..., 0]
        except np.linalg.LinAlgError:
            for k in ks:
                out[k] = _tracking_loop(ctls[k], ps)
            continue
        A = np.zeros((len(ks), n + 1, n + 1))
        A[:, :n, :n] = Ac + (gains[:, 0, None, None] * Bcr) @ Cc
        A[:, :n, n] = gains[:, 1, None] * Bcr[:, :, 0]
        A[:, n, :n] = -Cc[:, 0]
        for k, a in zip(ks, A, strict=True):
            out[k] = a
    return out


def _tracking_loop(ctl: Controller, poles: list[float]) -> np.ndarray | None:
    try:
        return design_compensator(ctl, poles).tracking_loop(ctl)
    except SpecError:
        return None
