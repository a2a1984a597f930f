"""A linear controller of the Z actuator, and its closed loop with one model.

The product's controller convention (``docs/esa-notes.md``
section 1): ``xc' = Ac xc + Bcy y + Bcr r``, ``u = Cc xc + Dcy y + Dcr r``;
every synthesis (ESA, H-infinity, the compensators' hosts) produces one and
every analysis and simulation consumes one, so it lives below them all.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from afm.model.plant import PlantModel
from afm_shared.closed_loop import closed_loop_stack

if TYPE_CHECKING:  # python-control is imported where its objects are made: with it come scipy.signal and
    import control  # matplotlib (1.5 s), which a process that only simulates or serves never needs


@dataclass(frozen=True)
class Controller:
    """A linear controller ``xc' = Ac xc + Bcy y + Bcr r``, ``u = Cc xc + Dcy y + Dcr r``.

    y in metres, r in metres, u in volts.
    """

    Ac: np.ndarray
    Bcy: np.ndarray
    Bcr: np.ndarray
    Cc: np.ndarray
    Dcy: np.ndarray
    Dcr: np.ndarray = field(default_factory=lambda: np.zeros((1, 1)))
    name: str = "controller"
    Bcu: np.ndarray | None = None
    """Input matrix of the *applied* voltage in the observer form (``None``: no such form).

    An observer-based controller can be written ``xc' = (Ac - Bcu Cc) xc +
    (Bcy - Bcu Dcy) y + Bcr r + Bcu u_applied``: identical while ``u`` is not
    limited, and the natural anti-windup when it is (the observers see the
    voltage the actuator really got). For the ESA controllers ``Bcu = [G; 0]``.
    """

    @property
    def order(self) -> int:
        return self.Ac.shape[0]

    def ss(self) -> control.StateSpace:
        """Two-input (y, r), one-output (u) python-control system."""
        import control

        return control.ss(self.Ac, np.hstack([self.Bcy, self.Bcr]), self.Cc, np.hstack([self.Dcy, self.Dcr]))

    def feedback_ss(self) -> control.StateSpace:
        """Transfer from y to u (r = 0): the controller seen by the loop."""
        import control

        return control.ss(self.Ac, self.Bcy, self.Cc, self.Dcy)


def closed_loop(model: PlantModel, ctl: Controller) -> control.StateSpace:
    """Closed loop from r to [y; u] with state ``[x; xc]``.

    ``A_cl = [[A + B Dcy C, B Cc], [Bcy C, Ac]]`` (Dcr adds ``B Dcr`` to the input).
    """
    Acl, Bcl, Cy, Cu, Du = closed_loop_stack(
        model.A[None], model.B[None, :, 0], model.C[None, 0, :], ctl.Ac, ctl.Bcy[:, 0], ctl.Bcr[:, 0], ctl.Cc[0],
        ctl.Dcy[0, 0], ctl.Dcr[0, 0],
    )  # fmt: skip
    import control

    return control.ss(Acl[0], Bcl[0][:, None], np.vstack([Cy[0], Cu[0]]), np.array([[0.0], [Du[0]]]))
